"""Helpers of the benchmarks and the fault tests: PRIVATE PostgreSQL and Redis servers, process groups, RSS,
waiting, scratch databases on the local PostgreSQL (:func:`create_database`, :func:`drop_database`), and a
baseline commit's code for benchmarks that measure it beside this checkout (:func:`commit_tree`).

Fault tests restart or kill servers; doing that to the machine's shared PostgreSQL (5432) or Redis (6379) would
break every other test and colleague. So each fault test gets its own servers on free loopback ports:

- :class:`PrivatePostgres`: ``initdb`` + ``pg_ctl`` from ``/usr/lib/postgresql/*/bin`` in a temporary folder
  (as the ``postgres`` user when run as root, since initdb refuses root), trust auth, fsync off.
- :class:`PrivateRedis`: ``redis-server --port <free> --save '' --daemonize no`` as a child process, with the
  append-only file on (as docker-compose.yml deploys it) unless asked otherwise.
- :class:`Service`: any long-running child (gunicorn, celery) in its own process group, so that a SIGKILL
  reaches its forked children too, with its output in a log file.

Everything waits with a deadline and is cleaned up by ``close()`` / the context managers, also on failure.
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
# the local PostgreSQL's maintenance database, where databases of tests and benchmarks are created and dropped
PG_ADMIN_URL = os.environ.get("SCALESCOPE_TEST_PG_ADMIN", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


# ------------------------------------------------------------------------------------------------ generic


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.1) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned); AssertionError after ``timeout`` s.

    Exceptions of the predicate count as "not yet" (a server that is still starting refuses connections).
    """
    deadline = time.monotonic() + timeout
    last_error: BaseException | None = None
    while time.monotonic() < deadline:
        try:
            value = predicate()
        except Exception as exc:  # noqa: BLE001 - not ready yet
            last_error, value = exc, None
        if value:
            return value
        time.sleep(interval)
    suffix = f" (last error: {type(last_error).__name__}: {last_error})" if last_error else ""
    raise AssertionError(f"timed out after {timeout} s waiting for {what}{suffix}")


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex((host, port)) == 0


def signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to the process group led by ``proc`` (started with ``start_new_session=True``)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass


def kill_group(proc: subprocess.Popen, timeout: float = 10) -> None:
    """SIGKILL the whole group (a crash: no cleanup handlers run) and reap the leader."""
    signal_group(proc, signal.SIGKILL)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        pass
    _kill_leftover_group(proc.pid)


def stop_group(proc: subprocess.Popen, timeout: float = 15) -> None:
    """SIGTERM the group, SIGKILL it if it has not exited after ``timeout`` s."""
    signal_group(proc, signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
    _kill_leftover_group(proc.pid)


def _kill_leftover_group(pgid: int) -> None:
    """Children that outlived their leader keep the group id: kill them too (the group is ours alone)."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


# ------------------------------------------------------------------------------------------------ memory


def rss_kib(pid: int) -> int:
    """Resident set size of one process in KiB (``VmRSS`` of /proc/<pid>/status); 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        return 0
    return 0


def descendants(pid: int) -> list[int]:
    """``pid`` and every live descendant (from the parent ids in /proc/*/stat)."""
    children: dict[int, list[int]] = {}
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat) as handle:
                raw = handle.read()
        except OSError:
            continue
        # the command name may contain spaces and parentheses: fields start after the last ')'
        fields = raw[raw.rfind(")") + 2 :].split()
        children.setdefault(int(fields[1]), []).append(int(stat.split("/")[2]))
    found, stack = [], [pid]
    while stack:
        current = stack.pop()
        found.append(current)
        stack.extend(children.get(current, []))
    return found


def tree_rss_kib(pid: int) -> int:
    """Summed RSS (KiB) of ``pid`` and its descendants (gunicorn master + workers, celery + pool children)."""
    return sum(rss_kib(p) for p in descendants(pid))


# ------------------------------------------------------------------------------------------------ services


class Service:
    """A child process in its own session/process group, output to ``log_path``."""

    def __init__(self, argv: list[str], log_path: Path, env: dict[str, str], cwd: Path = REPO):
        self.argv, self.log_path, self.env, self.cwd = argv, Path(log_path), env, cwd
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(self.argv, cwd=self.cwd, env=self.env, stdout=log,
                                         stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self, tail: int = 4000) -> str:
        try:
            return self.log_path.read_bytes().decode(errors="replace")[-tail:]
        except FileNotFoundError:
            return ""

    def wait_for_log(self, needle: str, timeout: float = 60) -> None:
        def seen() -> bool:
            if not self.alive():
                raise AssertionError(f"{self.argv[:4]} exited with {self.proc.returncode}:\n{self.log()}")
            return needle.encode() in self.log_path.read_bytes()

        try:
            wait_until(seen, timeout, f"{needle!r} in {self.log_path.name}", interval=0.1)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{self.log()}") from None

    def kill(self) -> None:
        if self.proc is not None:
            kill_group(self.proc)

    def stop(self, timeout: float = 15) -> None:
        if self.proc is not None:
            stop_group(self.proc, timeout)

    def rss_kib(self) -> int:
        return tree_rss_kib(self.pid) if self.alive() else 0


def service_env(database_url: str, broker_url: str, queue: str, **extra: str) -> dict[str, str]:
    """Environment of a worker/API child bound to the given database, broker and queue (one BLAS thread)."""
    env = {
        **os.environ,
        "DATABASE_URL": database_url,
        "CELERY_BROKER_URL": broker_url,
        "SCALESCOPE_CELERY_QUEUE": queue,
        "OPENBLAS_NUM_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        **extra,
    }
    env.pop("CELERY_RESULT_BACKEND", None)
    return env


def all_queues(base: str) -> str:
    """``-Q`` of a worker that consumes every kind of task (mesh, analysis, blocks) of the base queue name."""
    from workers.broker import queue_names

    return ",".join(queue_names(base).values())


def celery_worker(env: dict[str, str], log_path: Path, *, concurrency: int = 1,
                  app: str = "workers.celery_app") -> Service:
    """``celery worker --pool prefork`` on the mesh, analysis and block queues of ``env`` (started; call
    ``wait_for_log(' ready.')``). ``app="tests.crashing_worker"`` adds the poison-mesh trigger."""
    queues = all_queues(env["SCALESCOPE_CELERY_QUEUE"])
    return Service(
        [sys.executable, "-m", "celery", "-A", app, "worker", "--pool", "prefork",
         "-c", str(concurrency), "-Q", queues, "--loglevel", "INFO",
         "--without-gossip", "--without-mingle", "--without-heartbeat", "-n", f"w{os.getpid()}-{time.time_ns()}@%h"],
        log_path, env,
    )


def gunicorn(env: dict[str, str], log_path: Path, port: int, *, workers: int = 2, threads: int = 2) -> Service:
    """``gunicorn api.wsgi:app`` on 127.0.0.1:port (started; wait with :func:`wait_http_ready`)."""
    return Service(
        [sys.executable, "-m", "gunicorn", "-w", str(workers), "--threads", str(threads), "-b", f"127.0.0.1:{port}",
         "--graceful-timeout", "5", "api.wsgi:app"],
        log_path, env,
    )


def wait_http_ready(service: Service, base: str, timeout: float = 60) -> None:
    import requests

    def ready() -> bool:
        if not service.alive():
            raise AssertionError(f"server exited:\n{service.log()}")
        return requests.get(f"{base}/healthz", timeout=2).status_code == 200

    wait_until(ready, timeout, f"{base}/healthz")


def started(service: Service, ready: Callable[[], bool], timeout: float = 90) -> Service:
    """``service`` once ``ready()`` is true; if it exits or ``timeout`` s pass first, it is stopped and a
    RuntimeError carries the end of its log (benchmarks start their servers this way)."""
    deadline = time.monotonic() + timeout
    while not ready():
        if not service.alive() or time.monotonic() > deadline:
            service.stop()
            raise RuntimeError(f"{service.argv[:4]} did not start:\n{service.log(3000)}")
        time.sleep(0.2)
    return service


def http_ok(base: str, path: str = "/readyz") -> Callable[[], bool]:
    """A readiness probe for :func:`started`: ``GET base+path`` answers 200 (connection errors: not yet)."""
    import requests

    def ok() -> bool:
        try:
            return requests.get(f"{base}{path}", timeout=2).status_code == 200
        except requests.RequestException:
            return False

    return ok


# ------------------------------------------------------------------------------------------------ Redis


class PrivateRedis:
    """A redis-server child on a free port (``appendonly``: queued messages survive a restart, as deployed)."""

    def __init__(self, directory: Path, *, appendonly: bool = True):
        if shutil.which("redis-server") is None:
            raise RuntimeError("redis-server is not installed")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.appendonly = appendonly
        self.proc: subprocess.Popen | None = None
        self.start()

    def url(self, db: int = 0) -> str:
        return f"redis://127.0.0.1:{self.port}/{db}"

    def start(self, timeout: float = 15) -> None:
        argv = ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                "--daemonize", "no", "--dir", str(self.directory), "--appendonly",
                "yes" if self.appendonly else "no", "--appendfsync", "always"]
        log = open(self.directory / "redis.log", "ab")
        try:
            self.proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        finally:
            log.close()
        wait_until(self.ping, timeout, f"redis on port {self.port}")

    def ping(self) -> bool:
        import redis

        return bool(redis.Redis(port=self.port, socket_connect_timeout=0.5, socket_timeout=0.5).ping())

    def stop(self, *, crash: bool = False) -> None:
        """SIGTERM (Redis flushes its AOF and exits) or, with ``crash``, SIGKILL."""
        if self.proc is not None:
            (kill_group if crash else stop_group)(self.proc)
            self.proc = None

    def restart(self, *, crash: bool = False, down_seconds: float = 0.0) -> None:
        self.stop(crash=crash)
        time.sleep(down_seconds)
        self.start()

    def close(self) -> None:
        self.stop(crash=True)

    def __enter__(self) -> PrivateRedis:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------ PostgreSQL


def postgres_bin() -> Path:
    """The newest ``/usr/lib/postgresql/<version>/bin`` holding initdb and pg_ctl."""
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    if not candidates:
        found = shutil.which("initdb")
        if found is None:
            raise RuntimeError("PostgreSQL server binaries (initdb, pg_ctl) not found")
        return Path(found).parent
    return Path(candidates[-1]).parent


class PrivatePostgres:
    """A throw-away PostgreSQL cluster on a free port: trust auth, superuser ``postgres``, fsync off.

    Its data folder lives under a fresh ``/tmp/scalescope-pg-*`` (pytest's tmp folders are private to root,
    and the server must run as the ``postgres`` user when the tests run as root).
    """

    def __init__(self, *, user: str = "postgres"):
        self.bin = postgres_bin()
        self.port = free_port()
        self.root = Path(tempfile.mkdtemp(prefix="scalescope-pg-"))
        self.data = self.root / "data"
        self.logfile = self.root / "postgres.log"
        self._as_user: list[str] = []
        if os.geteuid() == 0:  # initdb refuses to run as root
            import pwd

            entry = pwd.getpwnam(user)
            os.chown(self.root, entry.pw_uid, entry.pw_gid)
            self._as_user = ["runuser", "-u", user, "--"]
        try:
            self._run([str(self.bin / "initdb"), "-D", str(self.data), "-A", "trust", "-U", "postgres",
                       "--no-sync", "-E", "UTF8"], timeout=120)
            self.start()
        except BaseException:
            self.close()
            raise

    def _run(self, argv: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
        done = subprocess.run(self._as_user + argv, capture_output=True, text=True, timeout=timeout)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(argv[:2])} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}\n"
                               f"{self.log()}")
        return done

    def log(self) -> str:
        try:
            return self.logfile.read_text(errors="replace")[-3000:]
        except (FileNotFoundError, PermissionError):
            return ""

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def start(self) -> None:
        options = (f"-p {self.port} -c listen_addresses=127.0.0.1 -k {self.root} "
                   # fsync off: only the OS crash it protects against is out of scope; a killed server
                   # (immediate stop) still recovers every commit from the WAL in the page cache
                   "-c fsync=off -c max_connections=100")
        self._run([str(self.bin / "pg_ctl"), "-D", str(self.data), "-l", str(self.logfile), "-o", options,
                   "-w", "-t", "60", "start"], timeout=90)

    def stop(self, mode: str = "fast") -> None:
        """``pg_ctl stop -m fast`` (clients disconnected, clean) or ``immediate`` (a crash: recovery on start)."""
        if (self.data / "postmaster.pid").exists():
            self._run([str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop"],
                      timeout=90)

    def restart(self, mode: str = "fast", down_seconds: float = 0.0) -> None:
        self.stop(mode)
        time.sleep(down_seconds)
        self.start()

    def create_database(self, name: str, *, migrate: bool = True) -> str:
        """Create database ``name`` and (by default) run the Alembic migrations; returns its URL."""
        from sqlalchemy import create_engine, text

        engine = create_engine(self.url(), isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
        finally:
            engine.dispose()
        url = self.url(name)
        if migrate:
            from service.config import Settings
            from service.storage.db import upgrade

            upgrade(Settings(database_url=url))
        return url

    def close(self) -> None:
        """Stop the server whatever its state and delete its folder."""
        try:
            self.stop("immediate")
        except Exception:  # noqa: BLE001 - fall back to killing the postmaster by its pid file
            pid_file = self.data / "postmaster.pid"
            try:
                os.kill(int(pid_file.read_text().split()[0]), signal.SIGKILL)
            except (OSError, ValueError, IndexError):
                pass
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> PrivatePostgres:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------ Celery producer


def producer(broker_url: str, queue: str, task_time_limit: int):
    """A Celery app of its own for sending tasks to a private broker (the global ``workers.celery_app.app`` of
    this test process stays bound to the session's broker)."""
    from celery import Celery

    from service.config import Settings
    from workers.celery_app import configure

    return configure(Celery(f"faultkit-{queue}"), Settings(broker_url=broker_url, task_time_limit=task_time_limit,
                                                           celery_queue=queue))


def send_meshes(app, queue: str, mesh_ids: list[int]) -> None:
    for mesh_id in mesh_ids:
        app.send_task("scalescope.compute_mesh", args=(mesh_id,), kwargs={"hks_c": "4pi2", "K": None, "T": None},
                      queue=queue)


def send_analysis(app, queue: str, analysis_id: int) -> None:
    from workers.broker import queue_names

    app.send_task("scalescope.run_analysis", args=(analysis_id,), queue=queue_names(queue)["analysis"])


def commit_tree(commit: str, root: Path, *paths: str) -> Path:
    """``root`` holding ``paths`` (default: everything) of ``commit``, extracted with ``git archive`` once (an
    existing ``root`` is reused): a baseline's code, importable with ``root`` on ``sys.path``/``PYTHONPATH``."""
    if not root.exists():
        repo = Path(__file__).resolve().parents[1]
        archive = subprocess.run(["git", "archive", commit, *paths], cwd=repo, check=True, capture_output=True).stdout
        root.mkdir(parents=True)
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    return root


def create_database(name: str, *, drop_first: bool = False) -> str:
    """Create database ``name`` (via the ``postgres`` database) if absent; returns its URL."""
    from sqlalchemy import create_engine, text

    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        if drop_first:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        exists = conn.execute(text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": name}).scalar()
        if not exists:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name


def drop_database(name: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()
