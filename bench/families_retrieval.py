"""Retrieval of the four built-in families on the shared SHREC'11 (600 meshes, 30 classes): HKS and WKS (the
paper's, K = 100, T = 32) beside SI-HKS (K = 100, 16 frequencies) and ShapeDNA (K = 100), all from ONE K = 100
spectrum per mesh through ``service.descriptors`` and scored by ``service.retrieval.evaluate`` (leave-one-out).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/families_retrieval.py [--limit N]

Writes bench/results/families_retrieval.json (with the machine and the load average).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import descriptors as D  # noqa: E402
from service.datasets.labels import read_labels  # noqa: E402
from service.mesh import load_mesh  # noqa: E402
from service.retrieval import evaluate  # noqa: E402
from service.spectrum import compute_spectrum  # noqa: E402

FAMILIES = {
    "HKS": D.DescriptorParams("HKS", 100, 32),
    "WKS": D.DescriptorParams("WKS", 100, 32),
    "SIHKS": D.DescriptorParams("SIHKS", 100, D.SIHKS_T),
    "ShapeDNA": D.DescriptorParams("ShapeDNA", 100, D.SHAPEDNA_T),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=ROOT.parent / "shared" / "datasets" / "shrec11-simplified")
    parser.add_argument("--limit", type=int, default=None, help="first N meshes only (smoke run)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "families_retrieval.json")
    args = parser.parse_args()
    entries = read_labels(args.dataset)[: args.limit]
    load_before = os.getloadavg()[0]
    rows = {name: [] for name in FAMILIES}
    seconds = {name: 0.0 for name in FAMILIES}
    start = time.perf_counter()
    for i, entry in enumerate(entries):
        spectrum = compute_spectrum(load_mesh(entry.path), 100)
        for name, params in FAMILIES.items():
            t = time.process_time()
            rows[name].append(D.global_descriptor(spectrum, params))
            seconds[name] += time.process_time() - t
        if (i + 1) % 100 == 0:
            print(f"{i + 1}/{len(entries)} meshes ({time.perf_counter() - start:.0f} s)", flush=True)
    labels = np.asarray([e.label for e in entries])
    results = {}
    for name, vectors in rows.items():
        r = evaluate(np.stack(vectors), labels)
        results[name] = {"key": FAMILIES[name].key, "dims": int(np.stack(vectors).shape[1]), "mAP": r.mAP,
                         "P@5": r.p_at_5, "Top-1": r.top1, "descriptor_cpu_s_per_mesh": seconds[name] / len(entries)}
        print(f"{name:9s} {FAMILIES[name].key:22s} mAP {r.mAP:.4f}  P@5 {r.p_at_5:.4f}  Top-1 {r.top1:.4f}  "
              f"({1e3 * seconds[name] / len(entries):.1f} ms CPU per mesh)", flush=True)
    doc = {"benchmark": "families_retrieval", "dataset": str(args.dataset.name), "n_shapes": len(entries),
           "n_classes": int(np.unique(labels).size), "K": 100,
           "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                       "numpy": np.__version__, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
                       "load_1min_before": load_before, "load_1min_after": os.getloadavg()[0]},
           "wall_s": time.perf_counter() - start, "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
