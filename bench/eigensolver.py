"""Eigensolver benchmark (issue 27): the compiled Lanczos step against the two-GEMV step, same process, same meshes.

``compute_spectrum(mesh, 150, solver="qdldl")`` (the default install's backend, K_max = 150) on FAUST-5k meshes
with ``service.lanczos.GRAM_SCHMIDT`` = "blas" (the previous step: Gram-Schmidt as two GEMVs over the basis) and
"compiled" (one numba sweep per step), the two alternated per mesh (ABBA order across repetitions, so background
load hits both alike). CPU seconds by ``time.process_time`` (one thread), wall beside it. ``--processes 2`` runs
two copies at once (each its own process, the same meshes), the case where two solves share the 8 MiB L3.
Eigenvalues of the two variants are compared (max relative difference) and both certificates recorded.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/eigensolver.py [--meshes 10] [--repeats 3] [--processes 1|2]

Needs ../shared/datasets/faust-5k. Writes bench/results/eigensolver.json (eigensolver_2proc.json with 2 processes).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.meshgen import shared_datasets  # noqa: E402
from cli.bench import machine_info, write_result  # noqa: E402
from service import lanczos  # noqa: E402
from service.mesh import load_mesh  # noqa: E402
from service.spectrum import compute_spectrum  # noqa: E402

K = 150
VARIANTS = ("blas", "compiled")


def run(n_meshes: int, repeats: int) -> dict:
    """Per variant: CPU and wall seconds of every (repeat, mesh) solve, and the eigenvalue comparison."""
    paths = sorted((shared_datasets() / "faust-5k" / "meshes").glob("*.off"))[:n_meshes]
    meshes = [load_mesh(p) for p in paths]
    for variant in VARIANTS:  # untimed warm-up: numba's cache, the first factorisation's imports
        lanczos.GRAM_SCHMIDT = variant
        compute_spectrum(meshes[0], K, solver="qdldl")
    cpu = {v: [] for v in VARIANTS}
    wall = {v: [] for v in VARIANTS}
    evals, certs = {}, {v: [] for v in VARIANTS}
    for rep in range(repeats):
        for mesh in meshes:
            for variant in VARIANTS if rep % 2 == 0 else VARIANTS[::-1]:
                lanczos.GRAM_SCHMIDT = variant
                start, start_cpu = time.perf_counter(), time.process_time()
                spec = compute_spectrum(mesh, K, solver="qdldl")
                cpu[variant].append(time.process_time() - start_cpu)
                wall[variant].append(time.perf_counter() - start)
                if rep == 0:
                    evals[(variant, mesh.name)] = spec.eigenvalues
                    certs[variant].append([spec.residual, spec.orthonormality])
                    assert spec.solver == "lanczos-qdldl", spec.solver
    diff = max(float(np.max(np.abs(evals[("compiled", m.name)] / evals[("blas", m.name)] - 1))) for m in meshes)
    return {"meshes": [m.name for m in meshes], "cpu_s": cpu, "wall_s": wall, "certificates": certs,
            "max_rel_eigenvalue_diff": diff}


def summary(result: dict) -> dict:
    cpu, wall = result["cpu_s"], result["wall_s"]
    out = {f"median_cpu_ms_{v}": 1e3 * statistics.median(cpu[v]) for v in VARIANTS}
    out.update({f"median_wall_ms_{v}": 1e3 * statistics.median(wall[v]) for v in VARIANTS})
    out["cpu_ratio_compiled_over_blas"] = sum(cpu["compiled"]) / sum(cpu["blas"])
    pairs = zip(cpu["compiled"], cpu["blas"], strict=True)
    out["median_pairwise_cpu_ratio"] = statistics.median(c / b for c, b in pairs)
    out["wall_ratio_compiled_over_blas"] = sum(wall["compiled"]) / sum(wall["blas"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--processes", type=int, default=1, choices=(1, 2))
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    root = shared_datasets()
    if root is None or not (root / "faust-5k").is_dir():
        sys.exit("../shared/datasets/faust-5k not found (set SCALESCOPE_SHARED)")
    if args.child:
        print(json.dumps(run(args.meshes, args.repeats)))
        return
    load_start = os.getloadavg()
    if args.processes == 1:
        results = [run(args.meshes, args.repeats)]
    else:
        cmd = [sys.executable, __file__, "--child", "--meshes", str(args.meshes), "--repeats", str(args.repeats)]
        children = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(args.processes)]
        results = [json.loads(child.communicate()[0]) for child in children]
    rows = [{**r, **summary(r)} for r in results]
    for i, row in enumerate(rows):
        print(f"process {i}: median CPU blas {row['median_cpu_ms_blas']:.1f} ms, compiled "
              f"{row['median_cpu_ms_compiled']:.1f} ms; CPU ratio (sums) {row['cpu_ratio_compiled_over_blas']:.3f}, "
              f"wall ratio {row['wall_ratio_compiled_over_blas']:.3f}; max rel eigenvalue diff "
              f"{row['max_rel_eigenvalue_diff']:.1e}", flush=True)
    out = {"machine": {**machine_info(), "load_average_1_5_15min_at_start": load_start,
                       "load_average_1_5_15min_at_end": os.getloadavg()},
           "k": K, "solver": "qdldl", "meshes": args.meshes, "repeats": args.repeats, "processes": args.processes,
           "rows": rows}
    name = "eigensolver.json" if args.processes == 1 else f"eigensolver_{args.processes}proc.json"
    print(f"wrote {write_result(ROOT / 'bench' / 'results' / name, out)}")


if __name__ == "__main__":
    main()
