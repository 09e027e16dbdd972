"""report.md's "Beyond the paper" section: Shapley values and pairwise scale interactions (the paper has no such
numbers, so no paper column)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.analysis.groups import group_slices
from service.report.cells import estimate_note, table
from service.report.claims import MissingResult, fmt


def _summary_items(node: Any, prefix: str, out: list[str], limit: int = 24) -> None:
    """Flatten a results sub-tree into "path: value" lines: scalars as numbers, numeric lists summarised."""
    if len(out) >= limit:
        return
    if isinstance(node, Mapping):
        for key, value in node.items():
            _summary_items(value, f"{prefix}.{key}" if prefix else str(key), out, limit)
        return
    if isinstance(node, (int, float)) and not isinstance(node, bool):
        out.append(f"`{prefix}` = {fmt(node, 4) if isinstance(node, float) else node}")
        return
    if isinstance(node, Sequence) and not isinstance(node, str):
        arr = np.asarray(node, dtype=object)
        try:
            values = np.asarray(node, dtype=float)
        except (TypeError, ValueError):
            out.append(f"`{prefix}`: {len(node)} entries")
            return
        if values.ndim == 1 and values.size and np.all(np.isfinite(values)):
            out.append(f"`{prefix}`: {values.size} values, sum {fmt(values.sum(), 4)}, max {fmt(values.max(), 4)} "
                       f"at index {int(values.argmax())}, min {fmt(values.min(), 4)} at index {int(values.argmin())}")
        elif values.ndim == 2:
            out.append(f"`{prefix}`: {values.shape[0]} x {values.shape[1]} matrix, max |value| "
                       f"{fmt(np.nanmax(np.abs(values)), 4)}")
        else:
            out.append(f"`{prefix}`: {arr.size} entries")
        return
    if isinstance(node, str):
        out.append(f"`{prefix}`: {node}")


def _shapley_lines(results: Mapping[str, Any], desc: str, doc: Mapping[str, Any]) -> list[str]:
    """Shapley values per scale group beside the single-scale saliency, the strongest scales, the sum check."""
    phi = np.asarray(doc["values"], dtype=float)
    se = np.asarray(doc.get("stderr") or np.full(phi.size, np.nan), dtype=float)
    sal = (results.get("saliency") or {}).get(desc)
    sal = np.asarray(sal, dtype=float) if sal is not None and len(sal) == phi.size else None
    rows = []
    for g, sl in group_slices(phi.size).items():
        rows.append((g, f"{sl.start}–{sl.stop - 1}", fmt(phi[sl].sum(), 4, signed=True),
                     fmt(float(np.sqrt(np.nansum(se[sl] ** 2))), 4),
                     fmt(sal[sl].sum(), 4, signed=True) if sal is not None else "n/a"))
    est = (results.get("estimates") or {}).get(f"shapley.{desc}")
    if isinstance(est, Mapping) and est.get("values") is not None:
        se = np.asarray(est["values"], dtype=float)  # permutation and query-sampling error together
    order = np.argsort(-phi, kind="stable")
    top = ", ".join(f"{i} ({fmt(phi[i], 4, signed=True)} ± {fmt(se[i], 4)})" for i in order[:3])
    low = ", ".join(f"{i} ({fmt(phi[i], 4, signed=True)} ± {fmt(se[i], 4)})" for i in order[::-1][:3])
    note = estimate_note(results, f"shapley.{desc}")
    lines = [f"**Shapley values of the {desc} scales for mAP** ({doc.get('n_permutations', '?')} sampled "
             f"permutations{'; ' + note + ', ± the s.e. shown' if note else ''}):", "",
             *table(("Scale group", "Scales", "sum of Shapley values", "its s.e.", "sum of saliency s_i"), rows,
                    "llrrr", name=f"shapley_{desc}"), "",
             f"Largest: scales {top}. Smallest: scales {low}."]
    if "mAP_full" in doc and "mAP_none" in doc:
        target = float(doc["mAP_full"]) - float(doc["mAP_none"])
        lines.append(f"Efficiency check: the values sum to {fmt(phi.sum(), 4)}; mAP_full - mAP_none = "
                     f"{fmt(doc['mAP_full'], 4)} - {fmt(doc['mAP_none'], 4)} = {fmt(target, 4)} "
                     f"({'equal' if abs(phi.sum() - target) < 1e-9 else 'NOT equal'}).")
    return lines + [""]


def _interaction_lines(desc: str, doc: Mapping[str, Any], results: Mapping[str, Any] | None = None) -> list[str]:
    """The strongest pairwise-masking interactions of one descriptor (with their error bars when estimated)."""
    est = ((results or {}).get("estimates") or {}).get(f"interactions.{desc}")
    se = np.asarray(est["matrix"], dtype=float) if isinstance(est, Mapping) and est.get("matrix") else None
    rows = [(e["i"], e["j"], fmt(e["interaction"], 4, signed=True)
             + (f" ± {fmt(se[e['i'], e['j']], 4)}" if se is not None else "")) for e in doc["strongest"]]
    note = estimate_note(results or {}, f"interactions.{desc}")
    lines = [f"**Pairwise masking interactions of the {desc} scales** (I_ij = drop(i, j) - drop(i) - drop(j); "
             f"{doc.get('n_pairs', '?')} pairs{'; ' + note + ', ± SE' if note else ''}), strongest first:", "",
             *table(("scale i", "scale j", "I_ij"), rows, "rrr", name=f"interactions_{desc}"), ""]
    matrix = doc.get("matrix")
    if matrix is not None:
        M = np.asarray(matrix, dtype=float)
        off = M[~np.eye(M.shape[0], dtype=bool)] if M.ndim == 2 and M.shape[0] == M.shape[1] else M.ravel()
        if off.size:
            lines += [f"Over all pairs: mean I_ij {fmt(off.mean(), 4, signed=True)}, {int((off > 0).sum() // 2)} "
                      f"pairs > 0 (masking both hurts more than the sum), {int((off < 0).sum() // 2)} pairs < 0 "
                      "(each scale partly carries the other's information).", ""]
    return lines


def beyond_the_paper(results: Mapping[str, Any]) -> list[str]:
    present = [k for k in ("shapley", "interactions") if results.get(k)]
    if not present:
        raise MissingResult("interactions / shapley")
    lines = ["## Beyond the paper: Shapley values and scale interactions", "",
             "The paper names single-scale masking's blindness to joint contributions as a limitation; these are "
             "the analysis's answers (no paper column: the paper has no such numbers).", ""]
    for key in present:
        node = results[key]
        for desc, doc in (node.items() if isinstance(node, Mapping) else []):
            try:
                if key == "shapley" and isinstance(doc, Mapping) and "values" in doc:
                    lines += _shapley_lines(results, str(desc), doc)
                    continue
                if key == "interactions" and isinstance(doc, Mapping) and "strongest" in doc:
                    lines += _interaction_lines(str(desc), doc, results)
                    continue
            except (KeyError, TypeError, ValueError):
                pass  # an unexpected layout: fall back to the generic summary below
            items: list[str] = []
            _summary_items(doc, f"{key}.{desc}", items)
            lines += [f"- {item}" for item in items] + [""]
    return lines
