"""Dashboard pages over every analysis: ``/analyses`` (all runs, sortable and filterable in the page) and
``/analyses/compare?ids=1,2,...`` (up to :data:`MAX_COMPARE` runs side by side: parameters, headline metrics,
verdicts, and the saliency curves drawn by ``static/compare.js`` on a shared axis).

Both read parts of the results documents only (``retrieval``, ``claims``, ``descriptors``, ``saliency``, ``config``:
JSON sub-documents selected in SQL, never the whole document with its curves and per-query numbers), and draw
nothing on the server, so a comparison costs a few small queries.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from typing import Any

import numpy as np
from flask import abort, render_template, request

from api.state import current_principal, db
from api.web.blueprint import bp, saliency_curves
from service import access
from service.descriptors import DEFAULT_DESCRIPTORS
from service.floats import finite_or_none
from service.storage import repository as repo

MAX_COMPARE = 8
VERDICTS = ("REPRODUCED", "CONTRADICTED", "INCONCLUSIVE", "NOT EVALUATED")
PARAMETERS = ("K", "T", "hks_c", "seed", "n_boot", "n_random", "descriptors", "primary", "use_finished",
              "exact_budget")
_PARTS = ("retrieval", "claims", "descriptors", "config")


def _rows(session, ids: list[int] | None = None, parts: tuple[str, ...] = _PARTS) -> list[dict[str, Any]]:
    """One dict per analysis (newest first) of the datasets the viewer may read: its columns and the named results
    sub-documents (None if absent)."""
    readable = access.readable_ids(session, current_principal())  # None: every dataset
    return repo.analysis_parts(session, parts, ids=ids, dataset_ids=readable)


def _primary(row: dict[str, Any]) -> str:
    return str((row.get("descriptors") or {}).get("primary") or (row.get("parameters") or {}).get("primary")
               or "WKS")


def _metric(row: dict[str, Any], method: str, key: str = "mAP") -> float | None:
    value = ((row.get("retrieval") or {}).get(method) or {}).get(key)
    return finite_or_none(value) if isinstance(value, (int, float)) else None


def summary(row: dict[str, Any], dataset_names: dict[int, str]) -> dict[str, Any]:
    """What the runs table shows of one analysis: parameters, headline metrics of its primary descriptor and its
    verdict counts."""
    params = row.get("parameters") or {}
    primary = _primary(row)
    claims = row.get("claims") or []
    counts = Counter(str(c.get("verdict")) for c in claims if isinstance(c, dict))
    analysed = (row.get("descriptors") or {}).get("analysed") or params.get("descriptors") or list(DEFAULT_DESCRIPTORS)
    config = row.get("config") or {}
    timings = row.get("timings") or {}
    return {
        "id": row["id"], "dataset_id": row["dataset_id"], "dataset": dataset_names.get(row["dataset_id"], "?"),
        "status": row["status"], "stage": row["stage"], "progress": float(row["progress"] or 0.0),
        "created_at": row["created_at"], "finished_at": row["finished_at"],
        "K": params.get("K"), "T": params.get("T"), "hks_c": params.get("hks_c"), "seed": params.get("seed"),
        "n_boot": params.get("n_boot"), "descriptors": ", ".join(map(str, analysed)), "primary": primary,
        "n_shapes": config.get("n_shapes"), "mAP": _metric(row, primary),
        "weighted_mAP": _metric(row, f"{primary} saliency-weighted"), "P5": _metric(row, primary, "P@5"),
        "top1": _metric(row, primary, "Top-1"), "verdicts": {v: counts.get(v, 0) for v in VERDICTS},
        "seconds": timings.get("analysis_job_seconds"),
    }


@bp.route("/analyses")
def runs_page():
    with db() as session:
        names = repo.dataset_names(session)
        runs = [summary(r, names) for r in _rows(session)]
    statuses = sorted({r["status"] for r in runs})
    datasets = sorted({r["dataset"] for r in runs})
    return render_template("analyses.html", runs=runs, verdicts=VERDICTS, statuses=statuses, datasets=datasets,
                           max_compare=MAX_COMPARE)


def _ids() -> list[int]:
    """The ``ids`` query argument: comma-separated (or repeated) analysis ids, distinct, 1 to MAX_COMPARE; 400
    for anything else."""
    raw = ",".join(request.args.getlist("ids"))
    try:
        ids = [int(x) for x in raw.split(",") if x.strip()]
    except ValueError:
        abort(400, "ids must be analysis ids separated by commas")
    ids = list(dict.fromkeys(i for i in ids if 0 < i < 2**31))
    if not ids or len(ids) > MAX_COMPARE:
        abort(400, f"compare 1 to {MAX_COMPARE} analyses (ids=1,2,...)")
    return ids


def _log_ratio(session, dataset_id: int, K: int, limit: int = 200) -> float | None:
    """Median ln(lambda_K / lambda_1) over (up to ``limit``) stored spectra of the dataset: where HKS times and WKS
    energies of scale index i lie for a typical shape (both grids span exactly that range)."""
    ratios = []
    for lam in repo.eigenvalue_samples(session, dataset_id, K, limit):
        if lam.size >= K and lam[0] > 0 and lam[K - 1] > lam[0]:
            ratios.append(math.log(lam[K - 1] / lam[0]))
    return float(np.median(ratios)) if ratios else None


def scale_axes(kind: str, S: int, log_ratio: float | None) -> dict[str, Any] | None:
    """The scale values of S scales of HKS or WKS at a typical shape (None for other descriptors):
    HKS ``log10(t lambda_1 / c)`` from -log10(lambda_K/lambda_1) to 0 (geometric times c/lambda_K .. c/lambda_1),
    WKS ``e - ln lambda_1`` from 0 to ln(lambda_K/lambda_1) (linear energies)."""
    if log_ratio is None or S < 2 or kind not in ("HKS", "WKS"):
        return None
    u = np.linspace(0.0, 1.0, S)
    if kind == "HKS":
        return {"label": "log10(t · λ1 / c)", "values": (-(1.0 - u) * log_ratio / math.log(10)).tolist()}
    return {"label": "e − ln λ1", "values": (u * log_ratio).tolist()}


def _compare_doc(session, ids: list[int]) -> dict[str, Any]:
    names = repo.dataset_names(session)
    rows = {r["id"]: r for r in _rows(session, ids, (*_PARTS, "saliency"))}
    missing = [i for i in ids if i not in rows]
    if missing:
        abort(404, f"no analysis {', '.join(map(str, missing))}")
    ratios: dict[tuple[int, int], float | None] = {}
    runs = []
    for i in ids:
        row = rows[i]
        K = int((row.get("parameters") or {}).get("K") or 100)
        key = (row["dataset_id"], K)
        if key not in ratios:
            ratios[key] = _log_ratio(session, *key)
        curves = {kind: {"values": values, "scale": scale_axes(kind, len(values), ratios[key])}
                  for kind, values in saliency_curves(row).items()}
        runs.append({**summary(row, names), "parameters": row.get("parameters") or {}, "saliency": curves,
                     "claims": {str(c.get("id")): str(c.get("verdict")) for c in (row.get("claims") or [])
                                if isinstance(c, dict)},
                     "retrieval": {m: v for m, v in (row.get("retrieval") or {}).items() if isinstance(v, dict)}})
    return {"runs": runs}


def _differs(values: list[Any]) -> bool:
    return len({json.dumps(v, sort_keys=True, default=str) for v in values}) > 1


@bp.route("/analyses/compare")
def compare_page():
    ids = _ids()
    with db() as session:
        doc = _compare_doc(session, ids)
    runs = doc["runs"]
    params = [(p, [r["parameters"].get(p) for r in runs]) for p in PARAMETERS
              if any(p in r["parameters"] for r in runs)]
    params = [("dataset", [r["dataset"] for r in runs]), ("shapes", [r["n_shapes"] for r in runs]), *params]
    methods = list(dict.fromkeys(m for r in runs for m in r["retrieval"]))
    methods = [(m, _differs([(r["retrieval"].get(m) or {}).get("mAP") for r in runs])) for m in methods]
    claims = list(dict.fromkeys(c for r in runs for c in r["claims"]))
    # JSON inside <script type="application/json">: "<", ">" and "&" escaped, so no name can close the element
    data = json.dumps(doc, default=str).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return render_template("compare.html", runs=runs, params=[(p, v, _differs(v)) for p, v in params],
                           methods=methods, claims=[(c, [r["claims"].get(c, "") for r in runs]) for c in claims],
                           differs=_differs, data=data, max_compare=MAX_COMPARE)
