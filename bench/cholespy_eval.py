"""Does a self-contained wheel beat SuperLU for the default install? (issue 17) cholespy vs SuperLU vs CHOLMOD.

cholespy (a PyPI wheel bundling CHOLMOD, no system library) factorises SPD matrices only, so the eigen stage
could use it only on the SPD shift below the spectrum: its interior-shift attempt (an indefinite LDL^T) and the
inertia counts would stay on SuperLU. Measured here, same process, one BLAS thread, on FAUST-5k meshes:
- factor and single right-hand-side solve of L + 0.01 M for SuperLU, scikit-sparse's simplicial CHOLMOD and
  cholespy (CPU ms);
- the whole SuperLU solve (K_max = 150) with the interior attempt (the default) and without it (the path that
  cholespy could accelerate), and the cholespy estimate of that path: SPD-only SuperLU minus the solves' and the
  factorisation's difference.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/cholespy_eval.py [--meshes 6] [--out bench/results/cholespy_eval.json]

Needs `pip install cholespy` (and scikit-sparse for the CHOLMOD column).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from descriptors import shared_root  # noqa: E402

from cli.bench import write_result  # noqa: E402
from service import spectrum as S  # noqa: E402
from service.laplacian import cotangent_stiffness, lumped_mass  # noqa: E402
from service.mesh import load_mesh  # noqa: E402


def cpu_ms(fn, reps: int = 1) -> tuple[float, object]:
    t = time.process_time()
    for _ in range(reps):
        out = fn()
    return (time.process_time() - t) / reps * 1e3, out


def main() -> None:
    import cholespy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=int, default=6)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "cholespy_eval.json"))
    args = parser.parse_args()
    paths = sorted((shared_root() / "faust-5k" / "meshes").glob("*.off"))[: args.meshes]
    meshes = [load_mesh(p) for p in paths]
    rng = np.random.default_rng(0)
    kernels = {"superlu": [], "cholmod": [], "cholespy": []}
    for mesh in meshes:
        L, M = cotangent_stiffness(mesh.vertices, mesh.faces), lumped_mass(mesh.vertices, mesh.faces)
        A = (L + 0.01 * sp.diags(M)).tocsc()
        A.sort_indices()
        b = rng.standard_normal(A.shape[0])

        def cholespy_factor():
            return cholespy.CholeskySolverD(A.shape[0], A.indptr.astype(np.int32), A.indices.astype(np.int32),
                                            A.data.copy(), cholespy.MatrixType.CSC)

        def cholespy_solve(f):
            x = np.empty_like(b)
            f.solve(b, x)
            return x

        backends = {"superlu": (lambda: sla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}),
                                lambda f: f.solve(b)),
                    "cholespy": (cholespy_factor, cholespy_solve)}
        if S.cholmod_available():
            from sksparse.cholmod import cholesky

            backends["cholmod"] = (lambda: cholesky(A, mode="simplicial"), lambda f: f(b))
        for name, (factor, solve) in backends.items():
            f_ms, f = cpu_ms(factor)
            s_ms, x = cpu_ms(lambda: solve(f), reps=200)
            assert np.linalg.norm(A @ x - b) <= 1e-9 * np.linalg.norm(b)
            kernels[name].append({"factor_ms": f_ms, "solve_ms": s_ms})
    kernel = {k: {m: statistics.median(r[m] for r in v) for m in ("factor_ms", "solve_ms")}
              for k, v in kernels.items() if v}

    whole = {"superlu_interior_s": [], "superlu_spd_only_s": []}
    for _ in range(2):  # interleaved
        for label, min_modes in (("superlu_interior_s", 20), ("superlu_spd_only_s", 10**9)):
            S._INTERIOR_MIN_MODES = min_modes
            t = time.process_time()
            for mesh in meshes:
                S.compute_spectrum(mesh, 150, solver="superlu")
            whole[label].append((time.process_time() - t) / len(meshes))
    S._INTERIOR_MIN_MODES = 20
    med = {k: statistics.median(v) for k, v in whole.items()}
    steps = 240  # Lanczos steps of the SPD path at K_max = 150 (the interior attempt takes ~195)
    estimate = (med["superlu_spd_only_s"] - steps * (kernel["superlu"]["solve_ms"] - kernel["cholespy"]["solve_ms"])
                / 1e3 + (kernel["cholespy"]["factor_ms"] - kernel["superlu"]["factor_ms"]) / 1e3)
    summary = {"meshes": [p.name for p in paths], "kernel_cpu_ms_median": kernel,
               "whole_solve_cpu_s_per_mesh_median": med, "all": whole,
               "cholespy_spd_path_estimate_s": estimate,
               "cholespy_beats_default": estimate < med["superlu_interior_s"],
               "load_average_1m": os.getloadavg()[0]}
    print(summary)
    print(f"wrote {write_result(args.out, {'benchmark': 'cholespy_eval', 'summary': summary})}")


if __name__ == "__main__":
    main()
