"""Nearest shapes at 600 / 100,000 / 1,000,000 stored shapes through HTTP (issue 13).

For every size: a synthetic clustered descriptor matrix (D = 64, unit rows, float32 in the file) is imported with
``scalescope descriptors import`` into a PostgreSQL database made for the run; gunicorn with 2 worker processes
serves the API with a fresh neighbour-index folder; ONE client thread then measures

- cold start: from starting gunicorn to the first neighbours answer (the first process builds the shared file);
- k = 10 latency (p50/p90/p99) for uniform, ``saliency:<analysis id>`` and explicit weights (a new random weight
  vector per request: its norms are computed for every request, the worst case);
- a batch of 100 stored ids (``POST /datasets/{id}/neighbors``), ranked in ``--batch-threads`` threads;
- one new upload: a shape stored the way a worker stores it (mesh + descriptor row + version bump, in one
  transaction), then the next query, against the query latency measured in between (median extra ms);
- memory: the sum of the API processes' PSS (``/proc/PID/smaps_rollup``) against the matrix bytes;
- baselines in the same run, in this process: the previous implementation's per-request work (float64
  ``retrieval.squared_distances`` over the whole matrix + argpartition) and one float32 GEMV over the matrix;
- the projection filter in this process, without HTTP: rows left for the float64 re-rank and the core's time
  with the filter against the full float32 pass, on the benchmark's clustered rows (isotropic: every direction
  carries about the same variance) and on smooth HKS-like rows of the same size (:func:`make_smooth`).

The machine is shared: ``uptime`` (1-minute load) is recorded beside every stage, and the server's CPU seconds
(utime + stime of the gunicorn processes) beside wall times.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/neighbors.py --sizes 600,100000,1000000 \\
        --out bench/results/neighbors.json
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import faultkit  # noqa: E402
from service_throughput import PG_ADMIN, REDIS_URL, admin  # noqa: E402

from cli.bench import write_result  # noqa: E402

D = 64
K = 10
NAME = "BENCH"


def load() -> float:
    return round(os.getloadavg()[0], 2)


def pct(values, q) -> float:
    return round(float(np.percentile(np.asarray(values) * 1e3, q)), 2)


def summary(values) -> dict:
    return {"n": len(values), "p50_ms": pct(values, 50), "p90_ms": pct(values, 90), "p99_ms": pct(values, 99),
            "mean_ms": round(float(np.mean(values) * 1e3), 2), "max_ms": pct(values, 100)}


def gunicorn_pids(master: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(master)], capture_output=True, text=True).stdout.split()
    return [master, *map(int, out)]


def pss_bytes(pids) -> dict:
    per = {}
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    per[pid] = int(line.split()[1]) * 1024
        except OSError:
            pass
    return {"total": sum(per.values()), "per_process": per}


def cpu_seconds(pids) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except OSError:
            pass
    return total


def make_matrix(n: int, seed: int) -> np.ndarray:
    """Unit rows around 2,000 cluster centres (neighbour structure like a real collection), float32."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((min(2000, max(n // 10, 2)), D)).astype(np.float32)
    X = np.empty((n, D), dtype=np.float32)
    step = 100_000
    for s in range(0, n, step):
        m = min(step, n - s)
        X[s:s + m] = centres[rng.integers(0, centres.shape[0], m)] + 0.35 * rng.standard_normal((m, D))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return X


def make_smooth(n: int, seed: int) -> np.ndarray:
    """HKS-like rows (D = 64 = 2 x 32 scales): two smooth decaying curves per shape around 2,000 cluster centres,
    with 0.2 % noise: neighbouring scales are strongly correlated, as in real heat/wave kernel signatures (the
    clustered unit rows of :func:`make_matrix` are isotropic: every direction carries the same variance)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, D // 2)
    centres = rng.uniform(0, 1, (2000, 4))
    X = np.empty((n, D), dtype=np.float32)
    for s in range(0, n, 100_000):
        m = min(100_000, n - s)
        p = centres[rng.integers(0, 2000, m)] + 0.05 * rng.standard_normal((m, 4))
        X[s:s + m, :D // 2] = np.exp(-(3 * p[:, :1] + 0.5) * t) * (1 + p[:, 1:2])
        X[s:s + m, D // 2:] = np.exp(-(3 * p[:, 2:3] + 0.5) * t ** 0.7) * (1 + p[:, 3:4])
    X += 0.002 * rng.standard_normal(X.shape).astype(np.float32)
    return X


def make_isotropic(n: int, seed: int) -> np.ndarray:
    """Rows the projection filter cannot prune (issue 27): classes of 20 rows, class means N(0, 1) on 8 of the 64
    dimensions, unit isotropic noise on all 64 (1,000,000 rows: 50,000 classes), float32."""
    rng = np.random.default_rng(seed)
    classes = max(n // 20, 1)
    means = np.zeros((classes, D), dtype=np.float32)
    means[:, :8] = rng.standard_normal((classes, 8))
    X = rng.standard_normal((n, D), dtype=np.float32)
    X += means[np.arange(n) // 20 % classes]
    return X[rng.permutation(n)]


SHREC = "shrec11-simplified"


def shrec_descriptors(cache: Path) -> np.ndarray:
    """The HKS and WKS vectors (K = 100, T = 32, pooled: 64 values) of the 600 shared SHREC'11 meshes, as the
    pipeline computes them: (1,200, 64) float64, cached in ``cache``."""
    if cache.exists():
        return np.load(cache)
    from service.descriptors import descriptor_sets
    from service.mesh import prepare_mesh, read_mesh_file
    from service.spectrum import compute_spectrum

    folder = Path(os.environ.get("SCALESCOPE_SHARED", ROOT.parent / "shared")) / "datasets" / SHREC / "meshes"
    rows = []
    for f in sorted(folder.glob("*.obj")):
        vertices, faces, _ = read_mesh_file(f.read_bytes(), fmt="obj", name=f.name)
        sets = descriptor_sets(compute_spectrum(prepare_mesh(vertices, faces)[0], 100), grid=[(100, 32)])
        rows += [v for _, v in sorted(sets.items(), key=lambda kv: kv[0].key)]
    X = np.asarray(rows, dtype=np.float64)
    np.save(cache, X)
    return X


def make_real(n: int, seed: int, cache: Path) -> np.ndarray:
    """The SHREC'11 HKS/WKS vectors replicated to n rows, each copy jittered by 1 % of its dimension's spread
    (every row distinct; neighbours are mostly the same shape's copies), float32."""
    base = shrec_descriptors(cache)
    rng = np.random.default_rng(seed)
    X = base[np.arange(n) % base.shape[0]].astype(np.float32)
    X += (0.01 * base.std(axis=0)).astype(np.float32) * rng.standard_normal((n, D), dtype=np.float32)
    return X[rng.permutation(n)]


def make_shape(shape: str, n: int, work: Path) -> np.ndarray:
    if shape == "clustered":
        return make_matrix(n, seed=n)
    if shape == "smooth":
        return make_smooth(n, seed=n)
    if shape == "isotropic":
        return make_isotropic(n, seed=n)
    if shape == "real":
        return make_real(n, seed=n, cache=Path(tempfile.gettempdir()) / "scalescope-bench-shrec-hks-wks.npy")
    raise SystemExit(f"unknown data shape {shape!r}")


def pruning(X32: np.ndarray, sal: np.ndarray, work: Path, queries: int = 30, threads: int = 1) -> dict:
    """In this process, without HTTP or database: how many rows the projection filter keeps for a stored query
    (k + 1), and the core's time with the filter and with the full float32 pass, per weights kind."""
    from service import neighbors as nn
    from service.neighbors.cache import projection_of

    n = X32.shape[0]
    folder = work / "pruning"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    nn.create_file(folder / "m.idx", D, n, 1, 0)
    m = nn.SharedMatrix(folder / "m.idx")
    step = 100_000
    for s in range(0, n, step):
        e = min(n, s + step)
        m.write_rows(s, np.arange(s + 1, e + 1), np.arange(s + 1, e + 1), np.arange(s, e), X32[s:e].astype(np.float64))
    m.header[nn.H_N] = n
    index = nn.NeighborIndex(folder, 1 << 40, batch_threads=threads)
    entry = nn.Attached(m, (0, NAME))
    w = np.maximum(sal, 0) / np.maximum(sal, 0).sum()
    rng = np.random.default_rng(5)
    out = {}
    for kind, wd in (("uniform", np.ones(D)), ("saliency", np.concatenate([w, w]))):
        t = time.perf_counter()
        p = projection_of(entry, wd, n)
        build = time.perf_counter() - t
        kept, fast, full, fast_cpu, full_cpu = [], [], [], [], []
        skipped0, coded0 = index.filter_skipped, getattr(index, "coded", 0)
        if getattr(nn.passes, "kernel", None) is not None:
            nn.passes.kernel(wait=True)  # the int8 code pass's kernels (loaded in the background on first use)
        for qi in rng.integers(0, n, queries):
            q = X32[qi:qi + 1].astype(np.float64)
            A = (np.square(q) * wd).sum(axis=1)
            (rows,) = index._projected_candidates(entry, p, n, q, wd, A, K + 1, None)  # noqa: SLF001
            kept.append(-1 if rows is None else int(rows.size))
            t, c = time.perf_counter(), time.process_time()
            index._rank(entry, n, q, wd, K + 1, True)  # noqa: SLF001 - as a reused weight vector is ranked
            fast.append(time.perf_counter() - t), fast_cpu.append(time.process_time() - c)
            t, c = time.perf_counter(), time.process_time()
            index._rank(entry, n, q, wd, K + 1, False)  # noqa: SLF001 - the explicit path's fused pass
            full.append(time.perf_counter() - t), full_cpu.append(time.process_time() - c)
        out[kind] = {"projection_build_s": round(build, 2), "rows_kept_median": int(np.median(kept)),
                     "rows_kept_max": int(max(kept)), "fell_back": int(sum(k < 0 for k in kept)),
                     "filter_skipped": index.filter_skipped - skipped0,
                     "coded": getattr(index, "coded", 0) - coded0,
                     "core_reused_weights": {**summary(fast), "cpu_p50_ms": pct(fast_cpu, 50)},
                     "core_fused_full_pass": {**summary(full), "cpu_p50_ms": pct(full_cpu, 50)}}
    entry.close()
    shutil.rmtree(folder, ignore_errors=True)
    return {**out, "threads": threads, "load_1m": load()}


def add_one_shape(settings, dataset_id: int, x: np.ndarray, tag: str) -> None:
    """What a worker does for a new mesh: the mesh row, its descriptor, the version bump, one transaction."""
    from sqlalchemy import func, insert, select

    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Descriptor, Mesh

    with session_scope(settings) as session:
        pos = session.scalar(select(func.max(Mesh.position)).where(Mesh.dataset_id == dataset_id)) + 1
        mesh_id = session.scalar(insert(Mesh).returning(Mesh.id), [{
            "dataset_id": dataset_id, "name": f"new-{tag}", "label": None, "status": "done", "position": pos}])
        session.execute(insert(Descriptor), [{"mesh_id": mesh_id, "kind": "import", "key": NAME,
                                              "vector": np.asarray(x, dtype=np.float64).tobytes()}])
        repo.bump_dataset_version(session, dataset_id)


def baselines(X32: np.ndarray, queries: int = 15) -> dict:
    """In this process: the previous per-request work (float64 matrix, core distance + argpartition) and the new
    exact path over the same rows without HTTP (a float64 matrix is built here only for the old path)."""
    from service import retrieval

    X = X32.astype(np.float64)
    rng = np.random.default_rng(1)
    old = []
    for _ in range(queries):
        q = X[rng.integers(X.shape[0])]
        t = time.perf_counter()
        d = retrieval.squared_distances(q[None], X)[0]
        kth = np.partition(d, K)[K]
        cand = np.flatnonzero(d <= kth)
        cand[np.lexsort((cand, d[cand]))][:K + 1]
        old.append(time.perf_counter() - t)
    w = rng.uniform(0, 1, D // 2)
    old_w = []
    for _ in range(max(3, queries // 3)):
        q = X[rng.integers(X.shape[0])]
        t = time.perf_counter()
        d = retrieval.squared_distances(q[None], X, weights=w)[0]  # copies the whole matrix per request
        np.partition(d, K)
        old_w.append(time.perf_counter() - t)
    gemv, gemv_cpu = [], []
    for _ in range(queries):
        q = X32[rng.integers(X.shape[0])]
        t, c = time.perf_counter(), time.process_time()
        X32 @ q
        gemv.append(time.perf_counter() - t), gemv_cpu.append(time.process_time() - c)
    del X
    return {"previous_uniform": summary(old), "previous_weighted": summary(old_w),
            "float32_gemv_floor": {**summary(gemv), "cpu_p50_ms": pct(gemv_cpu, 50)}, "load_1m": load()}


def import_through_cli(n: int, shape: str, work: Path, env: dict) -> tuple[np.ndarray, dict]:
    """The rows (float32 (n, D)) of ``shape``, imported through ``scalescope descriptors import``; its timings."""
    X32 = make_shape(shape, n, work)
    npz = work / f"bench-{n}.npz"
    np.savez(npz, names=np.array([f"s{i}" for i in range(n)]), labels=np.array([""] * n), X=X32)
    t, c = time.perf_counter(), os.times()
    subprocess.run([str(ROOT / ".venv/bin/scalescope"), "descriptors", "import", "bench", str(npz), "--name",
                    NAME, "--no-progress"], env=env, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - t
    cpu = (os.times().children_user + os.times().children_system) - (c.children_user + c.children_system)
    npz.unlink()
    print(f"[{n}] import {seconds:.1f} s ({n / seconds:,.0f} rows/s), load {load()}", flush=True)
    return X32, {"seconds": round(seconds, 2), "rows_per_s": round(n / seconds), "cpu_s": round(cpu, 2),
                 "load_1m": load()}


def stored_state(settings) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(dataset id, id of a done analysis holding a saliency, the mesh ids, that saliency (D / 2,))."""
    from sqlalchemy import select

    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Dataset, Mesh

    with session_scope(settings) as session:
        dataset = session.scalar(select(Dataset).where(Dataset.name == "bench"))
        dataset_id = dataset.id
        sal = np.random.default_rng(2).uniform(-0.01, 0.05, D // 2)
        analysis = repo.create_analysis(session, dataset, {"descriptors": [NAME]})
        analysis.status, analysis.results = "done", {"saliency": {NAME: [float(x) for x in sal]}}
        analysis_id = analysis.id
        mesh_ids = np.array(session.scalars(select(Mesh.id).where(Mesh.dataset_id == dataset_id)).all())
    return dataset_id, analysis_id, mesh_ids, sal


class Asker:
    """GET /meshes/{id}/neighbors of a random stored shape (or ``mesh_id``): (seconds, body)."""

    def __init__(self, base: str, rng: np.random.Generator, mesh_ids: np.ndarray, log: Path):
        self.base, self.rng, self.mesh_ids, self.log = base, rng, mesh_ids, log

    def __call__(self, params, mesh_id=None) -> tuple[float, dict]:
        import requests

        mesh_id = int(mesh_id if mesh_id is not None else self.rng.choice(self.mesh_ids))
        t = time.perf_counter()
        r = requests.get(f"{self.base}/api/v1/meshes/{mesh_id}/neighbors",
                         params={"descriptor": NAME, "k": K, **params}, timeout=300)
        dt = time.perf_counter() - t
        if r.status_code != 200:
            log_tail = self.log.read_text()[-4000:]
            raise RuntimeError(f"{r.status_code}: {r.text[:500]}\n--- gunicorn log ---\n{log_tail}")
        return dt, r.json()


def cold_start(n: int, port: int, genv: dict, work: Path, ask: Asker, out: dict, root: Path = ROOT,
               key: str = "cold_start"):
    """gunicorn as deployed (docker-compose.yml: 2 workers, --timeout=120) up to its first answers; the server
    (``root``: the code it serves, this checkout or a baseline's ``git archive``)."""
    started = time.perf_counter()
    server = faultkit.started(faultkit.Service(
        [str(ROOT / ".venv/bin/gunicorn"), "-w", "2", "--timeout", "120", "-b", f"127.0.0.1:{port}",
         "api.wsgi:app"], work / f"gunicorn-{n}.log", {**genv, "PYTHONPATH": str(root)}, cwd=root),
        faultkit.http_ok(ask.base, "/healthz"))
    up = time.perf_counter() - started
    first, body = ask({})
    cold = time.perf_counter() - started
    assert body["collection_size"] >= n  # a baseline server after the uploads stage sees them too
    firsts = [ask({})[0] for _ in range(6)]  # the other worker attaches to the file on its first request
    # a worker whose first queries fell back loads the int8 code pass's kernels in a background thread (numba:
    # ~0.5-1 s, the full pass answers meanwhile); the timed stages measure the steady state after it
    time.sleep(2)
    out[key] = {"seconds_to_first_answer": round(cold, 2), "gunicorn_ready_s": round(up, 2),
                         "first_answer_s": round(first, 2), "next_6_ms": [round(x * 1e3, 1) for x in firsts],
                         "load_1m": load()}
    print(f"[{n}] cold start {cold:.1f} s (first answer {first:.1f} s), load {load()}", flush=True)
    return server


def latency(n: int, ask: Asker, analysis_id: int, pids, args) -> dict:
    """Per weights kind: the wall of ``args.requests`` requests and the servers' CPU per request."""
    rng = ask.rng
    kinds = {"uniform": lambda: {"weights": "uniform"},
             "saliency": lambda: {"weights": f"saliency:{analysis_id}"},
             "explicit": lambda: {"weights": ",".join(f"{x:.4f}" for x in rng.uniform(0.01, 1, D // 2))}}
    out = {}
    for name, params in kinds.items():
        for _ in range(6):  # both workers: saliency norms cached after their first request
            ask(params())
        cpu0, t_all = cpu_seconds(pids), []
        for _ in range(args.requests):
            t_all.append(ask(params())[0])
        cpu = cpu_seconds(pids) - cpu0
        slowest = np.argsort(t_all)[::-1][:6]  # where the tail sits in the sequence (periodic? early? random?)
        out[name] = {**summary(t_all), "server_cpu_ms_per_request": round(cpu / len(t_all) * 1e3, 2),
                     "slowest_ms_at_request": [[int(i), round(t_all[i] * 1e3, 1)] for i in sorted(slowest)],
                     "load_1m": load()}
        print(f"[{n}] {name}: {out[name]}", flush=True)
    return out


def batches(n: int, ask: Asker, dataset_id: int, pids, args) -> dict:
    """``args.batches`` batches of 100 stored ids (POST /datasets/{id}/neighbors)."""
    import requests

    batch = []
    cpu0 = cpu_seconds(pids)
    for _ in range(args.batches):
        ids = [int(i) for i in ask.rng.choice(ask.mesh_ids, 100, replace=False)]
        t = time.perf_counter()
        r = requests.post(f"{ask.base}/api/v1/datasets/{dataset_id}/neighbors", timeout=600,
                          json={"descriptor": NAME, "k": K, "queries": [{"id": i} for i in ids]})
        batch.append(time.perf_counter() - t)
        assert r.status_code == 200 and len(r.json()["results"]) == 100, r.text
    out = {**summary(batch), "batch_threads": args.batch_threads, "server_cpu_ms_per_request":
           round((cpu_seconds(pids) - cpu0) / len(batch) * 1e3, 2), "load_1m": load()}
    print(f"[{n}] batch of 100: {out}", flush=True)
    return out


def new_uploads(n: int, ask: Asker, settings, dataset_id: int, args) -> dict:
    """One new upload, then the next query; plain queries in between are the reference."""
    after, plain = [], []
    x_new = make_matrix(args.uploads, seed=99)
    for i in range(args.uploads):
        plain.append(ask({"weights": "uniform"})[0])
        plain.append(ask({"weights": "uniform"})[0])  # both workers are up to date before the insert
        add_one_shape(settings, dataset_id, x_new[i], f"{i}")
        dt, body = ask({"weights": "uniform"})
        after.append(dt)
        assert body["collection_size"] == n + i + 1
    out = {"next_query": summary(after), "plain_query": summary(plain),
           "extra_ms_median": round((np.median(after) - np.median(plain)) * 1e3, 2), "load_1m": load()}
    print(f"[{n}] one new upload: {out['extra_ms_median']} ms extra", flush=True)
    return out


def in_process(n: int, X32: np.ndarray, sal: np.ndarray, work: Path, shape: str, out: dict) -> None:
    """The in-process baselines and pruning, and the served latencies' ratios to them (into ``out``)."""
    out["baseline_in_process"] = baselines(X32)
    b = out["baseline_in_process"]
    out["pruning_in_process"] = {f"{shape}_rows": pruning(X32, sal, work),
                                 f"{shape}_rows_2_threads": pruning(X32, sal, work, threads=2)}
    print(f"[{n}] pruning {out['pruning_in_process']}", flush=True)
    out["ratio_p50_uniform_vs_previous"] = round(out["latency"]["uniform"]["p50_ms"]
                                                 / b["previous_uniform"]["p50_ms"], 3)
    floor, floor_cpu = b["float32_gemv_floor"]["p50_ms"], b["float32_gemv_floor"]["cpu_p50_ms"]
    out["ratio_p50_vs_float32_pass"] = {kind: round(out["latency"][kind]["p50_ms"] / floor, 3)
                                        for kind in out["latency"]}
    out["ratio_server_cpu_vs_float32_pass_cpu"] = {
        kind: round(out["latency"][kind]["server_cpu_ms_per_request"] / floor_cpu, 3) for kind in out["latency"]}
    print(f"[{n}] baselines {b}", flush=True)


def baseline_root(commit: str, work: Path) -> Path:
    """``git archive`` of ``commit`` in ``work`` (made once): the code a baseline server runs."""
    return faultkit.commit_tree(commit, work / f"baseline-{commit}")


def serve_baseline(n: int, port: int, genv: dict, work: Path, ask: Asker, out: dict, analysis_id: int, args
                   ) -> None:
    """The baseline commit's server on the same database and index folder: its cold start and latencies."""
    server = cold_start(n, port, genv, work, ask, out, baseline_root(args.baseline, work), "baseline_cold_start")
    try:
        out["baseline_latency"] = latency(n, ask, analysis_id, gunicorn_pids(server.proc.pid), args)
    finally:
        server.stop()


def run_size(n: int, args, work: Path, shape: str = "clustered") -> dict:
    from service.config import Settings
    from service.storage.db import upgrade

    out: dict = {"n_shapes": n, "shape": shape, "D": D, "k": K, "matrix_bytes_float64": n * D * 8,
                 "matrix_bytes_float32": n * D * 4}
    db = f"scalescope_bench_nn_{uuid.uuid4().hex[:8]}"
    admin(f"CREATE DATABASE {db}")
    url = PG_ADMIN.rsplit("/", 1)[0] + "/" + db
    settings = Settings(database_url=url)
    server = None
    try:
        upgrade(settings)
        env = {**os.environ, "DATABASE_URL": url, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        X32, out["import"] = import_through_cli(n, shape, work, env)
        dataset_id, analysis_id, mesh_ids, sal = stored_state(settings)
        # ---- gunicorn, 2 workers, a fresh index folder
        cache = work / f"index-{n}"
        shutil.rmtree(cache, ignore_errors=True)
        port = faultkit.free_port()
        genv = {**env, "CELERY_BROKER_URL": REDIS_URL, "SCALESCOPE_NEIGHBORS_CACHE_DIR": str(cache),
                "SCALESCOPE_NEIGHBORS_BATCH_THREADS": str(args.batch_threads),
                "SCALESCOPE_READ_RATE_PER_MINUTE": str(10**9), "SCALESCOPE_LOG_LEVEL": "WARNING"}
        ask = Asker(f"http://127.0.0.1:{port}", np.random.default_rng(3), mesh_ids, work / f"gunicorn-{n}.log")
        if args.baseline and args.baseline_first:  # the order's own bias (a fresh import settling) on the baseline
            serve_baseline(n, port, genv, work, ask, out, analysis_id, args)
        server = cold_start(n, port, genv, work, ask, out)
        pids = gunicorn_pids(server.proc.pid)
        out["pss_after_cold_start"] = pss_bytes(pids)
        out["latency"] = latency(n, ask, analysis_id, pids, args)
        out["batch_100"] = batches(n, ask, dataset_id, pids, args)
        out["one_new_upload"] = new_uploads(n, ask, settings, dataset_id, args)
        pss = pss_bytes(pids)
        out["pss_end"] = pss
        out["pss_ratio_vs_float64_matrix"] = round(pss["total"] / out["matrix_bytes_float64"], 3)
        out["pss_ratio_vs_float32_matrix"] = round(pss["total"] / out["matrix_bytes_float32"], 3)
        out["index_file_bytes"] = sum(p.stat().st_size for p in cache.glob("*.idx"))
        print(f"[{n}] PSS {pss['total'] / 2**20:.0f} MiB = {out['pss_ratio_vs_float64_matrix']} x float64 matrix",
              flush=True)
        server.stop()
        server = None
        if args.baseline and not args.baseline_first:  # the baseline's server on the same database, right after
            serve_baseline(n, port, genv, work, ask, out, analysis_id, args)
        shutil.rmtree(cache, ignore_errors=True)
        in_process(n, X32, sal, work, shape, out)
        return out
    finally:
        if server is not None:
            server.stop()
        try:
            admin(f"DROP DATABASE IF EXISTS {db} WITH (FORCE)")
        except Exception as exc:  # noqa: BLE001
            print(f"could not drop {db}: {exc}", file=sys.stderr)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="600,100000,1000000")
    parser.add_argument("--requests", type=int, default=200, help="timed requests per weights kind")
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--batch-threads", type=int, default=2,
                        help="SCALESCOPE_NEIGHBORS_BATCH_THREADS of the server (its default: 2)")
    parser.add_argument("--uploads", type=int, default=15)
    parser.add_argument("--shapes", default="clustered",
                        help="data shapes, comma-separated: clustered (the default), smooth (HKS-like low rank), "
                             "isotropic (50,000 classes of 20 at 1M, means on 8 of 64 dimensions), real (the "
                             "SHREC'11 HKS/WKS vectors replicated with 1 %% jitter)")
    parser.add_argument("--baseline", help="also serve this commit (git archive) on the same database and index "
                                           "file after this code, and measure its latencies the same way")
    parser.add_argument("--baseline-first", action="store_true",
                        help="serve the baseline before this code, not after (each order's servers: the first runs "
                             "while the fresh import's database and files settle)")
    parser.add_argument("--out", default=str(ROOT / "bench/results/neighbors.json"))
    parser.add_argument("--quick", action="store_true", help="600 shapes, 30 requests")
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.requests, args.batches, args.uploads = "600", 30, 3, 3
    sizes = [int(s) for s in args.sizes.split(",")]
    work = Path(tempfile.mkdtemp(prefix="scalescope-bench-nn-"))
    results = {"command": " ".join(sys.argv), "uptime": subprocess.run(["uptime"], capture_output=True,
                                                                         text=True).stdout.strip(), "sizes": {}}
    try:
        for shape in args.shapes.split(","):
            for n in sizes:
                tag = str(n) if shape == "clustered" else f"{n}-{shape}"
                results["sizes"][tag] = run_size(n, args, work, shape)
                write_result(args.out, results)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    results["uptime_end"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(write_result(args.out, results))


if __name__ == "__main__":
    main()
