"""Why point clouds retrieve below their meshes (issue 24's 0.75 goal): the robust point-cloud Laplacian's
neighbour count, and which of its two matrices (stiffness, mass) costs the retrieval, on the same shapes.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/cloud_laplacian.py [--poses 4] [--neighbors 8,12,16,30]

FAUST-5k (every subject's first ``--poses`` poses): each mesh's own 5,000 vertices are its point cloud, so the
cloud and the mesh share their points and their matrices can be swapped. Modes, each a leave-one-out retrieval
of the chosen shapes among themselves (HKS and WKS, K = 100, T = 32, the paper's pooling):

- ``mesh``: cotangent stiffness and lumped mass (the paper's path);
- ``cloud nn=N``: Sharp and Crane's point-cloud Laplacian from N nearest neighbours (``service.laplacian``;
  the product uses ``ROBUST_NEIGHBORS``);
- ``mesh L + cloud M`` / ``cloud L + mesh M`` (with the first ``--neighbors`` value): one matrix of each.

Writes bench/results/cloud_laplacian.json (with the machine and the load average).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cli.bench import write_result  # noqa: E402
from service import descriptors as D  # noqa: E402
from service.datasets.labels import read_labels  # noqa: E402
from service.laplacian import ROBUST_NEIGHBORS, cotangent_stiffness, lumped_mass, robust_matrices  # noqa: E402
from service.mesh import load_mesh  # noqa: E402
from service.retrieval import evaluate  # noqa: E402
from service.spectrum import solve_eigenproblem  # noqa: E402

K, T = 100, 32


def descriptors(stiffness, mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-norm pooled HKS and WKS (2T,) each from the K smallest positive eigenpairs (one zero mode dropped:
    the shapes are connected)."""
    evals, evecs, _ = solve_eigenproblem(stiffness, mass, K + 1)
    evals, evecs = evals[1:], evecs[:, 1:]
    out = []
    for per_vertex in (D.hks(evals, evecs, T, "4pi2"), D.wks(evals, evecs, T, "paper")):
        pooled = D.pool(per_vertex)
        out.append(pooled / np.linalg.norm(pooled))
    return out[0], out[1]


def matrices(V: np.ndarray, F: np.ndarray, mode: str, neighbors: int):
    """(stiffness, mass) of one mode (see the module docstring)."""
    no_faces = np.empty((0, 3), dtype=np.int64)
    mesh = (cotangent_stiffness(V, F), lumped_mass(V, F)) if mode != "cloud" else None
    cloud = robust_matrices(V, no_faces, n_neighbors=neighbors) if mode != "mesh" else None
    return {"mesh": lambda: mesh, "cloud": lambda: cloud, "meshL+cloudM": lambda: (mesh[0], cloud[1]),
            "cloudL+meshM": lambda: (cloud[0], mesh[1])}[mode]()


def run_mode(shapes, labels: np.ndarray, mode: str, neighbors: int) -> dict:
    started, hks, wks = time.process_time(), [], []
    for V, F in shapes:
        h, w = descriptors(*matrices(V, F, mode, neighbors))
        hks.append(h)
        wks.append(w)
    return {"mode": mode, "n_neighbors": None if mode == "mesh" else neighbors,
            "HKS_mAP": evaluate(np.stack(hks), labels).mAP, "WKS_mAP": evaluate(np.stack(wks), labels).mAP,
            "cpu_s": time.process_time() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=ROOT.parent / "shared" / "datasets" / "faust-5k")
    parser.add_argument("--poses", type=int, default=4, help="poses per subject (FAUST has 10)")
    parser.add_argument("--neighbors", default=f"12,16,{ROBUST_NEIGHBORS}", help="comma-separated neighbour counts")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "cloud_laplacian.json")
    args = parser.parse_args()
    counts = [int(x) for x in args.neighbors.split(",")]
    entries = [e for e in read_labels(args.dataset) if int(e.path.stem[-3:]) % 10 < args.poses]
    meshes = [load_mesh(e.path) for e in entries]
    shapes = [(m.vertices, m.faces) for m in meshes]
    labels = np.asarray([e.label for e in entries])
    load_before, started = os.getloadavg()[0], time.perf_counter()
    plan = [("mesh", counts[0])] + [("cloud", n) for n in counts] + [("meshL+cloudM", counts[0]),
                                                                        ("cloudL+meshM", counts[0])]
    rows = []
    for mode, n in plan:
        rows.append(run_mode(shapes, labels, mode, n))
        r = rows[-1]
        print(f"{mode:13s} nn={r['n_neighbors']!s:4s} HKS {r['HKS_mAP']:.3f} WKS {r['WKS_mAP']:.3f} "
              f"({r['cpu_s']:.0f} CPU s)", flush=True)
    mesh = rows[0]
    for r in rows:
        r["HKS_ratio"], r["WKS_ratio"] = r["HKS_mAP"] / mesh["HKS_mAP"], r["WKS_mAP"] / mesh["WKS_mAP"]
    path = write_result(args.out, {"benchmark": "cloud_laplacian", "dataset": args.dataset.name,
                                   "n_shapes": len(entries), "n_classes": int(np.unique(labels).size), "K": K, "T": T,
                                   "load_1min_before": load_before, "load_1min_after": os.getloadavg()[0],
                                   "wall_s": time.perf_counter() - started, "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
