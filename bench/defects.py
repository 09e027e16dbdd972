"""Real-world defects: for each defect kind of bench/defectgen.py and each mode (the paper's default, --repair,
--repair --laplacian robust), how many meshes are computed / refused (by code) / an internal error, and the HKS
and WKS mAP of the defective shapes against the same shapes clean.

Method. The clean collection (every mesh of the set) is computed once per Laplacian. For a kind, a seeded sample
of shapes (``--per-class`` per class) gets one defect each (``defectgen.apply_defect``) and is written in its
``defectgen.DEFECT_FORMATS`` format (point clouds as XYZ, the rest OFF), then read back through
``service.pipeline.compute_mesh`` exactly as an upload is. Retrieval is leave-one-out over the whole collection with
the defective shapes' rows replaced (``service.retrieval.evaluate``, K = 100, T = 32); the mAP is over the
defective shapes that were computed, beside the mAP of the same queries in the clean collection ("clean", cotan;
in robust mode also against the clean collection under the robust Laplacian). Refused meshes are left out of both
(their count is in the table). SHREC'11's point clouds are padded to 2,000 surface samples by defectgen (its meshes
have ~250 vertices); FAUST-5k (5,000 vertices) runs the point-cloud kind on its own vertices too.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/defects.py [--per-class 2] [--kinds crack,soup] [--workers 2]

Writes bench/results/defects.json (machine, load, per kind x mode) and prints the markdown table. The defective
files are written to a temporary folder and deleted: nothing is stored in the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import defectgen  # noqa: E402
from service.datasets.labels import read_labels  # noqa: E402
from service.errors import ScaleScopeError  # noqa: E402
from service.mesh import load_mesh  # noqa: E402
from service.retrieval import evaluate  # noqa: E402

K, T = 100, 32
MODES = {"default": (None, "cotan"), "repair": (True, "cotan"), "repair+robust": (True, "robust")}
SHARED = ROOT.parent / "shared" / "datasets"
SEED = 24


def format_of(kind: str) -> str:
    """The format defectgen writes this defect in (``DEFECT_FORMATS``: a point cloud as XYZ, the rest OFF)."""
    return defectgen.DEFECT_FORMATS[kind]


def compute_one(job: tuple[bytes, str, bool | None, str]) -> tuple[str, object, float, float]:
    """(outcome, payload, wall s, CPU s): ("done", {HKS: (2T,), WKS: (2T,)}) | ("refused", code) | ("internal",
    "Type: message")."""
    from service.pipeline import compute_mesh

    data, fmt, repair, laplacian = job
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        result = compute_mesh(data, fmt, k_max=K, hks_c="4pi2", grid=[(K, T)], families=False, repair=repair,
                              laplacian=laplacian)
        vectors = {p.kind: np.asarray(v) for p, v in result.descriptors.items() if p.kind in ("HKS", "WKS")}
        outcome: tuple[str, object] = ("done", vectors)
    except ScaleScopeError as exc:
        outcome = ("refused", exc.code)
    except Exception as exc:  # noqa: BLE001 - exactly what the benchmark counts
        outcome = ("internal", f"{type(exc).__name__}: {exc}")
    return outcome[0], outcome[1], time.perf_counter() - wall, time.process_time() - cpu


def run_jobs(jobs: list, workers: int) -> list:
    if workers <= 1:
        return [compute_one(j) for j in jobs]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(compute_one, jobs, chunksize=4))


def file_bytes(V: np.ndarray, F: np.ndarray, fmt: str, folder: Path, name: str) -> bytes:
    path = folder / f"{name}.{fmt}"
    defectgen.write_mesh(path, V, F, fmt)
    return path.read_bytes()


def clean_collection(entries, laplacian: str, workers: int, folder: Path) -> tuple[dict, dict]:
    """{HKS: (N, 2T), WKS: (N, 2T)} of the clean set under ``laplacian`` and its cost."""
    jobs = [(Path(e.path).read_bytes(), Path(e.path).suffix.lstrip("."), None, laplacian) for e in entries]
    started = time.perf_counter()
    results = run_jobs(jobs, workers)
    bad = [(entries[i].path, r[1]) for i, r in enumerate(results) if r[0] != "done"]
    if bad:
        raise SystemExit(f"clean meshes that do not compute under {laplacian}: {bad[:3]}")
    X = {kind: np.stack([r[1][kind] for r in results]) for kind in ("HKS", "WKS")}
    return X, {"wall_s": time.perf_counter() - started, "cpu_s": sum(r[3] for r in results)}


def sample(labels: np.ndarray, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """``per_class`` seeded shapes of every class (sorted indices)."""
    return np.sort(np.concatenate([rng.choice(np.flatnonzero(labels == c), min(per_class, int((labels == c).sum())),
                                              replace=False) for c in np.unique(labels)]))


def kind_row(kind: str, entries, labels, clean: dict, picks: np.ndarray, workers: int, folder: Path) -> dict:
    """Every mode of one defect kind on the picked shapes."""
    rng = np.random.default_rng([SEED, defectgen.DEFECT_KINDS.index(kind)])
    fmt = format_of(kind)
    files, sizes = [], []
    for i in picks:
        mesh = load_mesh(entries[i].path)
        V, F = defectgen.apply_defect(np.asarray(mesh.vertices), np.asarray(mesh.faces), kind, rng)
        files.append(file_bytes(V, F, fmt, folder, f"{kind}-{i}"))
        sizes.append(len(V))
    row = {"n": int(picks.size), "format": fmt, "mean_vertices": float(np.mean(sizes))}
    for mode, (repair, laplacian) in MODES.items():
        results = run_jobs([(b, fmt, repair, laplacian) for b in files], workers)
        codes: dict[str, int] = {}
        internal = [r[1] for r in results if r[0] == "internal"]
        for r in results:
            if r[0] == "refused":
                codes[r[1]] = codes.get(r[1], 0) + 1
        done = np.array([r[0] == "done" for r in results])
        entry = {"computed": int(done.sum()), "refused": codes, "internal": len(internal),
                 "internal_examples": internal[:3], "cpu_s": sum(r[3] for r in results),
                 "wall_s": sum(r[2] for r in results)}
        reference = clean[laplacian]
        for kind_name in ("HKS", "WKS"):
            if not done.any():
                entry[kind_name] = entry[f"{kind_name}_clean"] = None
                continue
            X = reference[kind_name].copy()
            rows = picks[done]
            X[rows] = np.stack([r[1][kind_name] for r, ok in zip(results, done, strict=True) if ok])
            mask = np.zeros(len(labels), dtype=bool)
            mask[rows] = True
            entry[kind_name] = evaluate(X, labels, query_mask=mask).mAP
            entry[f"{kind_name}_clean"] = evaluate(clean["cotan"][kind_name], labels, query_mask=mask).mAP
            if laplacian != "cotan":
                entry[f"{kind_name}_clean_robust"] = evaluate(reference[kind_name], labels, query_mask=mask).mAP
        row[mode] = entry
        print(f"  {kind:22s} {mode:14s} computed {entry['computed']}/{picks.size} refused {codes} internal "
              f"{len(internal)} HKS {entry['HKS']} WKS {entry['WKS']} (clean {entry['HKS_clean']} / "
              f"{entry['WKS_clean']})", flush=True)
    return row


def run_set(name: str, root: Path, kinds: list[str], per_class: int, workers: int, folder: Path,
            classes: int | None = None) -> dict:
    entries = read_labels(root)
    if classes is not None:  # a smoke run: the first classes (alphabetically) only
        keep = set(sorted({e.label for e in entries})[:classes])
        entries = [e for e in entries if e.label in keep]
    labels = np.asarray([e.label for e in entries])
    print(f"{name}: {len(entries)} meshes, {np.unique(labels).size} classes; clean collections...", flush=True)
    clean, cost = {}, {}
    for laplacian in ("cotan", "robust"):
        clean[laplacian], cost[laplacian] = clean_collection(entries, laplacian, workers, folder)
    picks = sample(labels, per_class, np.random.default_rng(SEED))
    out = {"n_meshes": len(entries), "n_picked": int(picks.size), "clean_cost": cost, "kinds": {}}
    for laplacian in ("cotan", "robust"):
        out[f"clean_{laplacian}"] = {k: evaluate(clean[laplacian][k], labels).mAP for k in ("HKS", "WKS")}
    for kind in kinds:
        out["kinds"][kind] = kind_row(kind, entries, labels, clean, picks, workers, folder)
    return out


def cloud_collection(name: str, root: Path, workers: int, folder: Path, classes: int | None = None) -> dict:
    """Every shape of the set as a point cloud (``defectgen`` point_cloud: its vertices, padded to 2,000 surface
    samples) under the robust Laplacian, scored among themselves, beside the clean meshes (cotan and robust)."""
    entries = read_labels(root)
    if classes is not None:
        keep = set(sorted({e.label for e in entries})[:classes])
        entries = [e for e in entries if e.label in keep]
    labels = np.asarray([e.label for e in entries])
    rng = np.random.default_rng([SEED, defectgen.DEFECT_KINDS.index("point_cloud"), 1])
    jobs, sizes = [], []
    for i, e in enumerate(entries):
        mesh = load_mesh(e.path)
        V, F = defectgen.apply_defect(np.asarray(mesh.vertices), np.asarray(mesh.faces), "point_cloud", rng)
        jobs.append((file_bytes(V, F, "xyz", folder, f"cloud-{i}"), "xyz", None, "robust"))
        sizes.append(len(V))
    started = time.perf_counter()
    results = run_jobs(jobs, workers)
    done = np.array([r[0] == "done" for r in results])
    out = {"n": len(entries), "computed": int(done.sum()), "mean_points": float(np.mean(sizes)),
           "wall_s": time.perf_counter() - started, "cpu_s": sum(r[3] for r in results),
           "failures": sorted({str(r[1]) for r in results if r[0] != "done"})[:5]}
    clouds = {k: np.stack([r[1][k] for r in results if r[0] == "done"]) for k in ("HKS", "WKS")}
    for laplacian in ("cotan", "robust"):
        meshes, _ = clean_collection([e for e, ok in zip(entries, done, strict=True) if ok], laplacian, workers,
                                     folder)
        for k in ("HKS", "WKS"):
            out[f"{k}_meshes_{laplacian}"] = evaluate(meshes[k], labels[done]).mAP
    for k in ("HKS", "WKS"):
        out[k] = evaluate(clouds[k], labels[done]).mAP
        out[f"{k}_ratio_cotan"] = out[k] / out[f"{k}_meshes_cotan"]
    print(f"{name} as point clouds: {json.dumps(out, default=float)}", flush=True)
    return out


def _cell(entry: dict, kind_name: str) -> str:
    """``mAP (vs clean cotan[; vs clean robust])``."""
    value, ref = entry.get(kind_name), entry.get(f"{kind_name}_clean")
    if value is None:
        return "–"
    robust = entry.get(f"{kind_name}_clean_robust")
    return f"{value:.3f} ({value - ref:+.3f}" + ("" if robust is None else f"; {value - robust:+.3f}") + ")"


def table(doc: dict) -> str:
    lines = ["| set | defect | mode | computed | refused (code) | internal | HKS mAP (vs clean cotan; vs clean robust) "
             "| WKS mAP (same) |",
             "|---|---|---|---|---|---|---|---|"]
    for set_name, result in doc["sets"].items():
        for kind, row in result["kinds"].items():
            for mode in MODES:
                e = row[mode]
                refused = ", ".join(f"{n} {c}" for c, n in sorted(e["refused"].items())) or "0"
                lines.append(f"| {set_name} | {kind} | {mode} | {e['computed']}/{row['n']} | {refused} | "
                             f"{e['internal']} | {_cell(e, 'HKS')} | {_cell(e, 'WKS')} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shrec", type=Path, default=SHARED / "shrec11-simplified")
    parser.add_argument("--faust", type=Path, default=SHARED / "faust-5k")
    parser.add_argument("--per-class", type=int, default=2, help="defective copies per class and kind (SHREC'11)")
    parser.add_argument("--faust-per-class", type=int, default=3)
    parser.add_argument("--kinds", default=None, help="comma-separated subset of defectgen.DEFECT_KINDS")
    parser.add_argument("--faust-kinds", default="point_cloud,vertex_noise,remesh")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--classes", type=int, default=None, help="first N classes only (smoke run)")
    parser.add_argument("--clouds", action="store_true",
                        help="only the whole-collection point-cloud run (writes bench/results/defects_clouds.json)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "defects.json")
    args = parser.parse_args()
    kinds = args.kinds.split(",") if args.kinds else list(defectgen.DEFECT_KINDS)
    unknown = sorted(set(kinds) - set(defectgen.DEFECT_KINDS))
    if unknown:
        raise SystemExit(f"unknown kinds {unknown}; known: {', '.join(defectgen.DEFECT_KINDS)}")
    faust_kinds = [k for k in args.faust_kinds.split(",") if k in defectgen.DEFECT_KINDS] if args.faust_kinds else []
    started, cpu = time.perf_counter(), time.process_time()
    if args.clouds:
        doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": os.getloadavg()},
               "K": K, "T": T, "seed": SEED, "workers": args.workers}
        with tempfile.TemporaryDirectory(prefix="scalescope-clouds-") as tmp:
            doc["SHREC'11"] = cloud_collection("SHREC'11", args.shrec, args.workers, Path(tmp), args.classes)
            if args.faust.is_dir():
                doc["FAUST-5k"] = cloud_collection("FAUST-5k", args.faust, args.workers, Path(tmp), args.classes)
        doc["wall_s"] = time.perf_counter() - started
        out = args.out.with_name("defects_clouds.json")
        out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
        print(f"wrote {out}")
        return
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": os.getloadavg(),
                       "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")},
           "K": K, "T": T, "seed": SEED, "workers": args.workers, "sets": {}}
    with tempfile.TemporaryDirectory(prefix="scalescope-defects-") as tmp:
        doc["sets"]["SHREC'11"] = run_set("SHREC'11", args.shrec, kinds, args.per_class, args.workers, Path(tmp),
                                          args.classes)
        if faust_kinds and args.faust.is_dir():
            doc["sets"]["FAUST-5k"] = run_set("FAUST-5k", args.faust, faust_kinds, args.faust_per_class,
                                              args.workers, Path(tmp), args.classes)
    doc["wall_s"], doc["cpu_s_main"] = time.perf_counter() - started, time.process_time() - cpu
    doc["machine"]["load_after"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    print(table(doc))
    print(f"wrote {args.out} in {doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
