"""Nearest shapes of an uploaded query mesh that is not stored: its descriptor is computed on the spot."""

from __future__ import annotations

import dataclasses

import numpy as np

from api import neighbors, schemas
from api.datasets import require_dataset
from api.meshes import read_and_validate, upload_k_max
from api.openapi import Blueprint, keyed
from api.problems import Problem
from api.state import db, rate_limit_uploads, settings
from service.descriptors import KINDS
from service.pipeline import compute_mesh

blp = Blueprint("search", __name__, description="Query by an uploaded mesh (not stored)")


@keyed(blp, "POST", "/api/v1/search", schemas.Neighbors, query=schemas.SearchQuery, body=schemas.SearchUpload,
       location="multipart", errors=(401, 404, 409, 413, 415, 422, 429))
def search(args, form):
    """The k nearest shapes of a dataset to an uploaded mesh, with the same parameters as `.../neighbors`.

    The query's spectrum and descriptor are computed during the request, so the mesh may have at most
    `search_max_vertices` vertices (server setting SCALESCOPE_SEARCH_MAX_VERTICES, 20,000 by default; 413
    beyond) and at least K_max + 1. Nothing is stored. `dataset`, `k`, `descriptor`, `weights`, `K`, `T` are
    query parameters; the multipart body holds `file`. It stores nothing but costs a spectrum solve, so it
    needs an API key and counts against the key's upload rate limit, like an upload.
    """
    cfg = settings()
    rate_limit_uploads(1)
    params = neighbors.builtin_params(args)
    k_max = upload_k_max()
    limit = min(cfg.search_max_vertices, cfg.max_vertices)
    name, fmt, data, *_ = read_and_validate(form["file"], max_vertices=limit, min_vertices=k_max + 1)
    with db() as session:
        require_dataset(session, args["dataset"])
        choice = neighbors.resolve_descriptor(session, args["dataset"], args)
        weights = neighbors.parse_weights(args["weights"], T=params.T, kind=params.kind, session=session)
    if params.K > k_max:
        raise Problem(409, f"K={params.K} exceeds the {k_max} eigenpairs the service computes",
                      code="parameters_not_computed")
    # The same path as the workers (same K_max solve, then truncation), so a stored copy is at distance ~0.
    computation = compute_mesh(data, fmt, k_max=k_max, hks_c=params.hks_c, name=name, grid=[(params.K, params.T)],
                               settings=dataclasses.replace(cfg, max_vertices=limit),
                               families=params.kind not in KINDS,  # only the one descriptor asked for
                               quality=False)  # a query mesh is not stored: its quality is never shown
    q = next((v for p, v in computation.descriptors.items() if p.key == params.key), None)
    if q is None:
        raise Problem(409, f"{params.key} is not a descriptor the service computes", code="parameters_not_computed")
    with db() as session:
        (items,), n_live = neighbors.search(session, args["dataset"], choice, np.asarray(q)[None, :], weights,
                                            args["k"], [None])
    return {"query": {"name": name, "n_vertices": computation.mesh.n_vertices},
            **neighbors.header_doc(dataset_id=args["dataset"], choice=choice, weights=weights, n_live=n_live),
            "neighbors": items}
