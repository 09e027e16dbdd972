"""Reuse of a computation stored for the same bytes: a mesh whose file (sha256), Laplacian and repair policy
match a finished one gets its spectrum and descriptors copied in the database instead of a solve.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session

from service.storage.descriptors import descriptor_keys
from service.storage.models import Descriptor, Mesh, Spectrum


def reusable_source(session: Session, mesh: Mesh, k_max: int, laplacian: str) -> int | None:
    """A finished mesh of ANY dataset with the same bytes (sha256), the same Laplacian and repair policy, holding
    the (k_max, laplacian) spectrum: its id (the oldest), or None. Its spectrum and descriptors are those this
    mesh's job would compute (the pipeline is deterministic in the bytes and these parameters)."""
    if mesh.sha256 is None:
        return None
    rows = session.execute(
        select(Mesh.id, Mesh.repair).join(Spectrum, Spectrum.mesh_id == Mesh.id)
        .where(Mesh.sha256 == mesh.sha256, Mesh.id != mesh.id, Mesh.status == "done", Mesh.laplacian == laplacian,
               Spectrum.k_max == k_max, Spectrum.laplacian == laplacian)
        .order_by(Mesh.id))
    return next((source for source, repair in rows if (repair or None) == (mesh.repair or None)), None)


def copy_computation(session: Session, source_id: int, target_id: int, *, k_max: int, laplacian: str) -> set[str]:
    """Copy the (k_max, laplacian) spectrum and every built-in descriptor of mesh ``source_id`` to ``target_id``
    (database-side INSERT ... SELECT: no bytes through Python; the copy keeps the solve's solver, seconds and
    certificate), with the geometry and, where the target has none, the quality and repair log. Rows the target
    already has for those keys are replaced. Returns the descriptor keys the target holds now."""
    from sqlalchemy import Integer, literal

    session.execute(delete(Spectrum).where(Spectrum.mesh_id == target_id, Spectrum.k_max == k_max,
                                           Spectrum.laplacian == laplacian))
    columns = ["k_max", "laplacian", "n_vertices", "k", "eigenvalues", "eigenvectors", "mass", "solver", "seconds",
               "n_components", "residual", "orthonormality"]
    target_column = literal(int(target_id), Integer)  # typed: PostgreSQL cannot infer a bare parameter's type
    source_spectrum = select(target_column, *(getattr(Spectrum, c) for c in columns)).where(
        Spectrum.mesh_id == source_id, Spectrum.k_max == k_max, Spectrum.laplacian == laplacian)
    session.execute(insert(Spectrum).from_select(["mesh_id", *columns], source_spectrum))
    builtin = Descriptor.kind != "import"
    keys = select(Descriptor.key).where(Descriptor.mesh_id == source_id, builtin)
    session.execute(delete(Descriptor).where(Descriptor.mesh_id == target_id, Descriptor.key.in_(keys)))
    dcols = ["kind", "K", "T", "hks_c", "wks_sigma", "key", "vector"]
    source_descriptors = select(target_column, *(getattr(Descriptor, c) for c in dcols)).where(
        Descriptor.mesh_id == source_id, builtin)
    session.execute(insert(Descriptor).from_select(["mesh_id", *dcols], source_descriptors))
    source = session.get(Mesh, source_id)
    target = session.get(Mesh, target_id)
    target.n_vertices, target.n_faces, target.area = source.n_vertices, source.n_faces, source.area
    if target.quality is None:
        target.quality = source.quality
    if target.repair_log is None:
        target.repair_log = source.repair_log
    session.flush()
    return descriptor_keys(session, target_id)


def reuse_computations(session: Session, mesh_ids: Sequence[int], *, k_max: int,
                       keys_by_laplacian: Mapping[str, set[str]]) -> list[int]:
    """:func:`copy_computation` for many meshes in a few statements (the batch path's pre-pass, before any job):
    every mesh of ``mesh_ids`` that has a :func:`reusable_source` holding all of ``keys_by_laplacian[its
    Laplacian]`` gets that source's (k_max, Laplacian) spectrum, those descriptors and its geometry, and status
    ``done``. Returns the ids completed (the others still need their job)."""
    from sqlalchemy import and_
    from sqlalchemy.orm import aliased

    if not mesh_ids:
        return []
    target, source = aliased(Mesh), aliased(Mesh)
    rows = session.execute(
        select(target.id, target.laplacian, target.repair, source.id, source.repair)
        .join(source, and_(source.sha256 == target.sha256, source.id != target.id, source.status == "done",
                           source.laplacian == target.laplacian))
        .join(Spectrum, and_(Spectrum.mesh_id == source.id, Spectrum.k_max == k_max,
                             Spectrum.laplacian == target.laplacian))
        .where(target.id.in_(list(mesh_ids)), target.sha256.is_not(None))
        .order_by(target.id, source.id))
    pairs: dict[int, tuple[int, str]] = {}
    for tid, lap, t_repair, sid, s_repair in rows:
        if tid not in pairs and (t_repair or None) == (s_repair or None):
            pairs[tid] = (sid, lap)
    have: dict[int, set[str]] = {}
    for mesh_id, key in session.execute(select(Descriptor.mesh_id, Descriptor.key).where(
            Descriptor.mesh_id.in_({s for s, _ in pairs.values()}))):
        have.setdefault(mesh_id, set()).add(key)
    pairs = {t: (s, lap) for t, (s, lap) in pairs.items() if set(keys_by_laplacian.get(lap, ())) <= have.get(s, set())}
    for lap in {lap for _, lap in pairs.values()}:
        keys = sorted(keys_by_laplacian[lap])
        todo = sorted((t, s) for t, (s, la) in pairs.items() if la == lap)
        while todo:  # rounds in which each source maps to one target (CASE source -> target), 500 at a time
            used: set[int] = set()
            chunk = []
            for t, s in todo:
                if s not in used and len(chunk) < 500:
                    used.add(s)
                    chunk.append((t, s))
            todo = [p for p in todo if p not in chunk]
            _copy_chunk(session, chunk, k_max=k_max, laplacian=lap, keys=keys)
    session.flush()
    return sorted(pairs)


def _copy_chunk(session: Session, chunk: list[tuple[int, int]], *, k_max: int, laplacian: str,
                keys: list[str]) -> None:
    """INSERT ... SELECT the spectra and descriptors of (target, source) pairs (each source once), then the
    targets' geometry and status."""
    from sqlalchemy import case

    targets = [t for t, _ in chunk]
    by_source = {s: t for t, s in chunk}
    session.execute(delete(Spectrum).where(Spectrum.mesh_id.in_(targets), Spectrum.k_max == k_max,
                                           Spectrum.laplacian == laplacian))
    session.execute(delete(Descriptor).where(Descriptor.mesh_id.in_(targets), Descriptor.key.in_(keys)))
    columns = ["k_max", "laplacian", "n_vertices", "k", "eigenvalues", "eigenvectors", "mass", "solver", "seconds",
               "n_components", "residual", "orthonormality"]
    session.execute(insert(Spectrum).from_select(["mesh_id", *columns], select(
        case(by_source, value=Spectrum.mesh_id), *(getattr(Spectrum, c) for c in columns)).where(
        Spectrum.mesh_id.in_(list(by_source)), Spectrum.k_max == k_max, Spectrum.laplacian == laplacian)))
    dcols = ["kind", "K", "T", "hks_c", "wks_sigma", "key", "vector"]
    session.execute(insert(Descriptor).from_select(["mesh_id", *dcols], select(
        case(by_source, value=Descriptor.mesh_id), *(getattr(Descriptor, c) for c in dcols)).where(
        Descriptor.mesh_id.in_(list(by_source)), Descriptor.key.in_(keys))))
    geometry = {m.id: m for m in session.scalars(select(Mesh).where(Mesh.id.in_(list(by_source))))}
    for target in session.scalars(select(Mesh).where(Mesh.id.in_(targets))):
        src = geometry[next(s for t, s in chunk if t == target.id)]
        target.n_vertices, target.n_faces, target.area = src.n_vertices, src.n_faces, src.area
        target.quality = target.quality if target.quality is not None else src.quality
        target.repair_log = target.repair_log if target.repair_log is not None else src.repair_log
        target.status, target.error, target.error_code = "done", None, None
