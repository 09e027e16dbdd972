"""Why point clouds retrieve below their meshes (issue 24's 0.75 goal), measured on the same shapes in one run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/cloud_laplacian.py [--poses 4] [--neighbors 12,16,30]

FAUST-5k (every subject's first ``--poses`` poses): each mesh's own ~5,000 vertices are its point cloud, so the
cloud and the mesh share their points and their matrices, eigenvalues and eigenvectors can be swapped. Every row
is a leave-one-out retrieval of the chosen shapes among themselves (HKS and WKS, K = 100, T = 32 unless the row
says otherwise, the paper's grids and pooling: ``service.descriptors``). Groups of rows (``group`` in the JSON):

- ``matrices``: ``mesh`` (cotangent stiffness + lumped mass, the paper's path); ``cloud`` with N neighbours
  (Sharp and Crane's point-cloud Laplacian, ``service.laplacian``; the product uses ``ROBUST_NEIGHBORS``);
  ``meshL+cloudM`` / ``cloudL+meshM`` (one matrix of each, first ``--neighbors`` value); ``robust mesh`` (the
  robust Laplacian of the mesh's own triangles: intrinsic Delaunay); ``mesh noise s`` (the mesh with seeded
  Gaussian vertex noise of s times its mean edge length: how fragile each family is to triangle-scale change).
- ``spectrum``: one solve each, eigenvalues of one and eigenvectors of the other, and the mesh's first 5
  eigenvectors with the cloud's above them (which part of the spectrum carries the loss).
- ``regions``: HKS/WKS pooled over the points of the densely sampled regions only (mesh lumped mass below
  ``DENSE`` times the mean vertex area: hands, feet, face) or over the rest only (where the information is).
- ``K``: both at K = 50 and 150 (each shape's own grid, as the paper's).
- ``shrec11`` (``--shrec-per-class`` > 0): SHREC'11-simplified, the first shapes of every class. Its meshes have
  ~250 vertices, below the goal's 2,000 points, so the cloud is ``bench/defectgen.py``'s ``point_cloud`` (the
  vertices plus area-uniform surface samples up to 2,000 points, seed = shape index); rows: the mesh, the cloud
  with each neighbour count, and the cloud's descriptors pooled over the mesh's own vertices only. Then
  ``shrec11 subdivided``: each mesh midpoint-subdivided twice (the same surface, ~4,000 vertices) and the cloud of
  those same vertices, as on FAUST.
- ``operator`` (``--probe`` shapes): where the cloud's operator departs from the mesh's, by region: the pointwise
  residual of mesh eigenfunctions under the cloud's operator, the share of each point's nearest neighbours that
  lie more than 3 mesh edges away (another finger or toe), and the flatness of the neighbourhoods.

Writes bench/results/cloud_laplacian.json (with the machine and the load average).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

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
K_SWEEP = (50, 150)
DENSE = 0.35  # a point is "dense" when its mesh lumped mass is below this share of the mean vertex area
NOISE = (0.01, 0.03, 0.1)  # vertex noise, times the mesh's mean edge length
NO_FACES = np.empty((0, 3), dtype=np.int64)


def pooled(evals: np.ndarray, evecs: np.ndarray, k: int = K, rows: np.ndarray | None = None):
    """Unit-norm pooled HKS and WKS (2T,) each from the k smallest positive eigenpairs of (evals (m,), evecs
    (n, m)), the zero mode first (dropped: the shapes are connected); ``rows``: pool over those points only."""
    lam, phi = evals[1:k + 1], evecs[:, 1:k + 1]
    out = []
    for per_vertex in (D.hks(lam, phi, T, "4pi2"), D.wks(lam, phi, T, "paper")):
        out.append(D.pool(per_vertex if rows is None else per_vertex[rows]))
    return out[0], out[1]


def mean_edge(V: np.ndarray, F: np.ndarray) -> float:
    return float(np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2).mean())


def matrices(V: np.ndarray, F: np.ndarray, mode: str, neighbors: int, rng: np.random.Generator):
    """(stiffness, mass) of one ``matrices`` mode (see the module docstring)."""
    if mode.startswith("mesh noise"):
        W = V + rng.normal(scale=float(mode.split()[-1]) * mean_edge(V, F), size=V.shape)
        return cotangent_stiffness(W, F), lumped_mass(W, F)
    if mode == "robust mesh":
        return robust_matrices(V, F)
    mesh = (cotangent_stiffness(V, F), lumped_mass(V, F)) if mode != "cloud" else None
    cloud = robust_matrices(V, NO_FACES, n_neighbors=neighbors) if mode != "mesh" else None
    return {"mesh": lambda: mesh, "cloud": lambda: cloud, "meshL+cloudM": lambda: (mesh[0], cloud[1]),
            "cloudL+meshM": lambda: (cloud[0], mesh[1])}[mode]()


def score(group: str, mode: str, hks: list, wks: list, labels: np.ndarray, **extra) -> dict:
    row = {"group": group, "mode": mode, "HKS_mAP": evaluate(np.stack(hks), labels).mAP,
           "WKS_mAP": evaluate(np.stack(wks), labels).mAP, **extra}
    shown = " ".join(f"{k}={v}" for k, v in extra.items() if k != "cpu_s")
    print(f"{group:9s} {mode:34s} {shown:14s} HKS {row['HKS_mAP']:.3f} WKS {row['WKS_mAP']:.3f}", flush=True)
    return row


def run_matrices(shapes, labels, mode: str, neighbors: int, keep: bool = False):
    """One ``matrices`` row; with ``keep`` also each shape's (eigenvalues (K_max + 1,), eigenvectors (n, K_max + 1)
    float32, mass (n,)) for the derived groups."""
    started, hks, wks, kept = time.process_time(), [], [], []
    rng = np.random.default_rng(24)
    n_modes = (max(K_SWEEP) if keep else K) + 1
    for V, F in shapes:
        stiffness, mass = matrices(V, F, mode, neighbors, rng)
        evals, evecs, _ = solve_eigenproblem(stiffness, mass, n_modes)
        h, w = pooled(evals, evecs)
        hks.append(h)
        wks.append(w)
        if keep:
            kept.append((evals, evecs.astype(np.float32), mass))
    row = score("matrices", mode, hks, wks, labels, n_neighbors=None if not mode.startswith(("cloud", "meshL"))
                else neighbors, cpu_s=round(time.process_time() - started, 1))
    return row, kept


def derived_rows(mesh, cloud, dense, labels) -> list[dict]:
    """The ``spectrum``, ``regions`` and ``K`` groups from the kept mesh and cloud eigenpairs (no new solve)."""
    def rows_of(group, mode, pairs, **extra):
        hw = [pooled(*p) for p in pairs]
        return score(group, mode, [h for h, _ in hw], [w for _, w in hw], labels, **extra)

    def vecs(s):
        return s[1].astype(np.float64)

    def low_mesh(m, c):
        return np.hstack([vecs(m)[:, :6], vecs(c)[:, 6:]])

    pairs = list(zip(mesh, cloud, strict=True))
    out = [rows_of("spectrum", "cloud eigenvalues + mesh eigenvectors", [(c[0], vecs(m)) for m, c in pairs]),
           rows_of("spectrum", "mesh eigenvalues + cloud eigenvectors", [(m[0], vecs(c)) for m, c in pairs]),
           rows_of("spectrum", "mesh eigenvectors 1-5, cloud's above", [(m[0], low_mesh(m, c)) for m, c in pairs])]
    for name, spectra in (("mesh", mesh), ("cloud", cloud)):
        for region, pick in (("dense points only", lambda d: d), ("other points only", lambda d: ~d)):
            hw = [pooled(s[0], vecs(s), rows=pick(d)) for s, d in zip(spectra, dense, strict=True)]
            out.append(score("regions", f"{name}, {region}", [h for h, _ in hw], [w for _, w in hw], labels))
        for k in K_SWEEP:
            hw = [pooled(s[0], vecs(s), k) for s in spectra]
            out.append(score("K", name, [h for h, _ in hw], [w for _, w in hw], labels, K=k))
    return out


def mesh_hops_within(F: np.ndarray, n: int, hops: int) -> sp.csr_matrix:
    """(n, n) bool: vertices at most ``hops`` mesh edges apart."""
    i, j = F.ravel(), np.roll(F, -1, axis=1).ravel()
    step = sp.coo_matrix((np.ones(2 * i.size + n), (np.r_[i, j, np.arange(n)], np.r_[j, i, np.arange(n)])),
                         shape=(n, n)).tocsr()
    reach = step
    for _ in range(hops - 1):
        reach = reach @ step
    return reach > 0


def operator_probe(V: np.ndarray, F: np.ndarray, neighbors: int, mesh_spectrum, dense: np.ndarray) -> dict:
    """Where the cloud's operator departs from the mesh's (dense vs other points), one shape; see the docstring."""
    from scipy.spatial import cKDTree

    stiffness, mass = robust_matrices(V, NO_FACES, n_neighbors=neighbors)
    evals, evecs, mesh_mass = mesh_spectrum[0], mesh_spectrum[1].astype(np.float64), mesh_spectrum[2]
    out = {"dense_point_share": float(dense.mean()),
           "dense_area_share": float(mesh_mass[dense].sum() / mesh_mass.sum())}
    for k in (5, 20, 50):
        phi = evecs[:, k]
        # |L_c phi / M_c - lambda phi| against lambda times phi's RMS: ~0 where the cloud's operator is the mesh's
        rms = np.sqrt(mesh_mass @ phi**2 / mesh_mass.sum())
        resid = np.abs(stiffness @ phi / mass - evals[k] * phi) / (evals[k] * rms)
        out[f"residual_phi{k}_dense"] = float(np.median(resid[dense]))
        out[f"residual_phi{k}_other"] = float(np.median(resid[~dense]))
    _, idx = cKDTree(V).query(V, k=neighbors + 1)
    near = mesh_hops_within(F, len(V), 3)
    within = np.asarray(near[np.repeat(np.arange(len(V)), idx.shape[1]), idx.ravel()]).reshape(idx.shape)
    offsets = V[idx] - V[:, None, :]
    spread = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", offsets, offsets))
    flatness = spread[:, 0] / spread.sum(axis=1)  # 0 on a plane, 1/3 for an isotropic blob
    for region, rows in (("dense", dense), ("other", ~dense)):
        out[f"points_with_a_neighbour_beyond_3_hops_{region}"] = float((~within[rows]).any(axis=1).mean())
        out[f"neighbourhood_flatness_{region}"] = float(np.median(flatness[rows]))
    return out


def subdivide(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint subdivision, each triangle into 4 (the same piecewise flat surface, ~4x the vertices): (n', 3),
    (4m, 3)."""
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = inverse.ravel().reshape(3, -1) + len(V)  # midpoints of edges (0,1), (1,2), (2,0) of every face
    a, b, c = mid
    faces = np.vstack([np.c_[F[:, 0], a, c], np.c_[a, F[:, 1], b], np.c_[c, b, F[:, 2]], np.c_[a, b, c]])
    return np.vstack([V, 0.5 * (V[unique[:, 0]] + V[unique[:, 1]])]), faces


def _shrec_variant(group: str, shapes, clouds, labels: np.ndarray, counts: list[int]) -> list[dict]:
    """A mesh row (cotangent) and, per neighbour count, the cloud's row (and, when the cloud has more points than
    the mesh, its descriptors pooled over the mesh's vertices, which come first); ratios against the mesh row."""
    started, mesh = time.process_time(), [pooled(*solve_eigenproblem(cotangent_stiffness(V, F), lumped_mass(V, F),
                                                                   K + 1)[:2]) for V, F in shapes]
    rows = [score(group, "mesh", [h for h, _ in mesh], [w for _, w in mesh], labels,
                  n_points=int(np.median([len(V) for V, _ in shapes])), cpu_s=round(time.process_time() - started, 1))]
    for n in counts:
        started, full, own = time.process_time(), [], []
        for P, (V, _) in zip(clouds, shapes, strict=True):
            evals, evecs, _ = solve_eigenproblem(*robust_matrices(P, NO_FACES, n_neighbors=n), K + 1)
            full.append(pooled(evals, evecs))
            own.append(pooled(evals, evecs, rows=np.arange(len(V))))
        cpu = round(time.process_time() - started, 1)
        rows.append(score(group, "cloud", [h for h, _ in full], [w for _, w in full], labels, n_neighbors=n,
                          n_points=int(np.median([len(P) for P in clouds])), cpu_s=cpu))
        if len(clouds[0]) > len(shapes[0][0]):
            rows.append(score(group, "cloud, pooled over the mesh's vertices", [h for h, _ in own],
                              [w for _, w in own], labels, n_neighbors=n))
    for r in rows:
        r["HKS_ratio"], r["WKS_ratio"] = r["HKS_mAP"] / rows[0]["HKS_mAP"], r["WKS_mAP"] / rows[0]["WKS_mAP"]
        r["n_shapes"] = len(shapes)
    return rows


def shrec_rows(dataset: Path, per_class: int, counts: list[int]) -> list[dict]:
    """The ``shrec11`` and ``shrec11 subdivided`` groups (see the module docstring)."""
    from bench.defectgen import apply_defect

    entries, seen = [], {}
    for e in read_labels(dataset):
        seen[e.label] = seen.get(e.label, 0) + 1
        if seen[e.label] <= per_class:
            entries.append(e)
    labels = np.asarray([e.label for e in entries])
    shapes = [(m.vertices, m.faces) for m in (load_mesh(e.path) for e in entries)]
    clouds = [apply_defect(V, F, "point_cloud", np.random.default_rng(i))[0] for i, (V, F) in enumerate(shapes)]
    rows = _shrec_variant("shrec11", shapes, clouds, labels, counts)
    fine = [subdivide(*subdivide(V, F)) for V, F in shapes]
    return rows + _shrec_variant("shrec11 subdivided", fine, [V for V, _ in fine], labels, counts)


def faust_rows(dataset: Path, poses: int, counts: list[int], n_probe: int) -> tuple[list[dict], list[dict], dict]:
    """The FAUST groups (``matrices``, ``spectrum``, ``regions``, ``K``), the ``operator`` probe, the set's size."""
    entries = [e for e in read_labels(dataset) if int(e.path.stem[-3:]) % 10 < poses]
    shapes = [(m.vertices, m.faces) for m in (load_mesh(e.path) for e in entries)]
    labels = np.asarray([e.label for e in entries])
    mesh_row, mesh_kept = run_matrices(shapes, labels, "mesh", counts[0], keep=True)
    cloud_row, cloud_kept = run_matrices(shapes, labels, "cloud", counts[0], keep=True)
    rows = [mesh_row, cloud_row]
    for mode, n in [("cloud", n) for n in counts[1:]] + [("meshL+cloudM", counts[0]), ("cloudL+meshM", counts[0]),
                                                         ("robust mesh", counts[0])] + [(f"mesh noise {s}", 0)
                                                                                         for s in NOISE]:
        rows.append(run_matrices(shapes, labels, mode, n)[0])
    dense = [s[2] < DENSE * s[2].mean() for s in mesh_kept]
    rows += derived_rows(mesh_kept, cloud_kept, dense, labels)
    for r in rows:
        r["HKS_ratio"], r["WKS_ratio"] = r["HKS_mAP"] / mesh_row["HKS_mAP"], r["WKS_mAP"] / mesh_row["WKS_mAP"]
    probe = [{"shape": entries[i].path.name, **operator_probe(*shapes[i], counts[0], mesh_kept[i], dense[i])}
             for i in range(min(n_probe, len(shapes)))]
    for p in probe:
        print("operator", p["shape"], {k: round(v, 3) for k, v in p.items() if k != "shape"}, flush=True)
    return rows, probe, {"dataset": dataset.name, "n_shapes": len(entries), "n_classes": int(np.unique(labels).size)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=ROOT.parent / "shared" / "datasets" / "faust-5k")
    parser.add_argument("--poses", type=int, default=4, help="poses per subject (FAUST has 10; 0: skip FAUST)")
    parser.add_argument("--neighbors", default=f"12,16,{ROBUST_NEIGHBORS}", help="comma-separated neighbour counts")
    parser.add_argument("--probe", type=int, default=4, help="shapes of the operator probe")
    parser.add_argument("--shrec", type=Path, default=ROOT.parent / "shared" / "datasets" / "shrec11-simplified")
    parser.add_argument("--shrec-per-class", type=int, default=0, help="SHREC'11 shapes per class (0: none)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "cloud_laplacian.json")
    args = parser.parse_args()
    counts = [int(x) for x in args.neighbors.split(",")]
    load_before, started, cpu_started = os.getloadavg()[0], time.perf_counter(), time.process_time()
    rows, probe, size = faust_rows(args.dataset, args.poses, counts, args.probe) if args.poses > 0 else ([], [], {})
    if args.shrec_per_class > 0:
        rows += shrec_rows(args.shrec, args.shrec_per_class, list(dict.fromkeys(counts[:1] + counts[-1:])))
    path = write_result(args.out, {"benchmark": "cloud_laplacian", **size, "K": K, "T": T,
                                   "dense_rule": f"mesh lumped mass < {DENSE} x the mean vertex area",
                                   "load_1min_before": load_before, "load_1min_after": os.getloadavg()[0],
                                   "wall_s": time.perf_counter() - started,
                                   "cpu_s": time.process_time() - cpu_started, "rows": rows, "operator": probe})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
