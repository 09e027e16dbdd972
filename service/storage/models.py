"""SQLAlchemy 2 models: the whole schema (datasets, meshes, spectra, descriptors, analyses, figures, api_keys).

The same models run on PostgreSQL (teams, tests) and SQLite (the embedded default). Arrays are stored as raw
little-endian bytes with their dtype fixed by the column (eigenvalues/mass/vectors float64, eigenvectors float32)
so that a spectrum round-trips bit-exactly. ``migrations/versions/0001_initial.py`` must build exactly this
schema (a test compares them with Alembic's autogenerate).

Descriptor values of every family (built-in HKS/WKS/SIHKS/ShapeDNA and imported matrices) live in ``descriptors``,
one row per shape and ``key``; ``descriptor_sets`` names an imported matrix and maps its dimensions to scales.
Descriptor-only shapes (imported, no file) are ``meshes`` rows with ``data``, ``format`` and ``sha256`` null.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from service.laplacian_names import LAPLACIANS

# Stable constraint names so that migrations can refer to (and later drop) them on both backends.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

MESH_STATUSES = ("queued", "computing", "done", "failed")
_LAPLACIAN_CHECK = f"laplacian IN ({', '.join(map(repr, LAPLACIANS))})"  # "laplacian IN ('cotan', 'robust')"
ROLES = ("reader", "writer", "admin")
VISIBILITIES = ("team", "private")
ANALYSIS_STATUSES = ("queued", "running", "done", "failed")

# JSONB on PostgreSQL (indexable, compact), plain JSON text on SQLite.
JSONDocument = JSON().with_variant(JSONB(), "postgresql")


def utcnow() -> datetime:
    return datetime.now(UTC)


# Columns that recur across tables, declared once (SQLAlchemy 2 ``Annotated`` mappings, copied per column).
IntPk = Annotated[int, mapped_column(Integer, primary_key=True)]
CreatedAt = Annotated[datetime, mapped_column(DateTime(timezone=True), default=utcnow)]
UpdatedAt = Annotated[datetime, mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)]


def owner(table: str, **kwargs: Any) -> Any:
    """The foreign key to the owning row in ``table`` (``<table>.id``): deleting the owner deletes this row."""
    return mapped_column(ForeignKey(f"{table}.id", ondelete="CASCADE"), **kwargs)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Dataset(Base):
    """A named collection of meshes (e.g. ``shrec11-simplified``)."""

    __tablename__ = "datasets"
    __table_args__ = (
        CheckConstraint("visibility IN ('team', 'private')", name="visibility"),
        CheckConstraint(_LAPLACIAN_CHECK, name="laplacian"),
    )

    id: Mapped[IntPk]
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[CreatedAt]
    # bumped by every change to the dataset's shapes or descriptors: caches compare it instead of counting rows
    version: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")
    # defaults for new uploads: the repair policy (null = the paper's path, no processing) and the Laplacian
    repair: Mapped[dict[str, Any] | None] = mapped_column(JSONDocument)
    laplacian: Mapped[str] = mapped_column(String(16), default="cotan", server_default="cotan")
    # null owner = the operator (work done through the CLI with direct database access); migration 0005
    owner_key_id: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"), index=True)
    visibility: Mapped[str] = mapped_column(String(16), default="team", server_default="team")

    meshes: Mapped[list[Mesh]] = relationship(
        back_populates="dataset", cascade="all, delete-orphan", passive_deletes=True, order_by="Mesh.position"
    )


class Mesh(Base):
    """One uploaded file: its original bytes, what it is, and where its computation stands."""

    __tablename__ = "meshes"
    __table_args__ = (
        UniqueConstraint("dataset_id", "sha256", name="uq_meshes_dataset_sha256"),
        UniqueConstraint("dataset_id", "position", name="uq_meshes_dataset_position"),
        CheckConstraint("status IN ('queued', 'computing', 'done', 'failed')", name="status"),
        CheckConstraint(_LAPLACIAN_CHECK, name="laplacian"),
        Index("ix_meshes_dataset_status", "dataset_id", "status"),
    )

    id: Mapped[IntPk]
    dataset_id: Mapped[int] = owner("datasets")
    name: Mapped[str] = mapped_column(String(500))
    label: Mapped[str | None] = mapped_column(String(200))
    sha256: Mapped[str | None] = mapped_column(String(64))  # null for descriptor-only shapes
    format: Mapped[str | None] = mapped_column(String(8))
    n_vertices: Mapped[int | None] = mapped_column(Integer)  # filled when the mesh is parsed
    n_faces: Mapped[int | None] = mapped_column(Integer)
    area: Mapped[float | None] = mapped_column(Float)
    data: Mapped[bytes | None] = mapped_column(LargeBinary, deferred=True)  # the original file, never re-encoded
    status: Mapped[str] = mapped_column(String(16), default="queued")
    error: Mapped[str | None] = mapped_column(Text)
    error_code: Mapped[str | None] = mapped_column(String(64))
    position: Mapped[int] = mapped_column(Integer)  # upload order within the dataset: the collection order
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")  # deliveries of the mesh job
    quality: Mapped[dict[str, Any] | None] = mapped_column(JSONDocument)  # defects measured at ingest
    repair: Mapped[dict[str, Any] | None] = mapped_column(JSONDocument)  # requested policy; null = no processing
    repair_log: Mapped[dict[str, Any] | None] = mapped_column(JSONDocument)  # what repair changed, step by step
    laplacian: Mapped[str] = mapped_column(String(16), default="cotan", server_default="cotan")
    worker: Mapped[str | None] = mapped_column(String(128))  # who holds the mesh job (lease)
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    enqueued_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))  # last sent to the broker
    created_at: Mapped[CreatedAt]
    updated_at: Mapped[UpdatedAt]

    dataset: Mapped[Dataset] = relationship(back_populates="meshes")
    spectra: Mapped[list[Spectrum]] = relationship(
        back_populates="mesh", cascade="all, delete-orphan", passive_deletes=True
    )
    descriptors: Mapped[list[Descriptor]] = relationship(
        back_populates="mesh", cascade="all, delete-orphan", passive_deletes=True
    )


class Spectrum(Base):
    """The K_max smallest positive eigenpairs of one mesh (any K <= k_max is a truncation)."""

    __tablename__ = "spectra"
    __table_args__ = (UniqueConstraint("mesh_id", "k_max", "laplacian", name="uq_spectra_mesh_kmax_laplacian"),)

    id: Mapped[IntPk]
    mesh_id: Mapped[int] = owner("meshes", index=True)
    k_max: Mapped[int] = mapped_column(Integer)
    n_vertices: Mapped[int] = mapped_column(Integer)  # eigenvectors shape = (n_vertices, k)
    k: Mapped[int] = mapped_column(Integer)  # number of eigenpairs actually stored (== k_max)
    eigenvalues: Mapped[bytes] = mapped_column(LargeBinary)  # (k,) float64
    eigenvectors: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)  # (n_vertices, k) float32, C order
    mass: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)  # (n_vertices,) float64
    solver: Mapped[str] = mapped_column(String(64))
    seconds: Mapped[float] = mapped_column(Float)
    # connected components = zero modes dropped before the k positive eigenpairs (migration 0002)
    n_components: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    # eigenpair certificate: max_i ||L phi_i - lambda_i M phi_i|| / lambda_K and max |Phi^T M Phi - I|
    residual: Mapped[float | None] = mapped_column(Float)
    orthonormality: Mapped[float | None] = mapped_column(Float)
    laplacian: Mapped[str] = mapped_column(String(16), default="cotan", server_default="cotan")  # identity
    created_at: Mapped[CreatedAt]

    mesh: Mapped[Mesh] = relationship(back_populates="spectra")


class Descriptor(Base):
    """One global descriptor of one shape for one parameter set or imported set (identified by ``key``).

    Built-in families store (2T,) float64 with their parameters; imported sets store (D,) float64 with
    ``key`` = the set's NAME, ``kind`` = "import" and null parameters.
    """

    __tablename__ = "descriptors"
    __table_args__ = (
        UniqueConstraint("mesh_id", "key", name="uq_descriptors_mesh_key"),
        Index("ix_descriptors_key", "key"),
    )

    id: Mapped[IntPk]
    mesh_id: Mapped[int] = owner("meshes", index=True)
    kind: Mapped[str] = mapped_column(String(16))  # HKS | WKS | SIHKS | ShapeDNA | import
    K: Mapped[int | None] = mapped_column(Integer)
    T: Mapped[int | None] = mapped_column(Integer)
    hks_c: Mapped[str | None] = mapped_column(String(16))
    wks_sigma: Mapped[str | None] = mapped_column(String(32))
    key: Mapped[str] = mapped_column(String(128))  # DescriptorParams.key, or the imported set's NAME
    vector: Mapped[bytes] = mapped_column(LargeBinary)  # (2T,) or (D,) float64

    mesh: Mapped[Mesh] = relationship(back_populates="descriptors")


class DescriptorSet(Base):
    """An imported descriptor matrix of a dataset: its NAME, shape and which scale each dimension belongs to."""

    __tablename__ = "descriptor_sets"
    __table_args__ = (UniqueConstraint("dataset_id", "name", name="uq_descriptor_sets_dataset_name"),)

    id: Mapped[IntPk]
    dataset_id: Mapped[int] = owner("datasets")
    name: Mapped[str] = mapped_column(String(128))
    source: Mapped[str] = mapped_column(String(16))  # "import"
    n_shapes: Mapped[int] = mapped_column(Integer)
    n_dims: Mapped[int] = mapped_column(Integer)
    n_scales: Mapped[int] = mapped_column(Integer)
    scales: Mapped[list[int]] = mapped_column(JSONDocument)  # (D,) scale index of each dimension
    created_at: Mapped[CreatedAt]
    updated_at: Mapped[UpdatedAt]


class Analysis(Base):
    """One analysis run over a dataset: parameters in, results document + report + figures out."""

    __tablename__ = "analyses"
    __table_args__ = (
        CheckConstraint("status IN ('queued', 'running', 'done', 'failed')", name="status"),
        CheckConstraint("progress >= 0 AND progress <= 1", name="progress_range"),
        Index("ix_analyses_dataset_status", "dataset_id", "status"),
    )

    id: Mapped[IntPk]
    dataset_id: Mapped[int] = owner("datasets")
    parameters: Mapped[dict[str, Any]] = mapped_column(JSONDocument)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    stage: Mapped[str | None] = mapped_column(String(64))
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    timings: Mapped[dict[str, Any] | None] = mapped_column(JSONDocument)
    results: Mapped[dict[str, Any] | None] = mapped_column(JSONDocument)
    report: Mapped[str | None] = mapped_column(Text)  # report.md
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[CreatedAt]
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    owner_key_id: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"))
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")  # deliveries of the job
    worker: Mapped[str | None] = mapped_column(String(128))  # who holds the analysis job (lease)
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    enqueued_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))  # last sent to the broker

    dataset: Mapped[Dataset] = relationship()
    figures: Mapped[list[Figure]] = relationship(
        back_populates="analysis", cascade="all, delete-orphan", passive_deletes=True, order_by="Figure.name"
    )


class Figure(Base):
    """One PNG of an analysis report (``name`` is its file name under ``figures/``)."""

    __tablename__ = "figures"
    __table_args__ = (UniqueConstraint("analysis_id", "name", name="uq_figures_analysis_name"),)

    id: Mapped[IntPk]
    analysis_id: Mapped[int] = owner("analyses")
    name: Mapped[str] = mapped_column(String(200))
    png: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)

    analysis: Mapped[Analysis] = relationship(back_populates="figures")


class ApiKey(Base):
    """An API key: only its sha256 is stored; ``prefix`` (first 8 characters) identifies it in listings."""

    __tablename__ = "api_keys"
    __table_args__ = (CheckConstraint("role IN ('reader', 'writer', 'admin')", name="role"),)

    id: Mapped[IntPk]
    name: Mapped[str] = mapped_column(String(200), unique=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)  # sha256 hex of the plaintext key
    prefix: Mapped[str] = mapped_column(String(8))
    role: Mapped[str] = mapped_column(String(16), default="writer", server_default="writer")
    created_at: Mapped[CreatedAt]
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class DatasetGrant(Base):
    """A dataset shared by its owner with another key: the grantee reads it (even when private) and, with the
    writer role, writes into it."""

    __tablename__ = "dataset_grants"

    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"), primary_key=True)
    key_id: Mapped[int] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), primary_key=True)
    created_at: Mapped[CreatedAt]


class AnalysisBlock(Base):
    """One query block's result of an analysis run on the workers (or the run's input, round 0).

    ``run`` is a fresh token per execution of an analysis (a redelivered analysis starts a new run and deletes
    the old one's rows); (run, round, block) is unique, so a block delivered twice is stored -- and counted --
    once. ``payload`` holds the engine's npz bytes, ``error`` the reason when the block failed for a real error.
    """

    __tablename__ = "analysis_blocks"
    __table_args__ = (UniqueConstraint("run", "round", "block", name="uq_analysis_blocks_run_round_block"),)

    id: Mapped[IntPk]
    analysis_id: Mapped[int | None] = owner("analyses", index=True)
    run: Mapped[str] = mapped_column(String(32))
    round: Mapped[int] = mapped_column(Integer)
    block: Mapped[int] = mapped_column(Integer)
    payload: Mapped[bytes | None] = mapped_column(LargeBinary, deferred=True)
    error: Mapped[str | None] = mapped_column(Text)
    worker: Mapped[str | None] = mapped_column(String(128))
    heartbeat: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))  # input row: the caller is alive
    created_at: Mapped[CreatedAt]
