"""Measure the vertex count below which the dense solver beats shift-invert Lanczos (DENSE_MAX_VERTICES).

Times ``compute_spectrum`` with ``solver="dense"`` and with the best sparse solver (CHOLMOD when installed, else
SuperLU) on tori of increasing size (a smooth closed surface, like the meshes ScaleScope sees), for K = 150
(the default K_max) and K = 100; repetitions are interleaved so that background load hits both solvers alike.
Regular tori are symmetric (exactly repeated eigenvalues), the costly case for Lanczos (its inertia-checked
recovery of missed copies runs), so the crossover is conservative for scanned meshes. The crossover is decided on
CPU time (process time), which the load of other processes on this shared machine disturbs less than wall time.
Run with one BLAS thread:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/eigen_threshold.py

Writes bench/results/eigen_threshold.json and prints the crossover per K.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.meshgen import torus  # noqa: E402
from cli.bench import machine_info, write_result  # noqa: E402
from service.mesh import Mesh  # noqa: E402
from service.spectrum import _best_sparse, compute_spectrum  # noqa: E402

SIZES = [(13, 12), (16, 12), (20, 15), (24, 18), (28, 21), (32, 24), (36, 27), (40, 30), (48, 33)]
REPEATS = 3


def main() -> None:
    sparse = _best_sparse()
    rows = []
    for k in (150, 100):
        for n_major, n_minor in SIZES:
            mesh = Mesh(*torus(n_major, n_minor))
            if mesh.n_vertices < k + 2:
                continue
            times = {"dense": [], sparse: []}
            cpu = {"dense": [], sparse: []}
            for _ in range(REPEATS):
                for solver in times:
                    start, start_cpu = time.perf_counter(), time.process_time()
                    compute_spectrum(mesh, k, solver=solver)
                    times[solver].append(time.perf_counter() - start)
                    cpu[solver].append(time.process_time() - start_cpu)
            row = {"k": k, "n_vertices": mesh.n_vertices}
            row.update({f"{s}_median_s": statistics.median(t) for s, t in times.items()})
            row.update({f"{s}_median_cpu_s": statistics.median(t) for s, t in cpu.items()})
            rows.append(row)
            print(f"K={k:4d} n={mesh.n_vertices:5d} dense {row['dense_median_s']:.3f}s "
                  f"(cpu {row['dense_median_cpu_s']:.3f}s) {sparse} {row[f'{sparse}_median_s']:.3f}s "
                  f"(cpu {row[f'{sparse}_median_cpu_s']:.3f}s)", flush=True)
    crossover = {}
    for k in (150, 100):
        dense_wins = [r["n_vertices"] for r in rows
                      if r["k"] == k and r["dense_median_cpu_s"] <= r[f"{sparse}_median_cpu_s"]]
        crossover[k] = max(dense_wins) if dense_wins else None
        print(f"K={k}: dense is faster up to n={crossover[k]}")
    out = {
        "machine": {**machine_info(), "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()},
        "sparse_solver": sparse, "repeats": REPEATS, "rows": rows,
        "dense_faster_up_to": {str(k): v for k, v in crossover.items()},
    }
    print(f"wrote {write_result(ROOT / 'bench' / 'results' / 'eigen_threshold.json', out)}")


if __name__ == "__main__":
    main()
