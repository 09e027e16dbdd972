"""Round 2 schema: imported descriptors, descriptor-only shapes, dataset versions, attempts, eigenpair certificates.

- ``descriptor_sets``: one row per (dataset, descriptor NAME) with its dimension-to-scale map; the values live in
  ``descriptors`` rows (one per shape, ``key`` = NAME for imported sets).
- ``descriptors``: K, T, hks_c and wks_sigma are null for imported descriptors (only built-in families have them).
- ``meshes``: ``data``, ``format`` and ``sha256`` are null for descriptor-only shapes (imported, no mesh file);
  ``attempts`` counts deliveries of the mesh job (poison-mesh detection).
- ``datasets.version``: bumped by every change to the dataset's shapes or descriptors (cache validation).
- ``spectra``: the eigenpair certificate of the solve (relative residual, M-orthonormality error).

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

JSON_DOCUMENT = sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql")


def upgrade() -> None:
    with op.batch_alter_table("datasets") as batch:
        batch.add_column(sa.Column("version", sa.BigInteger(), nullable=False, server_default="0"))
    with op.batch_alter_table("meshes") as batch:
        batch.alter_column("data", existing_type=sa.LargeBinary(), nullable=True)
        batch.alter_column("format", existing_type=sa.String(length=8), nullable=True)
        batch.alter_column("sha256", existing_type=sa.String(length=64), nullable=True)
        batch.add_column(sa.Column("attempts", sa.Integer(), nullable=False, server_default="0"))
    with op.batch_alter_table("descriptors") as batch:
        batch.alter_column("K", existing_type=sa.Integer(), nullable=True)
        batch.alter_column("T", existing_type=sa.Integer(), nullable=True)
        batch.alter_column("hks_c", existing_type=sa.String(length=16), nullable=True)
        batch.alter_column("wks_sigma", existing_type=sa.String(length=32), nullable=True)
    with op.batch_alter_table("spectra") as batch:
        batch.add_column(sa.Column("residual", sa.Float(), nullable=True))
        batch.add_column(sa.Column("orthonormality", sa.Float(), nullable=True))
    op.create_table(
        "descriptor_sets",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("n_shapes", sa.Integer(), nullable=False),
        sa.Column("n_dims", sa.Integer(), nullable=False),
        sa.Column("n_scales", sa.Integer(), nullable=False),
        sa.Column("scales", JSON_DOCUMENT, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name=op.f("fk_descriptor_sets_dataset_id_datasets"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_descriptor_sets")),
        sa.UniqueConstraint("dataset_id", "name", name="uq_descriptor_sets_dataset_name"),
    )


def downgrade() -> None:
    op.drop_table("descriptor_sets")
    with op.batch_alter_table("spectra") as batch:
        batch.drop_column("orthonormality")
        batch.drop_column("residual")
    with op.batch_alter_table("descriptors") as batch:
        batch.alter_column("wks_sigma", existing_type=sa.String(length=32), nullable=False)
        batch.alter_column("hks_c", existing_type=sa.String(length=16), nullable=False)
        batch.alter_column("T", existing_type=sa.Integer(), nullable=False)
        batch.alter_column("K", existing_type=sa.Integer(), nullable=False)
    with op.batch_alter_table("meshes") as batch:
        batch.drop_column("attempts")
        batch.alter_column("sha256", existing_type=sa.String(length=64), nullable=False)
        batch.alter_column("format", existing_type=sa.String(length=8), nullable=False)
        batch.alter_column("data", existing_type=sa.LargeBinary(), nullable=False)
    with op.batch_alter_table("datasets") as batch:
        batch.drop_column("version")
