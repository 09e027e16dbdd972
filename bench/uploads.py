"""Upload throughput of the CLI client: today's one-at-a-time client against ``--jobs N``, in one run, against a
real gunicorn API on 127.0.0.1 (a throwaway PostgreSQL database, a Redis database number, no worker: meshes stay
queued, only the upload is measured).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/uploads.py --meshes 60 --jobs 4 --workers 2 \
        [--out bench/results/uploads.json]

The baseline is the client of commit ``--baseline-rev`` (default 2429059, before concurrent uploads), loaded
from git into a module of its own, run through click exactly as ``scalescope upload`` ran it. Each run uploads the
same files into a new dataset; runs alternate (baseline, new, baseline, new, ...) ``--rounds`` times, after
``--warmup`` untimed rounds of both (each gunicorn worker pays its first requests' one-time costs, e.g. lazy imports
and SQLAlchemy's statement cache, before anything is timed: the arm that happened to meet a cold worker would carry
them). Prints one JSON document: wall and client CPU seconds of every run (warm-up runs listed apart), the medians
and the ratio baseline / new, the same ratio with a new process's start (``cli_start_s``) added to both, and with
each client's own start (``baseline_cli_start_s``: the baseline commit's ``upload --help``) added to its runs.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import platform
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench import faultkit  # noqa: E402 - throwaway databases and free ports, shared with the tests


def make_meshes(folder: Path, n: int, classes: int = 6) -> Path:
    """``n`` distinct 642-vertex OFF files (~34 KB each) in ``classes`` classes, with labels.csv (class-major)."""
    import numpy as np
    import trimesh

    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    (folder / "meshes").mkdir(parents=True)
    rows = []
    for i in range(n):
        c = i * classes // n
        vertices = sphere.vertices * (1.0, 1.0 + 0.1 * c, 1.0) + rng.normal(scale=1e-3, size=sphere.vertices.shape)
        name = f"meshes/c{c}_{i:03d}.off"
        lines = [f"OFF\n{len(vertices)} {len(sphere.faces)} 0"]
        lines += [f"{x:.5f} {y:.5f} {z:.5f}" for x, y, z in vertices]
        lines += [f"3 {a} {b} {c}" for a, b, c in sphere.faces]
        (folder / name).write_text("\n".join(lines) + "\n")
        rows.append(f"{name},class{c}")
    (folder / "labels.csv").write_text("file,class\n" + "\n".join(rows) + "\n")
    return folder


@contextlib.contextmanager
def throwaway_database() -> Iterator[str]:
    """A fresh PostgreSQL database for one run (faultkit's create/drop), dropped afterwards; yields its URL."""
    name = f"scalescope_bench_uploads_{uuid.uuid4().hex[:8]}"
    url = faultkit.create_database(name)
    try:
        yield url
    finally:
        faultkit.drop_database(name)


def _redis_db() -> int:
    import redis

    for number in range(1, 8):
        client = redis.Redis(host="127.0.0.1", port=6379, db=number)
        if client.dbsize() == 0 and client.set("scalescope:bench-claim", "1", nx=True, ex=900):
            return number
    raise SystemExit("no empty Redis database 1-7")


@contextlib.contextmanager
def server(workers: int, key: str, log: Path) -> Iterator[str]:
    """gunicorn api.wsgi:app on a free loopback port with ``workers`` processes; yields its URL."""
    import redis
    import requests

    port, redis_db = faultkit.free_port(), _redis_db()
    with throwaway_database() as database_url:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("SCALESCOPE_", "CELERY_", "DATABASE_"))}
        env.update(DATABASE_URL=database_url, CELERY_BROKER_URL=f"redis://127.0.0.1:6379/{redis_db}",
                   SCALESCOPE_CELERY_QUEUE=f"bench-uploads-{uuid.uuid4().hex[:8]}", SCALESCOPE_API_KEYS=key,
                   OPENBLAS_NUM_THREADS="1", PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}",
                   GUNICORN_CMD_ARGS=f"--bind=127.0.0.1:{port} --workers={workers}")
        subprocess.run([str(BIN / "alembic"), "upgrade", "head"], cwd=REPO, env=env, check=True,
                       capture_output=True, timeout=120)
        with log.open("wb") as out:
            proc = subprocess.Popen([str(BIN / "gunicorn"), "api.wsgi:app"], cwd=REPO, env=env, stdout=out,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        try:
            url, deadline = f"http://127.0.0.1:{port}", time.monotonic() + 60
            while True:
                with contextlib.suppress(requests.RequestException):
                    if requests.get(url + "/healthz", timeout=2).status_code == 200:
                        break
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"the API did not start: {log.read_text()[-2000:]}")
                time.sleep(0.3)
            yield url
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=30)
            redis.Redis(host="127.0.0.1", port=6379, db=redis_db).flushdb()


def baseline_command(rev: str):
    """The ``upload`` click command of ``rev``'s cli/upload.py (today's sequential client)."""
    source = subprocess.run(["git", "show", f"{rev}:cli/upload.py"], cwd=REPO, check=True, capture_output=True,
                            text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="bench-uploads-")) / "baseline_upload.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("baseline_upload", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["baseline_upload"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module.upload_command


def timed(command, args: list[str]) -> dict:
    from click.testing import CliRunner

    cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    result = CliRunner().invoke(command, args, catch_exceptions=False)
    wall, cpu1 = time.perf_counter() - wall0, resource.getrusage(resource.RUSAGE_SELF)
    if result.exit_code != 0:
        raise SystemExit(f"upload failed: {result.output}")
    return {"wall_s": round(wall, 3), "client_cpu_s": round(cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime -
                                                            cpu0.ru_stime, 3), "output": result.output.strip()}


def cli_start_seconds(repeat: int = 3, rev: str | None = None) -> float:
    """Median wall of ``scalescope upload --help`` in a new process: the interpreter start and imports that a real
    ``scalescope upload`` pays before its first request, outside the timed runs (they run the click command in
    this process). ``rev``: the same command of that commit's whole tree (``git archive`` into a temporary folder,
    run as ``python -c "from cli import main; main()"``), today's client's own start."""
    command, cwd, env = [str(BIN / "scalescope"), "upload", "--help"], None, None
    if rev is not None:
        cwd = str(faultkit.commit_tree(rev, Path(tempfile.mkdtemp(prefix="bench-uploads-start-")) / rev))
        command, env = [sys.executable, "-c", "from cli import main; main()", "upload", "--help"], \
            {**os.environ, "PYTHONPATH": cwd}
    walls = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(command, cwd=cwd, env=env, check=True, capture_output=True, timeout=120)
        walls.append(time.perf_counter() - start)
    return round(statistics.median(walls), 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=int, default=60)
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2, help="gunicorn worker processes")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds of both clients first")
    parser.add_argument("--baseline-rev", default="2429059")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from cli.bench import write_result
    from cli.upload import upload_command

    baseline = baseline_command(args.baseline_rev)
    key = "ss_bench-uploads-" + uuid.uuid4().hex
    runs: dict[str, list[dict]] = {"baseline": [], "new": []}
    warmup: dict[str, list[dict]] = {"baseline": [], "new": []}
    with tempfile.TemporaryDirectory(prefix="bench-uploads-") as tmp:
        folder = make_meshes(Path(tmp) / "pool", args.meshes)
        with server(args.workers, key, Path(tmp) / "api.log") as url:
            common = [str(folder), "--url", url, "--key", key, "--quiet"]
            for r in range(-args.warmup, args.rounds):
                into, tag = (runs, str(r)) if r >= 0 else (warmup, f"warmup{-r}")
                into["baseline"].append(timed(baseline, common + ["--dataset", f"base-{tag}"]))
                into["new"].append(timed(upload_command, common + ["--dataset", f"new-{tag}", "--jobs",
                                                                   str(args.jobs)]))
    med = {k: statistics.median(run["wall_s"] for run in v) for k, v in runs.items()}
    start, baseline_start = cli_start_seconds(), cli_start_seconds(rev=args.baseline_rev)
    doc = {"machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}, "
                      f"load {os.getloadavg()[0]:.1f}",
           "meshes": args.meshes, "jobs": args.jobs, "gunicorn_workers": args.workers, "warmup_runs": warmup,
           "runs": runs,
           "median_wall_s": med, "ratio_baseline_over_new": round(med["baseline"] / med["new"], 2),
           "cli_start_s": start, "ratio_with_cli_start": round((med["baseline"] + start) / (med["new"] + start), 2),
           "baseline_cli_start_s": baseline_start,
           "ratio_each_with_its_start": round((med["baseline"] + baseline_start) / (med["new"] + start), 2)}
    print(json.dumps(doc, indent=2))
    if args.out:
        write_result(args.out, doc)


if __name__ == "__main__":
    main()
