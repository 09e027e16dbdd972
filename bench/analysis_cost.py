"""CPU cost model of the whole suite at large N, from measured blocks (issue 12; when a full run does not fit).

Runs ``run_suite`` on a synthetic collection (20 per class, D = 64, S = 32) with a *sampling runner*: of every
group of tasks of the same kind (same variant list shape, same gallery), ONE task is computed for real and its
CPU time per query x gallery x variant unit is measured; the group's cost is that rate times the group's units.
The other tasks return NaN figures (the statistics are not the point here). The sum is the suite's CPU seconds
as the workers would spend them (one BLAS thread); the wall time with W worker processes on W free cores is
that sum / W (blocks are independent; the measured 1 -> 2 worker speed-up of bench/analysis_scale.py says how
close to that a real run gets). Peak RSS of this process (one block at a time) is the memory a worker needs.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/analysis_cost.py [--sizes 20000 50000] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.analysis.collection import Collection  # noqa: E402
from service.analysis.engine import DEFAULT_RECALL_LEVELS, compute_block  # noqa: E402
from service.analysis.suite import DEFAULT_EXACT_BUDGET, run_suite  # noqa: E402


def synthetic(n: int, D: int = 64, per_class: int = 20, seed: int = 0) -> Collection:
    rng = np.random.default_rng(seed)
    n_classes = n // per_class
    codes = np.arange(n) % n_classes
    X = np.abs(np.abs(rng.normal(size=(n_classes, D)))[codes] + 1.2 * rng.normal(size=(n, D)) * rng.random((n, 1)))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return Collection([f"s{i}" for i in range(n)], np.array([f"c{k}" for k in codes]), {"SYNTH": X})


def _n_rows(variants) -> int:
    return sum(int(v["upto"]) if "perm" in v else 1 for v in variants)


class SamplingRunner:
    def __init__(self):
        self.groups: dict = {}

    def run(self, problem, tasks, stage, progress=None):
        out = []
        for task in tasks:
            width = problem.n if task.get("members") is None else len(task["members"])
            kinds = tuple(sorted({next(k for k in ("full", "drop", "keep", "weights", "perm", "zero", "gemm")
                                       if k in v) for v in task["variants"]}))
            key = (stage, task["descriptor"], kinds, _n_rows(task["variants"]), width)
            units = len(task["rows"]) * width * _n_rows(task["variants"])
            g = self.groups.setdefault(key, {"tasks": 0, "units": 0, "measured_units": 0, "cpu_s": 0.0})
            g["tasks"] += 1
            g["units"] += units
            if g["measured_units"] == 0:
                t = time.process_time()
                res = compute_block(problem, task)
                g["cpu_s"] += time.process_time() - t
                g["measured_units"] += units
                out.append(res)
                continue
            rows = np.asarray(task["rows"])
            nan = np.full(rows.size, np.nan)
            res = {"rows": rows, "ap": {}, "p5": {}, "top1": {}, "pr": {}, "tier": None}
            for v in task["variants"]:
                names = [f"{v['name']}/{j}" for j in range(int(v["upto"]))] if "perm" in v else [v["name"]]
                for r in names:
                    res["ap"][r] = nan
                    if v.get("metrics"):
                        res["p5"][r], res["top1"][r] = nan, nan
                    if v.get("pr"):
                        res["pr"][r] = np.full((rows.size, DEFAULT_RECALL_LEVELS.size), np.nan)
            out.append(res)
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[20000, 50000])
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "analysis_cost.json"))
    args = parser.parse_args()
    doc = {"exact_budget": DEFAULT_EXACT_BUDGET, "cpus": os.cpu_count(), "rows": []}
    for n in args.sizes:
        runner = SamplingRunner()
        load_before, wall0 = [round(x, 2) for x in os.getloadavg()], time.perf_counter()
        try:
            run_suite(synthetic(n), descriptors=["SYNTH"], runner=runner)
        except Exception as exc:  # the NaN figures may upset a statistic: the blocks are what is measured
            note = f"assembly stopped on the NaN stand-ins: {type(exc).__name__}"
        else:
            note = "assembled"
        total_cpu = sum(g["cpu_s"] / g["measured_units"] * g["units"] for g in runner.groups.values())
        row = {"N": n, "estimated_suite_cpu_s": round(total_cpu, 1),
               "estimated_wall_s_2_free_cores": round(total_cpu / 2, 1),
               "units": sum(g["units"] for g in runner.groups.values()),
               "cpu_s_per_1e9_units": round(1e9 * sum(g["cpu_s"] for g in runner.groups.values())
                                            / sum(g["measured_units"] for g in runner.groups.values()), 2),
               "measured_cpu_s": round(sum(g["cpu_s"] for g in runner.groups.values()), 1),
               "peak_rss_mib_this_process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
               "groups": [{"stage": k[0][:20], "variant_rows": k[3], "gallery": k[4], **v}
                          for k, v in runner.groups.items()],
               "wall_s": round(time.perf_counter() - wall0, 1), "load_before": load_before,
               "load_after": [round(x, 2) for x in os.getloadavg()], "note": note}
        doc["rows"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "groups"}), flush=True)
        Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
