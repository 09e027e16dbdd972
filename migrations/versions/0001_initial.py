"""Initial schema: datasets, meshes, spectra, descriptors, analyses, figures, api_keys.

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-12 07:47:44.235332
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = '0001'
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('api_keys',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('key_hash', sa.String(length=64), nullable=False),
    sa.Column('prefix', sa.String(length=8), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('revoked_at', sa.DateTime(timezone=True), nullable=True),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_api_keys')),
    sa.UniqueConstraint('key_hash', name=op.f('uq_api_keys_key_hash')),
    sa.UniqueConstraint('name', name=op.f('uq_api_keys_name'))
    )
    op.create_table('datasets',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_datasets')),
    sa.UniqueConstraint('name', name=op.f('uq_datasets_name'))
    )
    op.create_table('analyses',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('dataset_id', sa.Integer(), nullable=False),
    sa.Column('parameters', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=False),
    sa.Column('status', sa.String(length=16), nullable=False),
    sa.Column('stage', sa.String(length=64), nullable=True),
    sa.Column('progress', sa.Float(), nullable=False),
    sa.Column('timings', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=True),
    sa.Column('results', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=True),
    sa.Column('report', sa.Text(), nullable=True),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.CheckConstraint("status IN ('queued', 'running', 'done', 'failed')", name=op.f('ck_analyses_status')),
    sa.CheckConstraint('progress >= 0 AND progress <= 1', name=op.f('ck_analyses_progress_range')),
    sa.ForeignKeyConstraint(['dataset_id'], ['datasets.id'], name=op.f('fk_analyses_dataset_id_datasets'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_analyses'))
    )
    op.create_index('ix_analyses_dataset_status', 'analyses', ['dataset_id', 'status'], unique=False)
    op.create_table('meshes',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('dataset_id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=500), nullable=False),
    sa.Column('label', sa.String(length=200), nullable=True),
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('format', sa.String(length=8), nullable=False),
    sa.Column('n_vertices', sa.Integer(), nullable=True),
    sa.Column('n_faces', sa.Integer(), nullable=True),
    sa.Column('area', sa.Float(), nullable=True),
    sa.Column('data', sa.LargeBinary(), nullable=False),
    sa.Column('status', sa.String(length=16), nullable=False),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('error_code', sa.String(length=64), nullable=True),
    sa.Column('position', sa.Integer(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.CheckConstraint("status IN ('queued', 'computing', 'done', 'failed')", name=op.f('ck_meshes_status')),
    sa.ForeignKeyConstraint(['dataset_id'], ['datasets.id'], name=op.f('fk_meshes_dataset_id_datasets'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_meshes')),
    sa.UniqueConstraint('dataset_id', 'position', name='uq_meshes_dataset_position'),
    sa.UniqueConstraint('dataset_id', 'sha256', name='uq_meshes_dataset_sha256')
    )
    op.create_index('ix_meshes_dataset_status', 'meshes', ['dataset_id', 'status'], unique=False)
    op.create_table('descriptors',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('mesh_id', sa.Integer(), nullable=False),
    sa.Column('kind', sa.String(length=16), nullable=False),
    sa.Column('K', sa.Integer(), nullable=False),
    sa.Column('T', sa.Integer(), nullable=False),
    sa.Column('hks_c', sa.String(length=16), nullable=False),
    sa.Column('wks_sigma', sa.String(length=32), nullable=False),
    sa.Column('key', sa.String(length=128), nullable=False),
    sa.Column('vector', sa.LargeBinary(), nullable=False),
    sa.ForeignKeyConstraint(['mesh_id'], ['meshes.id'], name=op.f('fk_descriptors_mesh_id_meshes'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_descriptors')),
    sa.UniqueConstraint('mesh_id', 'key', name='uq_descriptors_mesh_key')
    )
    op.create_index('ix_descriptors_key', 'descriptors', ['key'], unique=False)
    op.create_index(op.f('ix_descriptors_mesh_id'), 'descriptors', ['mesh_id'], unique=False)
    op.create_table('figures',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('analysis_id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('png', sa.LargeBinary(), nullable=False),
    sa.ForeignKeyConstraint(['analysis_id'], ['analyses.id'], name=op.f('fk_figures_analysis_id_analyses'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_figures')),
    sa.UniqueConstraint('analysis_id', 'name', name='uq_figures_analysis_name')
    )
    op.create_table('spectra',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('mesh_id', sa.Integer(), nullable=False),
    sa.Column('k_max', sa.Integer(), nullable=False),
    sa.Column('n_vertices', sa.Integer(), nullable=False),
    sa.Column('k', sa.Integer(), nullable=False),
    sa.Column('eigenvalues', sa.LargeBinary(), nullable=False),
    sa.Column('eigenvectors', sa.LargeBinary(), nullable=False),
    sa.Column('mass', sa.LargeBinary(), nullable=False),
    sa.Column('solver', sa.String(length=64), nullable=False),
    sa.Column('seconds', sa.Float(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['mesh_id'], ['meshes.id'], name=op.f('fk_spectra_mesh_id_meshes'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_spectra')),
    sa.UniqueConstraint('mesh_id', 'k_max', name='uq_spectra_mesh_kmax')
    )
    op.create_index(op.f('ix_spectra_mesh_id'), 'spectra', ['mesh_id'], unique=False)


def downgrade() -> None:
    op.drop_index(op.f('ix_spectra_mesh_id'), table_name='spectra')
    op.drop_table('spectra')
    op.drop_table('figures')
    op.drop_index(op.f('ix_descriptors_mesh_id'), table_name='descriptors')
    op.drop_index('ix_descriptors_key', table_name='descriptors')
    op.drop_table('descriptors')
    op.drop_index('ix_meshes_dataset_status', table_name='meshes')
    op.drop_table('meshes')
    op.drop_index('ix_analyses_dataset_status', table_name='analyses')
    op.drop_table('analyses')
    op.drop_table('datasets')
    op.drop_table('api_keys')
