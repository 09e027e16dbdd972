"""Round 6: mesh quality and repair (issue 24), owners and roles (issue 28), leases for recovery (issue 28).

- meshes: ``quality`` (the defect measurement, JSON), ``repair`` (the requested repair policy, JSON; null = the
  paper's path, no processing), ``repair_log`` (what repair changed, JSON), ``laplacian`` (``cotan`` | ``robust``);
  ``worker``, ``lease_expires_at``, ``enqueued_at`` (who holds the mesh job and until when; when it was last sent).
- spectra: ``laplacian`` is part of a spectrum's identity: unique (mesh_id, k_max, laplacian).
- datasets: ``repair`` and ``laplacian`` defaults for new uploads; ``owner_key_id`` (null = the operator, i.e. work
  done through the CLI with direct database access) and ``visibility`` (``team`` | ``private``).
- dataset_grants: a dataset shared by its owner with another key.
- api_keys: ``role`` (``reader`` | ``writer`` | ``admin``). Keys created before this revision become ``admin``: they
  could do everything but manage keys, so an upgrade takes no power away (an operator demotes them).
- analyses: ``owner_key_id``, ``attempts``, ``worker``, ``lease_expires_at``, ``enqueued_at``.

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

JSON_DOCUMENT = sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql")


def _lease_columns() -> list[sa.Column]:
    return [
        sa.Column("worker", sa.String(length=128), nullable=True),
        sa.Column("lease_expires_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("enqueued_at", sa.DateTime(timezone=True), nullable=True),
    ]


def upgrade() -> None:
    with op.batch_alter_table("api_keys") as batch:
        batch.add_column(sa.Column("role", sa.String(length=16), nullable=False, server_default="admin"))
        batch.create_check_constraint("role", "role IN ('reader', 'writer', 'admin')")
    with op.batch_alter_table("api_keys") as batch:
        batch.alter_column("role", server_default="writer")

    with op.batch_alter_table("datasets") as batch:
        batch.add_column(sa.Column("repair", JSON_DOCUMENT, nullable=True))
        batch.add_column(sa.Column("laplacian", sa.String(length=16), nullable=False, server_default="cotan"))
        batch.add_column(sa.Column("owner_key_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("visibility", sa.String(length=16), nullable=False, server_default="team"))
        batch.create_foreign_key(batch.f("fk_datasets_owner_key_id_api_keys"), "api_keys", ["owner_key_id"], ["id"],
                                 ondelete="SET NULL")
        batch.create_check_constraint("visibility", "visibility IN ('team', 'private')")
        batch.create_check_constraint("laplacian", "laplacian IN ('cotan', 'robust')")
        batch.create_index(batch.f("ix_datasets_owner_key_id"), ["owner_key_id"], unique=False)

    op.create_table(
        "dataset_grants",
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("key_id", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name=op.f("fk_dataset_grants_dataset_id_datasets"),
                                ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["key_id"], ["api_keys.id"], name=op.f("fk_dataset_grants_key_id_api_keys"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("dataset_id", "key_id", name=op.f("pk_dataset_grants")),
    )

    with op.batch_alter_table("meshes") as batch:
        batch.add_column(sa.Column("quality", JSON_DOCUMENT, nullable=True))
        batch.add_column(sa.Column("repair", JSON_DOCUMENT, nullable=True))
        batch.add_column(sa.Column("repair_log", JSON_DOCUMENT, nullable=True))
        batch.add_column(sa.Column("laplacian", sa.String(length=16), nullable=False, server_default="cotan"))
        for column in _lease_columns():
            batch.add_column(column)
        batch.create_check_constraint("laplacian", "laplacian IN ('cotan', 'robust')")

    with op.batch_alter_table("spectra") as batch:
        batch.add_column(sa.Column("laplacian", sa.String(length=16), nullable=False, server_default="cotan"))
        batch.drop_constraint("uq_spectra_mesh_kmax", type_="unique")
        batch.create_unique_constraint("uq_spectra_mesh_kmax_laplacian", ["mesh_id", "k_max", "laplacian"])

    with op.batch_alter_table("analyses") as batch:
        batch.add_column(sa.Column("owner_key_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("attempts", sa.Integer(), nullable=False, server_default="0"))
        for column in _lease_columns():
            batch.add_column(column)
        batch.create_foreign_key(batch.f("fk_analyses_owner_key_id_api_keys"), "api_keys", ["owner_key_id"], ["id"],
                                 ondelete="SET NULL")


def downgrade() -> None:
    with op.batch_alter_table("analyses") as batch:
        batch.drop_constraint(batch.f("fk_analyses_owner_key_id_api_keys"), type_="foreignkey")
        for name in ("enqueued_at", "lease_expires_at", "worker", "attempts", "owner_key_id"):
            batch.drop_column(name)
    with op.batch_alter_table("spectra") as batch:
        batch.drop_constraint("uq_spectra_mesh_kmax_laplacian", type_="unique")
        batch.create_unique_constraint("uq_spectra_mesh_kmax", ["mesh_id", "k_max"])
        batch.drop_column("laplacian")
    with op.batch_alter_table("meshes") as batch:
        batch.drop_constraint("laplacian", type_="check")
        for name in ("enqueued_at", "lease_expires_at", "worker", "laplacian", "repair_log", "repair", "quality"):
            batch.drop_column(name)
    op.drop_table("dataset_grants")
    with op.batch_alter_table("datasets") as batch:
        batch.drop_index(batch.f("ix_datasets_owner_key_id"))
        batch.drop_constraint("laplacian", type_="check")
        batch.drop_constraint("visibility", type_="check")
        batch.drop_constraint(batch.f("fk_datasets_owner_key_id_api_keys"), type_="foreignkey")
        for name in ("visibility", "owner_key_id", "laplacian", "repair"):
            batch.drop_column(name)
    with op.batch_alter_table("api_keys") as batch:
        batch.drop_constraint("role", type_="check")
        batch.drop_column("role")
