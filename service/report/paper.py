"""The paper's published numbers, as the report's modules name them: :mod:`service.analysis.paper` (the claim
table, :mod:`service.analysis.claims_table`, quotes them too, so they live in the core)."""

from service.analysis.paper import *  # noqa: F403
