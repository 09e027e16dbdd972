"""Small float rules shared by the numeric core: what a result document stores for a number."""

from __future__ import annotations

import math
from typing import Any


def finite_or_none(x: Any) -> float | None:
    """``float(x)`` when finite, else None (NaN and inf have no JSON form: results store them as null)."""
    value = float(x)
    return value if math.isfinite(value) else None
