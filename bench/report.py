"""Benchmark of the report (write_report) at 600 shapes: today's code beside a baseline commit, in one run.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/report.py [--baseline 2429059] [--repeats 3] [--out PATH]

Inputs: the shared SHREC'11-simplified set (600 meshes, 30 classes): spectra (K = 150) and HKS/WKS over the
sensitivity grid from the mesh files, then ``run_analysis`` (n_boot 1000), cached under ``--cache`` (the
inputs are not what is timed). Figure 6's provider returns the stored mesh and its per-vertex WKS from the
cached spectrum, as the analysis job's provider does from the database.

Timed: ``write_report(results, dir, mesh_provider=...)``, wall and CPU seconds (this process and its children:
the figures are drawn in a forked pool of 2). The baseline is the ``service/`` tree of ``--baseline`` (git
archive into a temporary folder) run in a subprocess from there, with the same inputs, alternating with the
current code; the report's time includes Figure 6's mesh loading in both. Medians of ``--repeats``.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "datasets" / "shrec11-simplified"

_TIMER = r"""
import json, pickle, resource, sys, tempfile, time
sys.path.insert(0, sys.argv[1])
from service.report import write_report
results, meshes = pickle.load(open(sys.argv[2], "rb"))
provider = lambda c: meshes.get(c)
def cpu():
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime
write_report(results, tempfile.mkdtemp(), mesh_provider=provider)  # warm: imports, font cache
with tempfile.TemporaryDirectory() as out:
    t, c = time.perf_counter(), cpu()
    write_report(results, out, mesh_provider=provider)
    wall, cpu_s = time.perf_counter() - t, cpu() - c
    import pathlib
    files = sorted(str(p.relative_to(out)) for p in pathlib.Path(out).rglob("*") if p.is_file())
print(json.dumps({"wall": wall, "cpu": cpu_s, "files": files}))
"""


def build_inputs(cache: Path) -> Path:
    """(results, {class: (vertices, faces, per-vertex WKS)}) pickled at ``cache`` (computed once)."""
    if cache.is_file():
        return cache
    import csv

    import numpy as np

    sys.path.insert(0, str(ROOT))
    from service.analysis import Collection, run_analysis
    from service.descriptors import DescriptorParams, global_descriptor, per_vertex
    from service.mesh import load_mesh
    from service.pipeline import descriptor_grid
    from service.spectrum import compute_spectrum

    rows = list(csv.DictReader(open(DATA / "labels.csv")))
    names, labels, mats, first = [], [], {}, {}
    for row in rows:
        mesh = load_mesh(DATA / row["file"])
        spectrum = compute_spectrum(mesh, 150)
        for K, T in descriptor_grid(100, 32):
            for kind in ("HKS", "WKS"):
                params = DescriptorParams(kind, K, T)
                mats.setdefault(params.key, []).append(global_descriptor(spectrum, params))
        names.append(row["file"])
        labels.append(row["class"])
        if row["class"] not in first:
            wks = per_vertex(spectrum, DescriptorParams("WKS", K=100, T=32))
            first[row["class"]] = (mesh.vertices, mesh.faces, wks)
    coll = Collection(names, labels, {k: np.vstack(v) for k, v in mats.items()})
    results = json.loads(json.dumps(run_analysis(coll, K=100, T=32, n_boot=1000), default=float))
    results["config"] = {"K": 100, "T": 32, "hks_c": "4pi2", "dataset": "shrec11", "n_shapes": len(names),
                         "n_classes": len(first)}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(pickle.dumps((results, first)))
    return cache


def time_once(tree: Path, inputs: Path) -> dict:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", _TIMER, str(tree), str(inputs)], check=True, capture_output=True,
                         text=True, env=env, cwd=str(tree)).stdout
    return json.loads(out.strip().splitlines()[-1])


def median(values: list[float]) -> float:
    values = sorted(values)
    return values[len(values) // 2] if len(values) % 2 else 0.5 * (values[len(values) // 2 - 1]
                                                                    + values[len(values) // 2])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="2429059", help="commit whose report is the baseline")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "scalescope-bench-report.pkl")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "report.json")
    args = parser.parse_args()
    if not (DATA / "labels.csv").is_file():
        sys.exit(f"needs the shared SHREC'11 set at {DATA}")
    inputs = build_inputs(args.cache)
    load_start = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {"baseline": [], "current": []}
    sys.path.insert(0, str(ROOT))
    from bench import faultkit

    with tempfile.TemporaryDirectory() as tmp:  # the baseline's service/ folder, importable as ``service``
        trees = {"baseline": faultkit.commit_tree(args.baseline, Path(tmp) / "baseline", "service"), "current": ROOT}
        for _ in range(args.repeats):  # alternating, so machine load falls on both alike
            for name, tree in trees.items():
                runs[name].append({**time_once(tree, inputs), "load": os.getloadavg()[0]})
    doc = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                       "load_avg_1min": os.getloadavg()[0], "load_avg_1min_start": load_start},
           "baseline_commit": args.baseline, "repeats": args.repeats, "n_shapes": 600}
    for name, items in runs.items():
        doc[name] = {"wall_s": round(median([r["wall"] for r in items]), 3),
                     "cpu_s": round(median([r["cpu"] for r in items]), 3),
                     "wall_all": [round(r["wall"], 3) for r in items],
                     "cpu_all": [round(r["cpu"], 3) for r in items],
                     "load_1min_after_each": [round(r["load"], 2) for r in items], "files": items[0]["files"]}
    doc["wall_ratio_current_over_baseline"] = round(doc["current"]["wall_s"] / doc["baseline"]["wall_s"], 3)
    doc["cpu_ratio_current_over_baseline"] = round(doc["current"]["cpu_s"] / doc["baseline"]["cpu_s"], 3)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    for name in runs:
        print(f"{name:9s} wall {doc[name]['wall_s']:.2f} s  cpu {doc[name]['cpu_s']:.2f} s  "
              f"files {len(doc[name]['files'])}  (all walls {doc[name]['wall_all']})")
    print(f"ratio current/baseline: wall {doc['wall_ratio_current_over_baseline']}, "
          f"cpu {doc['cpu_ratio_current_over_baseline']}  (load {load_start:.2f} -> {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    main()
