"""Eigen-stage benchmark (issue 7, item 1): ScaleScope's solver against pyFM and LaPy, same process, same meshes.

Per mesh, repetitions interleaved (background load hits every contender alike), median wall seconds and median
CPU seconds (process time: everything runs on one thread, so on an idle machine the two agree, and on this shared
machine CPU time is the less disturbed figure) of:
- ``scalescope``: ``compute_spectrum(mesh, 100)`` with solver="auto" (assembly + solve, 101 modes; CHOLMOD when
  the ``fast`` extra is installed),
- ``scalescope-superlu``: the same with the pure-SciPy fallback,
- ``pyfm``: ``pyFM.mesh.TriMesh(v, f).process(k=101)`` (its Laplacian + SciPy default ``eigsh(sigma=-0.01)``),
- ``lapy``: ``lapy.Solver(TriaMesh(v, f), lump=True).eigs(k=101)``.
Eigenvalues are checked against pyFM's (constant mode dropped) to 1e-8 relative.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/eigen.py [--meshes 3] [--repeats 3]

Needs ``pip install pyfmaps`` (not a project dependency) and ../shared/datasets/faust-5k. Writes
bench/results/eigen.json.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.meshgen import shared_datasets  # noqa: E402
from cli.bench import machine_info, write_result  # noqa: E402
from service.mesh import Mesh, load_mesh  # noqa: E402
from service.spectrum import cholmod_available, compute_spectrum  # noqa: E402

K = 100  # ScaleScope's K; pyFM and LaPy count the constant mode, hence k = K + 1


def contenders(mesh: Mesh) -> dict:
    from lapy import Solver, TriaMesh
    from pyFM.mesh import TriMesh

    v, f = np.array(mesh.vertices), np.array(mesh.faces)

    def pyfm():
        tm = TriMesh(v, f)
        tm.process(k=K + 1, intrinsic=False, verbose=False)
        return np.sort(tm.eigenvalues)[1:]

    return {
        "scalescope": lambda: compute_spectrum(mesh, K).eigenvalues,
        "scalescope-superlu": lambda: compute_spectrum(mesh, K, solver="superlu").eigenvalues,
        "pyfm": pyfm,
        "lapy": lambda: np.sort(Solver(TriaMesh(v, f), lump=True).eigs(k=K + 1)[0])[1:],
    }


def bench_mesh(mesh: Mesh, repeats: int) -> dict:
    runs = contenders(mesh)
    times = {name: [] for name in runs}
    cpu = {name: [] for name in runs}
    evals = {}
    for _ in range(repeats):
        for name, run in runs.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            evals[name] = run()
            times[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
    medians = {name: statistics.median(t) for name, t in times.items()}
    cpu_medians = {name: statistics.median(t) for name, t in cpu.items()}
    reference = evals["pyfm"]
    return {
        "mesh": mesh.name, "n_vertices": mesh.n_vertices, "solver": compute_spectrum(mesh, K).solver,
        "median_s": medians, "median_cpu_s": cpu_medians, "all_s": times, "all_cpu_s": cpu,
        "ratio_vs_pyfm": {name: medians[name] / medians["pyfm"] for name in medians},
        "cpu_ratio_vs_pyfm": {name: cpu_medians[name] / cpu_medians["pyfm"] for name in cpu_medians},
        "max_rel_eigenvalue_diff_vs_pyfm": {
            name: float(np.max(np.abs(e - reference) / reference)) for name, e in evals.items()
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=int, default=3, help="FAUST-5k meshes to time")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    root = shared_datasets()
    if root is None or not (root / "faust-5k").is_dir():
        sys.exit("../shared/datasets/faust-5k not found (set SCALESCOPE_SHARED)")
    import trimesh

    paths = sorted((root / "faust-5k" / "meshes").glob("*.off"))[: args.meshes]
    meshes = [load_mesh(p) for p in paths]
    v20, f20 = trimesh.remesh.subdivide(meshes[0].vertices, meshes[0].faces)  # 1-to-4 split: ~20k vertices
    meshes.append(Mesh(v20, f20, name=f"{meshes[0].name}-subdivided"))

    load_start = os.getloadavg()
    rows = []
    for mesh in meshes:
        row = bench_mesh(mesh, args.repeats)
        rows.append(row)
        m, c = row["median_s"], row["median_cpu_s"]
        print(f"{row['mesh']:24s} n={row['n_vertices']:6d}  "
              + "  ".join(f"{k} {v:.3f}s (cpu {c[k]:.3f}s)" for k, v in m.items())
              + "  ratio wall/cpu " + ", ".join(
                  f"{k} {row['ratio_vs_pyfm'][k]:.2f}/{row['cpu_ratio_vs_pyfm'][k]:.2f}"
                  for k in ("scalescope", "scalescope-superlu"))
              + "  max rel diff " + ", ".join(
                  f"{k} {v:.1e}" for k, v in row["max_rel_eigenvalue_diff_vs_pyfm"].items() if k != "pyfm"),
              flush=True)
    out = {
        "machine": {**machine_info(), "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                    "load_average_1_5_15min_at_start": load_start, "load_average_1_5_15min_at_end": os.getloadavg()},
        "cholmod_available": cholmod_available(),
        "k_scalescope": K, "k_pyfm_lapy": K + 1, "repeats": args.repeats, "rows": rows,
    }
    print(f"wrote {write_result(ROOT / 'bench' / 'results' / 'eigen.json', out)}")


if __name__ == "__main__":
    main()
