"""Spectra record their number of connected components (the zero modes dropped before the k positive pairs).

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Every spectrum stored before this revision came from a mesh counted as one component.
    with op.batch_alter_table("spectra") as batch:
        batch.add_column(sa.Column("n_components", sa.Integer(), nullable=False, server_default="1"))


def downgrade() -> None:
    with op.batch_alter_table("spectra") as batch:
        batch.drop_column("n_components")
