"""Descriptor benchmark (issue 7, item 2): all 18 sensitivity descriptor sets per mesh, from ONE cached spectrum
at K_max = 150 against recomputing the eigenpairs for each K in {50, 100, 150}.

Per mesh, repetitions interleaved, median wall and CPU seconds of:
- ``cached``: ``compute_spectrum(mesh, 150)`` once, then ``descriptor_sets`` (truncation per K, one matrix
  product per kind and K); also ``cached_sets_only``: the descriptor step alone, the spectrum already stored;
- ``per_K``: for each K, ``compute_spectrum(mesh, K)`` and the HKS/WKS sets of that K (what a caller without a
  spectrum cache does).
Both paths must give the same 18 descriptors (max abs difference reported; eigenvector signs do not matter,
descriptors depend on phi**2).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/descriptors.py [--meshes 3] [--repeats 3] [--quick] [--out PATH]

``--quick``: two 642-vertex perturbed spheres, one repetition (a smoke run, no dataset needed).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cli.bench import write_result  # noqa: E402
from service.descriptors import SENSITIVITY_GRID, descriptor_sets  # noqa: E402
from service.mesh import Mesh, load_mesh  # noqa: E402
from service.spectrum import compute_spectrum  # noqa: E402

K_VALUES = sorted({K for K, _ in SENSITIVITY_GRID})


def shared_root() -> Path | None:
    """``$SCALESCOPE_SHARED`` or the ``shared/datasets`` folder beside the checkout."""
    import os

    env = os.environ.get("SCALESCOPE_SHARED")
    root = Path(env) if env else ROOT.parent / "shared" / "datasets"
    return root if root.is_dir() else None


def quick_meshes(count: int = 2) -> list[Mesh]:
    """Icospheres (642 vertices) with seeded radial bumps: no symmetric multiplets, so truncation is exact."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3)
    v0, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)
    meshes = []
    for i in range(count):
        rng = np.random.default_rng(i)
        radius = 1.0 + 0.15 * np.sin(v0 @ rng.normal(size=3) * 3.0) + 0.02 * rng.random(len(v0))
        meshes.append(Mesh(v0 * radius[:, None], faces, name=f"bumpy-sphere-{i}"))
    return meshes


def cached(mesh: Mesh) -> dict:
    return descriptor_sets(compute_spectrum(mesh, max(K_VALUES)), grid=SENSITIVITY_GRID)


def per_K(mesh: Mesh) -> dict:
    out = {}
    for K in K_VALUES:
        spectrum = compute_spectrum(mesh, K)
        out.update(descriptor_sets(spectrum, grid=[(k, T) for k, T in SENSITIVITY_GRID if k == K]))
    return out


def timed(fn, *args):
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn(*args)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def bench_mesh(mesh: Mesh, repeats: int) -> dict:
    spectrum = compute_spectrum(mesh, max(K_VALUES))  # for the sets-only timing (the stored-spectrum case)
    runs = {"cached": lambda: cached(mesh), "per_K": lambda: per_K(mesh),
            "cached_sets_only": lambda: descriptor_sets(spectrum, grid=SENSITIVITY_GRID)}
    wall = {k: [] for k in runs}
    cpu = {k: [] for k in runs}
    results = {}
    for _ in range(repeats):
        for name, run in runs.items():
            results[name], w, c = timed(run)
            wall[name].append(w)
            cpu[name].append(c)
    a, b = results["cached"], results["per_K"]
    assert len(a) == len(b) == 18, (len(a), len(b))
    diff = max(float(np.max(np.abs(a[p] - b[p]))) for p in a)
    med = {k: statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    return {
        "mesh": mesh.name, "n_vertices": mesh.n_vertices, "n_sets": len(a),
        "median_wall_s": med, "median_cpu_s": med_cpu, "all_wall_s": wall,
        "ratio_cached_vs_per_K": med["cached"] / med["per_K"],
        "ratio_cached_vs_per_K_cpu": med_cpu["cached"] / med_cpu["per_K"],
        "max_abs_descriptor_diff": diff,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=int, default=3, help="FAUST-5k meshes to time")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="two small synthetic meshes, one repetition")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "descriptors.json"))
    args = parser.parse_args()
    if args.quick:
        meshes, repeats, source = quick_meshes(2), 1, "synthetic bumpy spheres (642 vertices)"
    else:
        root = shared_root()
        if root is None or not (root / "faust-5k").is_dir():
            sys.exit("faust-5k not found: set SCALESCOPE_SHARED or put shared/datasets beside the checkout")
        paths = sorted((root / "faust-5k" / "meshes").glob("*.off"))[: args.meshes]
        meshes, repeats, source = [load_mesh(p) for p in paths], args.repeats, "faust-5k"
    rows = []
    for mesh in meshes:
        row = bench_mesh(mesh, repeats)
        rows.append(row)
        m = row["median_wall_s"]
        print(f"{row['mesh']:22s} n={row['n_vertices']:5d}  cached {m['cached']:.3f}s  per-K {m['per_K']:.3f}s  "
              f"sets-only {m['cached_sets_only'] * 1000:.1f}ms  ratio {row['ratio_cached_vs_per_K']:.2f}  "
              f"max diff {row['max_abs_descriptor_diff']:.1e}", flush=True)
    summary = {
        "median_ratio_cached_vs_per_K": statistics.median(r["ratio_cached_vs_per_K"] for r in rows),
        "median_sets_only_ms": 1000 * statistics.median(r["median_wall_s"]["cached_sets_only"] for r in rows),
        "max_abs_descriptor_diff": max(r["max_abs_descriptor_diff"] for r in rows),
    }
    path = write_result(args.out, {"benchmark": "descriptors", "source": source, "grid": SENSITIVITY_GRID,
                                   "repeats": repeats, "summary": summary, "rows": rows})
    print(f"summary {summary}\nwrote {path}")


if __name__ == "__main__":
    main()
