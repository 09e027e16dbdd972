"""The report's opening: what was analysed (the paper's HKS/WKS or one's own descriptors), a small-sample warning,
the verdict summary and the mesh-quality summary.

A report of an analysis without both HKS and WKS (e.g. an imported D2 audited with ``analyze --descriptor D2``)
is the descriptor's own report: the paper's columns and its HKS/WKS-only claims and tables do not apply, so they
are named once under "Not applicable" instead of filling rows with "n/a".
"""

from __future__ import annotations

import contextvars
from collections.abc import Mapping, Sequence
from typing import Any

from service.report import claims as claims_mod
from service.report.claims import Verdict, fmt

# The paper's sample (SHREC'11): 30 classes of 20. Below either bound the within-class bootstrap and the class-pair
# statistics rest on too few units for their intervals to decide a claim reliably.
SMALL_CLASSES = 10
SMALL_PER_CLASS = 10

_OWN = contextvars.ContextVar("report_own_descriptors", default=False)


def analysed(results: Mapping[str, Any]) -> list[str]:
    return [str(d) for d in ((results.get("descriptors") or {}).get("analysed") or ("HKS", "WKS"))]


def compares_paper(results: Mapping[str, Any]) -> bool:
    """True when the analysis has the paper's two descriptors (HKS and WKS), so its numbers sit beside the paper's."""
    return {"HKS", "WKS"} <= set(analysed(results))


def set_own(own: bool) -> contextvars.Token:
    return _OWN.set(own)


def reset_own(token: contextvars.Token) -> None:
    _OWN.reset(token)


def own_descriptors() -> bool:
    """Inside :func:`render_markdown` of an analysis without HKS and WKS: tables drop the paper's columns."""
    return _OWN.get()


class NotApplicable(LookupError):
    """A section that does not apply to the analysed descriptors (named once in the report, never as n/a rows)."""


def sample_size(results: Mapping[str, Any]) -> tuple[int | None, int | None]:
    """(shapes, classes) of the analysis, from the results or their ``config``; None where unknown."""
    config = results.get("config") or {}
    n = results.get("n_shapes") or config.get("n_shapes")
    k = results.get("n_classes") or config.get("n_classes")
    return (int(n) if n else None, int(k) if k else None)


def small_sample_warning(results: Mapping[str, Any]) -> list[str]:
    """A block quote at the top of the report when classes or shapes per class are too few to decide claims."""
    n, k = sample_size(results)
    if not n or not k:
        return []
    per_class = n / k
    if k >= SMALL_CLASSES and per_class >= SMALL_PER_CLASS:
        return []
    pairs = k * (k - 1) // 2
    return [f"> **Small sample: {k} classes, {per_class:.3g} shapes per class on average ({n} shapes).** "
            f"The intervals behind every verdict come from resampling so few queries per class (and the class-pair "
            f"statistics from {pairs} pairs of {k} classes) that they are wide and unstable: read REPRODUCED and "
            f"CONTRADICTED below as indications on this data, not as a test of the paper, which used 30 classes "
            f"of 20 shapes (this warning shows below {SMALL_CLASSES} classes or {SMALL_PER_CLASS} shapes per "
            "class).", ""]


def _keys(items: Sequence[Verdict]) -> str:
    return ", ".join(f"`{v.key}`" for v in items) or "none"


def split_verdicts(results: Mapping[str, Any], verdicts: Sequence[Verdict]) -> tuple[list[Verdict], list[Verdict]]:
    """(claims evaluated or evaluable here, claims that do not apply): without HKS and WKS every claim the results
    cannot evaluate is about them, hence not applicable; with both, a missing number is a gap, kept in the list."""
    if compares_paper(results):
        return list(verdicts), []
    return ([v for v in verdicts if v.verdict != claims_mod.NOT_EVALUATED],
            [v for v in verdicts if v.verdict == claims_mod.NOT_EVALUATED])


def summary_paragraph(results: Mapping[str, Any], verdicts: Sequence[Verdict]) -> list[str]:
    """The report's opening paragraph: how many of the paper's claims hold, which fail, which cannot be decided."""
    if not verdicts:
        return []
    applicable, skipped = split_verdicts(results, verdicts)
    by = {label: [v for v in applicable if v.verdict == label] for label in claims_mod.VERDICTS}
    if skipped:
        names = ", ".join(analysed(results))
        text = (f"**Summary.** Of the paper's {len(verdicts)} claims, {len(applicable)} apply to the descriptors "
                f"analysed ({names}); the other {len(skipped)} are about HKS and WKS and are not applicable here. "
                f"Of those that apply, {len(by[claims_mod.REPRODUCED])} hold (REPRODUCED")
    else:
        text = (f"**Summary.** Of the paper's {len(verdicts)} claims checked on this data, "
                f"{len(by[claims_mod.REPRODUCED])} hold (REPRODUCED")
    text += ": the 95% interval of the deciding quantity lies on the paper's side)"
    text += f", {len(by[claims_mod.CONTRADICTED])} fail (CONTRADICTED: {_keys(by[claims_mod.CONTRADICTED])})"
    text += (f" and {len(by[claims_mod.INCONCLUSIVE])} cannot be decided at this sample size (INCONCLUSIVE: "
             f"{_keys(by[claims_mod.INCONCLUSIVE])})")
    if by[claims_mod.NOT_EVALUATED]:
        text += (f"; {len(by[claims_mod.NOT_EVALUATED])} are not evaluated (their numbers are missing: "
                 f"{_keys(by[claims_mod.NOT_EVALUATED])})")
    return [text + ". Every claim, with its rule, is listed under \"The paper's claims on this data\".", ""]


def quality_paragraph(results: Mapping[str, Any]) -> list[str]:
    """How many shapes carry mesh defects, how many were repaired, the Laplacian, and whether the flagged shapes
    are retrieved differently from the rest (nothing when the results predate the ``quality`` key)."""
    q = results.get("quality")
    if not isinstance(q, Mapping) or not q.get("n_shapes"):
        return []
    n, flagged = int(q["n_shapes"]), int(q.get("n_flagged") or 0)
    counts = q.get("counts") or {}
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: (-int(kv[1]), kv[0])))
    text = f"**Mesh quality.** {flagged} of {n} shapes carry defects" + (f" ({kinds})" if kinds else "")
    repaired = q.get("repaired") or {}
    text += f"; {len(repaired)} were repaired before their spectrum was computed"
    lap = {k: int(v) for k, v in (q.get("laplacian") or {}).items() if v}
    if lap:
        text += "; Laplacian: " + ", ".join(f"{k} on {v}" for k, v in lap.items())
    text += "."
    ret = q.get("retrieval") or {}
    f, c, d = ret.get("flagged") or {}, ret.get("clean") or {}, ret.get("difference") or {}
    if f.get("mAP") is not None and c.get("mAP") is not None:
        lo, hi = d.get("lo"), d.get("hi")
        interval = f", 95% interval [{fmt(lo, 3, signed=True)}, {fmt(hi, 3, signed=True)}]" if (
            lo is not None and hi is not None) else " (no interval: too few resamples)"
        if lo is not None and hi is not None:
            verdict = ("the flagged shapes are retrieved worse than the rest" if hi < 0 else
                       "the flagged shapes are retrieved better than the rest" if lo > 0 else
                       "no difference can be told at this sample size")
        else:
            verdict = "undecided"
        text += (f" Retrieval ({ret.get('descriptor', '?')}): mean AP {fmt(f['mAP'])} over the {f.get('n')} flagged "
                 f"shapes against {fmt(c['mAP'])} over the other {c.get('n')}; difference "
                 f"{fmt(d.get('estimate'), 3, signed=True)}{interval}: {verdict}.")
    elif flagged == 0:
        text += " No shape is flagged, so retrieval has no flagged group to compare."
    return [text, ""]
