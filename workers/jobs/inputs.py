"""The analysis job's inputs: every descriptor matrix it analyses, in one row order, read from the database."""

from __future__ import annotations

import dataclasses

import numpy as np

from service.analysis.request import AnalysisRequest
from service.descriptors import KINDS, stored_T
from service.errors import AnalysisError
from service.pipeline import descriptor_grid, descriptor_keys
from service.storage import repository as repo
from service.usecases import laplacian_keys


def load_inputs(session, dataset_id: int, dataset_name: str,
                request: AnalysisRequest) -> tuple[repo.DescriptorMatrices, dict[str, np.ndarray]]:
    """The descriptor matrices an analysis needs, every one in the same row order (mesh position), and the scale
    maps of the non-HKS/WKS ones. HKS and WKS (and the sensitivity grid) come in ONE query; any other NAME (an
    imported set, SIHKS, ShapeDNA) through ``repository.load_descriptor_set_matrix``; rows are the shapes that
    have every requested descriptor."""
    names = request.names
    others = [n for n in names if n not in KINDS]
    # the paper's suite reads HKS and WKS only: meshes stored before SIHKS/ShapeDNA existed still count
    keys = (list(descriptor_keys(descriptor_grid(request.K, request.T), request.hks_c, families=False))
            if any(n in KINDS for n in names) else [])
    laplacian = request.laplacian  # one Laplacian's descriptors, never a mix
    if laplacian != "cotan" and any(stored_T(n.split("/")[0], 1) is not None for n in others):
        raise AnalysisError(f"--laplacian {laplacian} analyses HKS and WKS (and imported sets) only")
    bulk = _builtin_matrices(session, dataset_id, keys, laplacian)
    sets = {name: _named_set(session, dataset_id, dataset_name, name, request) for name in others}
    if bulk is None:  # only named sets: the first one's rows, intersected below
        first = sets[others[0]]
        bulk = repo.DescriptorMatrices(mesh_ids=[int(i) for i in first.mesh_ids], names=list(first.names),
                                       labels=list(first.labels), positions=[int(p) for p in first.positions],
                                       matrices={})
    keep = np.asarray(bulk.mesh_ids, dtype=np.int64)
    for m in sets.values():
        keep = keep[np.isin(keep, m.mesh_ids)]
    if keep.size == 0:
        raise AnalysisError(_nothing_to_analyse(dataset_name, keys, others, sets))
    rows = np.flatnonzero(np.isin(np.asarray(bulk.mesh_ids, dtype=np.int64), keep))
    matrices = {k: v[rows] for k, v in bulk.matrices.items()}
    for name, m in sets.items():
        at = {int(i): j for j, i in enumerate(m.mesh_ids)}
        matrices[name] = np.asarray(m.X)[[at[int(i)] for i in keep]]
    out = repo.DescriptorMatrices(mesh_ids=[int(i) for i in keep], names=[bulk.names[r] for r in rows],
                                  labels=[bulk.labels[r] for r in rows], positions=[bulk.positions[r] for r in rows],
                                  matrices=matrices)
    return out, {name: np.asarray(m.scales, dtype=np.int64) for name, m in sets.items()}


def _builtin_matrices(session, dataset_id: int, keys: list[str], laplacian: str) -> repo.DescriptorMatrices | None:
    """HKS / WKS at ``keys`` of one Laplacian, named by their cotan keys (as the suite names them); None when no
    built-in descriptor is analysed."""
    if not keys:
        return None
    bulk = repo.load_descriptor_matrices(session, dataset_id, laplacian_keys(keys, laplacian))
    if laplacian != "cotan":
        stored = (bulk.matrices[k] for k in laplacian_keys(keys, laplacian))
        bulk = dataclasses.replace(bulk, matrices=dict(zip(keys, stored, strict=True)))
    return bulk


def _named_set(session, dataset_id: int, dataset_name: str, name: str, request: AnalysisRequest):
    # the analysis' T is the default: a bare SIHKS / ShapeDNA gets the family's own stored T (descriptors.resolve)
    try:
        return repo.load_descriptor_set_matrix(session, dataset_id, name, K=request.K, hks_c=request.hks_c,
                                               default_T=request.T)
    except repo.NotFoundError as exc:
        raise AnalysisError(f"dataset {dataset_name!r}: {exc.detail}") from exc


def _nothing_to_analyse(dataset_name: str, keys: list[str], others: list[str], sets: dict) -> str:
    families = [n for n in others if stored_T(n.split("/")[0], 1) is not None and len(sets[n].mesh_ids) == 0]
    hint = (f" ({', '.join(families)}: computed only with SCALESCOPE_FAMILIES on, the default; `scalescope "
            f"compute --dataset {dataset_name}` with it on derives them from the stored spectra)"
            if families else "")
    return f"dataset {dataset_name!r} has no finished shape with descriptors {', '.join(keys[:1] + others)}...{hint}"
