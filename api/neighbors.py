"""Nearest shapes over HTTP: which descriptor, which weights, the shared index (``service.neighbors``), the answers.

``GET /api/v1/meshes/{id}/neighbors`` (one stored shape) and ``POST /api/v1/datasets/{id}/neighbors`` (up to
1,000 stored ids or raw vectors, one GEMM per block of rows). Distance: d_w(x, y) = sum_i w_i sum_{d in scale i}
(x_d - y_d)^2; for the built-in pooled descriptors scale i owns dims i and T + i (the paper's d_w), for an
imported set its ``scales`` map says which scale each dimension belongs to. Uniform weights are w = 1. Ties go to
the earlier upload (position). Answers equal a float64 brute-force ranking (see ``service/neighbors.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flask import jsonify, request
from sqlalchemy.orm import Session

from api import schemas
from api.datasets import require_dataset
from api.openapi import Blueprint, error_responses
from api.problems import Problem
from api.state import current_principal, db, rate_limit_reads, settings, state
from service import access
from service import descriptors as _descriptors
from service import neighbors as nn
from service.analysis.saliency import saliency_weights
from service.descriptors import DescriptorParams
from service.errors import NotFoundError
from service.pipeline import descriptor_grid
from service.storage import repository as repo

blp = Blueprint("neighbors", __name__, description="Nearest shapes (exact, weighted)")


@dataclass(frozen=True)
class Weights:
    """One weight per scale: ``values`` (S,) float64, non-negative, or None for the plain distance."""

    kind: str  # uniform | saliency | explicit
    values: np.ndarray | None
    analysis_id: int | None = None

    def as_list(self, S: int) -> list[float]:
        return [1.0] * S if self.values is None else [float(x) for x in self.values]


@dataclass(frozen=True)
class Choice:
    """The descriptor a request ranks by: its stored key, length D, scale of every dimension, saliency name."""

    name: str  # the key of its saliency in an analysis' results (HKS, WKS, or the imported NAME)
    key: str  # descriptors.key
    D: int
    scales: np.ndarray  # (D,) int64 in [0, S)
    n_scales: int


def parse_weights(spec: str, *, T: int, kind: str, session: Session, readable: int | None = None) -> Weights:
    """``uniform`` | ``saliency:<analysis id>`` | ``w0,w1,...`` (exactly T = number of scales, finite, >= 0).
    Saliency weights are :func:`service.analysis.saliency.saliency_weights` (uniform 1/S when no scale is positive).

    ``kind`` names the descriptor's saliency in the analysis' results (``HKS``, ``WKS`` or an imported NAME);
    ``readable``: a dataset this request's caller was already found to read (its standing is not asked again).
    """
    spec = spec.strip()
    if spec == "uniform":
        return Weights("uniform", None)
    if spec.startswith("saliency:"):
        raw_id = spec.partition(":")[2].strip()
        if not raw_id.isdigit() or not 0 < int(raw_id) < 2**31:
            raise Problem(400, f"weights={spec!r}: expected saliency:<analysis id>, e.g. saliency:3",
                          code="invalid_weights")
        return saliency_of(session, int(raw_id), T=T, kind=kind, readable=readable)
    parts = spec.split(",")
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError as exc:
        raise Problem(400, f"weights={spec[:80]!r}: expected 'uniform', 'saliency:<analysis id>' or {T} "
                           "comma-separated numbers", code="invalid_weights") from exc
    if values.size != T:
        raise Problem(400, f"weights: {values.size} numbers given, the descriptor has T={T} scales",
                      code="invalid_weights")
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        raise Problem(400, "weights must be finite and non-negative", code="invalid_weights")
    if not values.sum() > 0:
        raise Problem(400, "weights must not all be zero (every distance would be 0)", code="invalid_weights")
    return Weights("explicit", values)


def saliency_of(session: Session, analysis_id: int, *, T: int, kind: str, readable: int | None) -> Weights:
    """The ``saliency:<analysis_id>`` weights (:func:`parse_weights`): one row and one vector of its results read,
    not the whole document; 404 ``analysis_not_found`` also for an analysis of someone else's private dataset."""
    found = repo.neighbor_saliency(session, analysis_id, kind)
    missing = NotFoundError(f"analysis {analysis_id} does not exist", kind="analysis")  # as service.access says it
    if found is None:
        raise missing
    dataset_id, status, has_results, saliency = found
    if dataset_id != readable:
        access.require_dataset_access(session, current_principal(), dataset_id, not_found=missing)
    if status != "done" or not has_results:
        raise Problem(409, f"analysis {analysis_id} has no results yet (status {status})", code="analysis_not_done")
    if saliency is None:
        raise Problem(409, f"analysis {analysis_id} has no {kind} saliency", code="saliency_missing")
    if len(saliency) != T:
        raise Problem(409, f"analysis {analysis_id} has a {kind} saliency over {len(saliency)} scales, "
                           f"the descriptor has T={T}: pass T={len(saliency)}", code="saliency_mismatch")
    return Weights("saliency", saliency_weights(saliency), analysis_id)


def builtin_choice(args: dict) -> Choice | None:
    """The built-in family of the request (None: ``descriptor`` names an imported set); its key, length and scale
    map are :func:`service.descriptors.resolve`'s (K defaults to the server's, T to what the workers store)."""
    if args["descriptor"] not in _descriptors.FAMILIES:
        return None
    found = builtin_resolved(args)
    return Choice(found.params.kind, found.key, found.D, found.scales, found.n_scales)


def builtin_resolved(args: dict) -> _descriptors.Resolved:
    """A request's built-in family resolved: K the server's by default, T what the workers store (the server's T
    for HKS and WKS, the family's own for SIHKS and ShapeDNA). 400 for an impossible set."""
    cfg = settings()
    try:
        return _descriptors.resolve(args["descriptor"], args.get("K") or cfg.k, args.get("T") or None,
                                    hks_c=args.get("hks_c", "4pi2"), wks_sigma=args.get("wks_sigma", "paper"),
                                    default_T=cfg.t)
    except ValueError as exc:
        raise Problem(400, str(exc), code="invalid_descriptor_parameters") from exc


def builtin_params(args: dict) -> DescriptorParams:
    """The parameters of a request's built-in family (:func:`builtin_resolved`)."""
    return builtin_resolved(args).params


def imported_choice(dataset_id: int, name: str, meta: tuple[int, int, list[int]] | None) -> Choice:
    """Set ``name`` of the dataset from its ``(n_dims, n_scales, scales)`` (400 when there is no such set)."""
    if meta is None:
        raise Problem(400, f"dataset {dataset_id} has no descriptor {name!r}: use a built-in family "
                           f"({', '.join(_descriptors.FAMILIES)}) or the NAME of an imported set",
                      code="unknown_descriptor")
    return Choice(name, name, meta[0], np.asarray(meta[2], dtype=np.int64), meta[1])


def resolve_descriptor(session: Session, dataset_id: int, args: dict) -> Choice:
    """A built-in family with its parameters, or a descriptor set imported into the dataset (400 otherwise)."""
    choice = builtin_choice(args)
    if choice is not None:
        return choice
    row = repo.get_descriptor_set(session, dataset_id, args["descriptor"])
    return imported_choice(dataset_id, args["descriptor"],
                           None if row is None else (int(row.n_dims), int(row.n_scales), list(row.scales)))


def reads_only(session: Session) -> Session:
    """A neighbours request only reads: statements in autocommit, without the BEGIN and COMMIT round trips
    (each sees the latest commit; the index checks its answer rows against the database in any case)."""
    session.connection(execution_options={"isolation_level": "AUTOCOMMIT"})
    return session


def index() -> nn.NeighborIndex:
    return state().index


def search(session: Session, dataset_id: int, choice: Choice, Q: np.ndarray, weights: Weights, k: int,
           exclude: list[int | None], state: tuple[int, int] | None = None, *, label_key: str = "label"
           ) -> tuple[list[list[dict]], int]:
    """Answers (response items) for the queries Q (B, D) and the number of shapes compared. ``label_key``:
    ``label`` for a ``schemas.Neighbor`` to dump, ``class`` for JSON as dumped (:func:`answer`)."""
    wd = nn.dimension_weights(weights.values, choice.scales)
    answers, n_live = index().search(session, dataset_id, choice.key, choice.D, Q, wd, k, exclude, state,
                                     reuse=weights.kind != "explicit")
    return [
        [{"rank": i + 1, "id": m, "name": name, label_key: label, "distance": d}
         for i, (m, d, name, label) in enumerate(zip(a.mesh_ids, a.distances, a.names, a.labels, strict=False))]
        for a in answers
    ], n_live


def answer(doc: dict):
    """The response as it would be dumped by its schema (``schemas.Neighbors``/``NeighborsBatchResult``, which
    still document it): every value is already plain JSON, and marshmallow's per-field dump of up to 1,000 x k
    neighbours cost more than the search at 100 queries."""
    return jsonify(doc)


def header_doc(*, dataset_id: int, choice: Choice, weights: Weights, n_live: int) -> dict:
    return {
        "dataset_id": dataset_id,
        "descriptor": choice.name,
        "parameters": choice.key,
        "weights": {"kind": weights.kind, "analysis_id": weights.analysis_id,
                    "values": weights.as_list(choice.n_scales)},
        "collection_size": n_live,
    }


def descriptor_missing(mesh_id: int, status: str, choice: Choice) -> Problem:
    cfg = settings()
    return Problem(409, f"mesh {mesh_id} has no {choice.key} descriptor (status {status}); descriptors exist for "
                        f"(K, T) in {descriptor_grid(cfg.k, cfg.t)} and for the imported sets",
                   code="descriptor_missing")


@blp.route("/api/v1/meshes/<id:mesh_id>/neighbors", methods=["GET"])
@blp.arguments(schemas.NeighborsQuery(), location="query")  # one instance: not built per request
@blp.response(200, schemas.Neighbors)
@error_responses(blp, 404, 409, 429)
def mesh_neighbors(args, mesh_id: int):
    """The k nearest shapes of the mesh's dataset, other than the mesh itself, nearest first.

    `descriptor`: a built-in family (with `K`, `T`, `hks_c`, `wks_sigma`) or the NAME of a set imported into
    the dataset. `weights`: `uniform` (squared Euclidean distance), `saliency:<analysis id>` (w_i = max(s_i, 0) /
    sum_j max(s_j, 0) from that analysis's saliency of this descriptor; uniform 1/S when no scale is positive, as in
    the analysis) or one non-negative number per scale;
    the weighted distance is sum_i w_i sum_{d in scale i} (x_d - y_d)^2 (for HKS/WKS scale i owns dims i and
    T + i). Exact: equal to a float64 brute-force ranking; ties go to the earlier upload. 409 when the mesh
    has no such descriptor yet (still computing, failed, or another K/T).
    """
    builtin = builtin_choice(args)
    key = builtin.key if builtin is not None else args["descriptor"]
    with db() as session:
        reads_only(session)
        # one query for the mesh, its vector, the dataset's version and the imported set's scale map
        row = repo.neighbor_request(session, mesh_id, key, None if builtin is not None else key)
        access.require_mesh_dataset(session, current_principal(), mesh_id, None if row is None else row["dataset_id"])
        dataset_id = row["dataset_id"]
        choice = builtin or imported_choice(dataset_id, key, row["set"])
        weights = parse_weights(args["weights"], T=choice.n_scales, kind=choice.name, session=session,
                                readable=dataset_id)
        if row["vector"] is None or row["status"] != "done":
            raise descriptor_missing(mesh_id, row["status"], choice)
        q = np.frombuffer(row["vector"], dtype="<f8")[None, :]
        (items,), n_live = search(session, dataset_id, choice, q, weights, args["k"], [mesh_id], row["state"],
                                  label_key="class")
        return answer({**header_doc(dataset_id=dataset_id, choice=choice, weights=weights, n_live=n_live),
                       "query": {"id": mesh_id, "name": row["name"], "class": row["label"]}, "neighbors": items})


@blp.route("/api/v1/datasets/<id:dataset_id>/neighbors", methods=["POST"])
@blp.arguments(schemas.NeighborsBatch(), location="json")  # one instance: not built per request
@blp.response(200, schemas.NeighborsBatchResult)
@error_responses(blp, 400, 404, 409, 422, 429)
def batch_neighbors(body, dataset_id: int):
    """Up to 1,000 neighbour queries in one request, answered in order (one matrix product per block of rows).

    Each query is `{"id": <mesh id of this dataset>}` (its own shape is never returned) or
    `{"vector": [D numbers]}` (a raw descriptor of the chosen descriptor's length D). `k`, `descriptor`,
    `weights`, `K`, `T`, `hks_c`, `wks_sigma` as in `GET /api/v1/meshes/{id}/neighbors`, for every query. 422
    for more than 1,000 queries (`too_many_queries`), a vector of the wrong length (`vector_length`) or with
    non-finite values (`non_finite_vector`); 400 for `k` out of [1, 1000], no queries or a query that is not
    exactly one of id/vector; 404 for ids not in the dataset; 409 for a shape without that descriptor. Each
    query counts as one read against the read rate limit.
    """
    queries = body["queries"]
    if len(queries) > schemas.MAX_BATCH_QUERIES:
        raise Problem(422, f"{len(queries)} queries: at most {schemas.MAX_BATCH_QUERIES} per request",
                      code="too_many_queries")
    rate_limit_reads(len(queries) - 1)  # the request itself already counted one
    with db() as session:
        reads_only(session)
        require_dataset(session, dataset_id)
        choice = resolve_descriptor(session, dataset_id, body)
        weights = parse_weights(body["weights"], T=choice.n_scales, kind=choice.name, session=session,
                                readable=dataset_id)
        Q = np.empty((len(queries), choice.D), dtype=np.float64)
        exclude: list[int | None] = [None] * len(queries)
        ids = [q["id"] for q in queries if "id" in q]
        stored = repo.neighbor_query_vectors(session, dataset_id, choice.key, ids) if ids else {}
        unknown = sorted({i for i in ids if i not in stored})
        if unknown:
            raise Problem(404, f"meshes {unknown[:20]} are not in dataset {dataset_id}", code="mesh_not_found")
        missing = sorted({i for i in ids if stored[i][0] is None or stored[i][3] != "done"})
        if missing:
            raise Problem(409, f"meshes {missing[:20]} have no {choice.key} descriptor yet", code="descriptor_missing")
        docs = []
        for j, q in enumerate(queries):
            if "id" in q:
                vec, name, label, _ = stored[q["id"]]
                Q[j] = np.frombuffer(vec, dtype="<f8")
                exclude[j] = q["id"]
                docs.append({"index": j, "id": q["id"], "name": name, "class": label})
                continue
            v = np.asarray(q["vector"], dtype=np.float64)
            if v.shape[0] != choice.D:
                raise Problem(422, f"queries[{j}].vector has {v.shape[0]} values, descriptor {choice.key} has "
                                   f"D={choice.D}", code="vector_length")
            if not np.all(np.isfinite(v)):
                raise Problem(422, f"queries[{j}].vector has non-finite values", code="non_finite_vector")
            Q[j] = v
            docs.append({"index": j})
        answers, n_live = search(session, dataset_id, choice, Q, weights, body["k"], exclude, label_key="class")
        return answer({**header_doc(dataset_id=dataset_id, choice=choice, weights=weights, n_live=n_live),
                       "results": [{"query": d, "neighbors": a} for d, a in zip(docs, answers, strict=False)]})


def rate_limited_request() -> bool:
    """Reads that count against the read rate: every GET under /api/ and the neighbours batch."""
    return request.path.startswith("/api/") and (
        request.method == "GET" or (request.method == "POST" and request.path.endswith("/neighbors")))
