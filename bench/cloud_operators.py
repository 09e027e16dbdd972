"""Point-cloud operators tried for issue 24's 0.75 goal, with oracles that bound each idea; one run, FAUST-5k.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/cloud_operators.py [--poses 4] [--probe 2]

Item 13b of bench/README.md found that clouds lose WKS in FAUST-5k's densely sampled hands, feet and face. This
script measures the ideas proposed against it, each beside its *oracle* (the same construction fed by the mesh: its
vertex normals, its 1-rings or its hop distances, which a cloud does not have), so a failing idea is told apart from
a failing implementation. Every operator but ``robust 12``, ``Belkin`` and the mesh is this module's own local
triangulation (:func:`local_triangles`: each point's neighbours projected on a tangent plane, 2-D Delaunay, the
triangles at the point kept; their union, duplicates included, goes through Sharp and Crane's tufted Laplacian and
is divided by 3, as ``robust_laplacian.point_cloud_laplacian`` does), so the rows differ only in neighbours and
normals. Rows (``mode`` in the JSON):

- ``mesh`` (cotangent, the paper's), ``robust 12`` (the package's cloud Laplacian, 12 neighbours), ``local 12``
  (ours with 12 nearest neighbours and PCA normals: the baseline of the rows below, same construction).
- idea 1, oriented normals: PCA normals of 6 neighbours oriented by Hoppe's propagation (minimum spanning tree of the
  8-NN graph weighted 1 - |n_i.n_j|), the nearest neighbours kept while n_i.n_j > 0.5 (12 of the 30 nearest);
  its oracle uses the mesh's vertex normals for both (``oracle: ...``).
- idea 2, geodesic consistency: its oracle keeps the 12 nearest neighbours within 3 mesh edges (a perfect
  geodesic test); ``consensus manifold``: the local triangles taken by how many local triangulations agree (then
  shortest longest edge), each accepted only while none of its edges has two triangles already.
- idea 3, ``Belkin``: the heat-kernel point-cloud Laplacian (Belkin, Sun and Wang 2009) with density normalisation:
  point areas from the robust Laplacian's mass, a local bandwidth t_pq = h_p h_q (h: mean distance to the 6
  nearest), 40 nearest neighbours.
- what it would take: ``oracle: mesh 1-rings + mesh normals`` (each point's own mesh neighbours, triangulated in the
  tangent plane of its mesh normal) and the same with PCA normals, and 12 nearest neighbours with mesh normals.

``probe`` (the first ``--probe`` shapes): per operator, the share of the mesh's edges its triangles recover and the
share of extra edges (both against the mesh's edge count, dense points and the others apart); the normals' angle
error; Hoppe's wrong orientations; the share of 12-NN whose mesh normal turns by more than 60 degrees.
Writes bench/results/cloud_operators.json (with the machine and the load average).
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

from bench.cloud_laplacian import DENSE, NO_FACES, K, mesh_hops_within, pooled, score  # noqa: E402
from cli.bench import write_result  # noqa: E402
from service.datasets.labels import read_labels  # noqa: E402
from service.laplacian import ROBUST_MOLLIFY, cotangent_stiffness, lumped_mass, robust_matrices  # noqa: E402
from service.mesh import load_mesh  # noqa: E402
from service.spectrum import solve_eigenproblem  # noqa: E402

CANDIDATES = 30  # nearest neighbours a filter chooses its 12 from
KEEP = 12


def knn(V: np.ndarray, k: int) -> np.ndarray:
    """(n, k + 1) indices of each point's k nearest points, the point itself first."""
    from scipy.spatial import cKDTree

    return cKDTree(V).query(V, k=k + 1)[1]


def unit(N: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """Rows of N (n, 3) normalised; zero rows take ``fallback``'s (or +z)."""
    norm = np.linalg.norm(N, axis=1)
    bad = norm < 1e-15
    N = N.copy()
    N[bad] = [0.0, 0.0, 1.0] if fallback is None else fallback[bad]
    norm[bad] = 1.0
    return N / norm[:, None]


def pca_normals(V: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(n, 3) unoriented normals: the least singular direction of the offsets to the neighbours idx[:, 1:]."""
    offsets = V[idx[:, 1:]] - V[:, None, :]
    return np.linalg.eigh(np.einsum("nki,nkj->nij", offsets, offsets))[1][:, :, 0]


def mesh_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n, 3) area-weighted vertex normals of the mesh (the oracles' normals)."""
    face_normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for corner in range(3):
        np.add.at(N, F[:, corner], face_normals)
    return unit(N)


def hoppe_orient(V: np.ndarray, N: np.ndarray, k: int = 8) -> np.ndarray:
    """Hoppe et al. 1992: orientation propagated from the highest point (normal +z) over the minimum spanning tree
    of the symmetric k-NN graph weighted 1 - |n_i.n_j| (nearly parallel neighbours first)."""
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

    n, idx = len(V), knn(V, k)
    i, j = np.repeat(np.arange(n), k), idx[:, 1:].ravel()
    weight = 1.0 - np.abs(np.einsum("ij,ij->i", N[i], N[j])) + 1e-9  # > 0: a sparse zero would drop the edge
    graph = sp.coo_matrix((weight, (i, j)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(graph.maximum(graph.T))
    seed = int(np.argmax(V[:, 2]))
    order, parent = breadth_first_order(tree + tree.T, seed, directed=False, return_predecessors=True)
    sign = np.ones(n)
    sign[seed] = 1.0 if N[seed, 2] >= 0 else -1.0
    for v in order[1:]:  # sequential by nature: each sign follows its parent's
        sign[v] = sign[parent[v]] * (1.0 if N[v] @ N[parent[v]] >= 0 else -1.0)
    return N * sign[:, None]


def local_triangles(V: np.ndarray, idx: np.ndarray, keep: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(m, 3) union of the points' local triangles: point i's kept neighbours idx[i][keep[i]] (itself first)
    projected on the plane normal to normals[i], Delaunay-triangulated, the triangles at i kept and oriented
    counter-clockwise about normals[i]. One small Delaunay per point (no batched Delaunay in SciPy)."""
    from scipy.spatial import Delaunay, QhullError

    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = unit(np.cross(normals, helper))
    e2 = np.cross(normals, e1)
    out = []
    for i in range(len(V)):
        ids = idx[i][keep[i]]
        if len(ids) < 3:
            continue
        xy = np.c_[(V[ids] - V[i]) @ e1[i], (V[ids] - V[i]) @ e2[i]]
        try:
            tri = Delaunay(xy).simplices
        except QhullError:  # collinear or coincident projections: this point adds no triangle
            continue
        tri = tri[(tri == 0).any(axis=1)]
        u, w = xy[tri[:, 1]] - xy[tri[:, 0]], xy[tri[:, 2]] - xy[tri[:, 0]]
        clockwise = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0] < 0
        tri[clockwise] = tri[clockwise][:, [0, 2, 1]]
        out.append(ids[tri])
    return np.vstack(out)


def tufted(V: np.ndarray, triangles: np.ndarray, copies: float = 3.0) -> tuple[sp.csc_matrix, np.ndarray]:
    """Sharp and Crane's tufted Laplacian of a triangle union in which each triangle appears ~``copies`` times
    (once per corner's local triangulation): (stiffness (n, n) CSC, mass (n,)), both divided by ``copies``."""
    import robust_laplacian

    stiffness, mass = robust_laplacian.mesh_laplacian(np.asarray(V, np.float64), np.asarray(triangles, np.int64),
                                                      mollify_factor=ROBUST_MOLLIFY)
    stiffness = sp.csc_matrix(stiffness) / copies
    return (0.5 * (stiffness + stiffness.T)).tocsc(), np.asarray(mass.diagonal()) / copies


def mesh_rings(F: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(idx (n, d + 1), keep (n, d + 1)): each vertex then its mesh neighbours, padded (keep False)."""
    ring = mesh_hops_within(F, n, 1).tocsr()
    ring.setdiag(False)
    ring.eliminate_zeros()
    degree = np.diff(ring.indptr)
    slot = np.arange(ring.nnz) - np.repeat(ring.indptr[:-1], degree) + 1
    idx, keep = np.zeros((n, degree.max() + 1), np.int64), np.zeros((n, degree.max() + 1), bool)
    idx[:, 0], keep[:, 0] = np.arange(n), True
    rows = np.repeat(np.arange(n), degree)
    idx[rows, slot], keep[rows, slot] = ring.indices, True
    return idx, keep


def first_kept(allowed: np.ndarray, k: int = KEEP) -> np.ndarray:
    """The point itself and the first k allowed candidates of each row (allowed (n, c) bool)."""
    allowed = allowed.copy()
    allowed[:, 0] = True
    return allowed & (np.cumsum(allowed, axis=1) <= k + 1)


def filtered(V: np.ndarray, normals: np.ndarray, threshold: float) -> np.ndarray:
    """Local triangles of the 12 nearest of the 30 whose oriented normal agrees (n_i.n_j > threshold)."""
    idx = knn(V, CANDIDATES)
    return local_triangles(V, idx, first_kept(np.einsum("nj,nkj->nk", normals, normals[idx]) > threshold), normals)


def within_hops(V: np.ndarray, F: np.ndarray, hops: int = 3) -> np.ndarray:
    """Idea 2's oracle: local triangles of the 12 nearest of the 30 within ``hops`` mesh edges."""
    idx = knn(V, CANDIDATES)
    near = mesh_hops_within(F, len(V), hops)
    allowed = np.asarray(near[np.repeat(np.arange(len(V)), idx.shape[1]), idx.ravel()]).reshape(idx.shape)
    return local_triangles(V, idx, first_kept(allowed), pca_normals(V, idx[:, :KEEP + 1]))


def consensus_manifold(V: np.ndarray) -> np.ndarray:
    """(m, 3) distinct local triangles (12-NN, PCA normals) by agreement count, then shortest longest edge, each
    accepted while its three edges carry fewer than two accepted triangles (an edge-manifold selection)."""
    idx = knn(V, KEEP)
    union = local_triangles(V, idx, np.ones_like(idx, bool), pca_normals(V, idx))
    n, ordered = len(V), np.sort(union, axis=1).astype(np.int64)
    _, first, count = np.unique((ordered[:, 0] * n + ordered[:, 1]) * n + ordered[:, 2], return_index=True,
                                return_counts=True)
    tris, count = ordered[first], count
    longest = np.linalg.norm(V[tris] - V[np.roll(tris, 1, axis=1)], axis=2).max(axis=1)
    edges = np.c_[tris[:, 0] * n + tris[:, 1], tris[:, 1] * n + tris[:, 2], tris[:, 0] * n + tris[:, 2]]
    used: dict[int, int] = {}
    accepted = []
    for t in np.lexsort((longest, -count)):  # greedy by nature: each acceptance changes the next test
        if all(used.get(e, 0) < 2 for e in edges[t]):
            for e in edges[t]:
                used[e] = used.get(e, 0) + 1
            accepted.append(t)
    return tris[np.asarray(accepted)]


def belkin(V: np.ndarray, k_h: int = 6, k_max: int = 40) -> tuple[sp.csc_matrix, np.ndarray]:
    """Idea 3: Belkin-Sun-Wang's heat-kernel Laplacian, density-normalised by point areas A (the robust mass):
    stiffness (n, n) with off-diagonal -A_p A_q exp(-d^2 / 4t) / (4 pi t^2), t = h_p h_q, mass A (n,)."""
    from scipy.spatial import cKDTree

    n = len(V)
    dist, idx = cKDTree(V).query(V, k=k_max + 1)
    h = dist[:, 1:k_h + 1].mean(axis=1)
    area = robust_matrices(V, NO_FACES, n_neighbors=KEEP)[1]
    i, j, d = np.repeat(np.arange(n), k_max), idx[:, 1:].ravel(), dist[:, 1:].ravel()
    t = h[i] * h[j]
    W = sp.coo_matrix((area[i] * area[j] * np.exp(-d**2 / (4 * t)) / (4 * np.pi * t**2), (i, j)), shape=(n, n))
    W = 0.5 * (W + W.T).tocsr()  # k-NN is not symmetric
    return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsc(), area


def operators() -> dict:
    """mode -> (V, F) -> (stiffness, mass); F is used by the mesh row and the oracles only."""
    def local(V, idx_keep_normals):
        return tufted(V, local_triangles(V, *idx_keep_normals))

    def knn_all(V, normals_of):
        idx = knn(V, KEEP)
        return idx, np.ones_like(idx, bool), normals_of(idx)

    return {
        "mesh": lambda V, F: (cotangent_stiffness(V, F), lumped_mass(V, F)),
        "robust 12": lambda V, F: robust_matrices(V, NO_FACES, n_neighbors=KEEP),
        "local 12": lambda V, F: local(V, knn_all(V, lambda idx: pca_normals(V, idx))),
        "idea 1: Hoppe-oriented normals, filter > 0.5": lambda V, F: tufted(
            V, filtered(V, hoppe_orient(V, pca_normals(V, knn(V, 6))), 0.5)),
        "oracle 1: mesh normals, filter > 0.5": lambda V, F: tufted(V, filtered(V, mesh_normals(V, F), 0.5)),
        "oracle 2: 12 nearest within 3 mesh edges": lambda V, F: tufted(V, within_hops(V, F)),
        "idea 2: consensus manifold": lambda V, F: robust_matrices(V, consensus_manifold(V)),
        "idea 3: Belkin heat kernel": lambda V, F: belkin(V),
        "oracle: 12 nearest + mesh normals": lambda V, F: local(V, knn_all(V, lambda idx: mesh_normals(V, F))),
        "oracle: mesh 1-rings + PCA normals": lambda V, F: local(V, (*mesh_rings(F, len(V)),
                                                                    pca_normals(V, knn(V, KEEP)))),
        "oracle: mesh 1-rings + mesh normals": lambda V, F: local(V, (*mesh_rings(F, len(V)), mesh_normals(V, F))),
    }


def edge_shares(V: np.ndarray, F: np.ndarray, triangles: np.ndarray, dense: np.ndarray) -> dict:
    """Mesh edges the triangles recover and extra edges they add, both per mesh edge, dense points and the rest."""
    def keys(T):
        E = np.sort(np.vstack([T[:, [0, 1]], T[:, [1, 2]], T[:, [0, 2]]]), axis=1).astype(np.int64)
        E = np.unique(E, axis=0)
        return E[:, 0] * len(V) + E[:, 1], dense[E].any(axis=1)

    (mesh_keys, mesh_dense), (keys_c, dense_c) = keys(F), keys(triangles)
    out = {}
    for region, mine, theirs in (("dense", mesh_dense, dense_c), ("other", ~mesh_dense, ~dense_c)):
        common = np.intersect1d(mesh_keys[mine], keys_c[theirs]).size
        out[f"recovered_{region}"] = common / mine.sum()
        out[f"extra_{region}"] = (theirs.sum() - common) / mine.sum()
    return out


def probe(V: np.ndarray, F: np.ndarray) -> dict:
    """The ``probe`` figures of one shape (see the module docstring)."""
    dense = lumped_mass(V, F) < DENSE * lumped_mass(V, F).mean()
    truth, idx = mesh_normals(V, F), knn(V, KEEP)
    out = {}
    for name, N in (("pca12", pca_normals(V, idx)), ("pca6", pca_normals(V, idx[:, :7]))):
        angle = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", N, truth)), 0, 1)))
        out[f"normal_error_deg_median_{name}_dense"] = float(np.median(angle[dense]))
        out[f"normal_error_deg_median_{name}_other"] = float(np.median(angle[~dense]))
    agree = np.einsum("ij,ij->i", hoppe_orient(V, pca_normals(V, idx[:, :7])), truth) > 0
    agree = agree if agree.mean() >= 0.5 else ~agree  # the propagation's global sign is arbitrary
    turned = np.einsum("nj,nkj->nk", truth, truth[idx[:, 1:]]) < 0.5
    for region, rows in (("dense", dense), ("other", ~dense)):
        out[f"hoppe_wrong_orientation_{region}"] = float(1 - agree[rows].mean())
        out[f"knn12_normal_turned_over_60deg_{region}"] = float(turned[rows].mean())
    ring_idx, ring_keep = mesh_rings(F, len(V))
    for name, tris in (("local 12", local_triangles(V, idx, np.ones_like(idx, bool), pca_normals(V, idx))),
                       ("oracle: 12 nearest + mesh normals", local_triangles(V, idx, np.ones_like(idx, bool), truth)),
                       ("idea 1", filtered(V, hoppe_orient(V, pca_normals(V, idx[:, :7])), 0.5)),
                       ("oracle 1", filtered(V, truth, 0.5)), ("oracle 2", within_hops(V, F)),
                       ("idea 2: consensus manifold", consensus_manifold(V)),
                       ("oracle: mesh 1-rings + PCA normals", local_triangles(V, ring_idx, ring_keep,
                                                                              pca_normals(V, idx))),
                       ("oracle: mesh 1-rings + mesh normals", local_triangles(V, ring_idx, ring_keep, truth))):
        out.update({f"{name} | {k}": float(v) for k, v in edge_shares(V, F, tris, dense).items()})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=ROOT.parent / "shared" / "datasets" / "faust-5k")
    parser.add_argument("--poses", type=int, default=4, help="poses per subject (FAUST has 10)")
    parser.add_argument("--modes", default="", help="comma-separated subset of the rows (default: all)")
    parser.add_argument("--probe", type=int, default=2, help="shapes of the edge/normal probe")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "cloud_operators.json")
    args = parser.parse_args()
    entries = [e for e in read_labels(args.dataset) if int(e.path.stem[-3:]) % 10 < args.poses]
    shapes = [(m.vertices, m.faces) for m in (load_mesh(e.path) for e in entries)]
    labels = np.asarray([e.label for e in entries])
    load_before, started, cpu_started = os.getloadavg()[0], time.perf_counter(), time.process_time()
    rows, table = [], operators()
    for mode in [m for m in table if not args.modes or m in args.modes.split(",")]:
        row_started, hks, wks = time.process_time(), [], []
        for V, F in shapes:
            evals, evecs, _ = solve_eigenproblem(*table[mode](V, F), K + 1)
            h, w = pooled(evals, evecs)
            hks.append(h)
            wks.append(w)
        rows.append(score("operators", mode, hks, wks, labels, cpu_s=round(time.process_time() - row_started, 1),
                          load_1min=round(os.getloadavg()[0], 1)))
    base = next((r for r in rows if r["mode"] == "mesh"), None)
    for r in rows if base else []:
        r["HKS_ratio"], r["WKS_ratio"] = r["HKS_mAP"] / base["HKS_mAP"], r["WKS_mAP"] / base["WKS_mAP"]
    probes = [{"shape": entries[i].path.name, **probe(*shapes[i])} for i in range(min(args.probe, len(shapes)))]
    for p in probes:
        print("probe", p["shape"], {k: round(v, 3) for k, v in p.items() if k != "shape"}, flush=True)
    path = write_result(args.out, {"benchmark": "cloud_operators", "dataset": args.dataset.name,
                                   "n_shapes": len(entries), "K": K, "load_1min_before": load_before,
                                   "load_1min_after": os.getloadavg()[0], "wall_s": time.perf_counter() - started,
                                   "cpu_s": time.process_time() - cpu_started, "rows": rows, "probe": probes})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
