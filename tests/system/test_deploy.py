"""The team deployment (issue 6): docker-compose.yml, Dockerfile, .env.example and the README's deploy section.

No Docker engine runs here, so the compose file is read with PyYAML and interpolated the way Compose does
(``${NAME:-default}``, ``${NAME:?error}``, ``$$``), and the commands of ``migrate``, ``api`` and ``worker`` are run
exactly as written, as local processes, with the same environment variable names; only the values that name
hosts (the database, the broker, the listening address) point at the local PostgreSQL, Redis and loopback.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import uuid
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
COMPOSE = REPO / "docker-compose.yml"
APP_SERVICES = ("migrate", "api", "worker")
PG_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/postgres"
REDIS_HOST, REDIS_PORT = "127.0.0.1", 6379

# ---------------------------------------------------------------- Compose interpolation (the subset we use)
_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


class MissingVariable(Exception):
    pass


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution over a loaded YAML tree (strings only, like Compose)."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def one(match: re.Match) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group(1) or match.group(4)
        op, arg = match.group(2), match.group(3) or ""
        present = name in env
        empty = present and env[name] == ""
        if op in (":-", "-") and (not present or (op == ":-" and empty)):
            return arg
        if op in (":?", "?") and (not present or (op == ":?" and empty)):
            raise MissingVariable(f"{name}: {arg}")
        return env.get(name, "")

    return _VAR.sub(one, value)


def read_env_file(path: Path) -> dict[str, str]:
    pairs = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, _, value = line.partition("=")
            pairs[name.strip()] = value.strip()
    return pairs


@pytest.fixture(scope="module")
def raw() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def compose(raw) -> dict[str, Any]:
    """The compose file as Compose would run it with the shipped .env.example."""
    return interpolate(raw, read_env_file(REPO / ".env.example"))


def config_env_names() -> set[str]:
    """Every configuration variable the service code reads (the Settings declarations and the Celery app)."""
    from service.config import environment_variables

    pattern = re.compile(r"""environ\.get\(\s*["']((?:DATABASE|CELERY|SCALESCOPE)_[A-Z0-9_]*|DATABASE_URL)["']""")
    names = set(environment_variables().values())
    for path in sorted((REPO / "workers").glob("*.py")):
        names.update(pattern.findall(path.read_text()))
    return names


# ---------------------------------------------------------------- the compose file
def test_services_and_profiles(compose):
    services = compose["services"]
    assert set(services) == {"postgres", "redis", "migrate", "api", "worker", "flower"}
    assert {name for name, s in services.items() if s.get("profiles")} == {"flower"}
    assert services["flower"]["profiles"] == ["monitoring"]
    for name in APP_SERVICES:  # one image built from the Dockerfile
        assert services[name]["build"]["context"] == "."
        assert services[name]["image"] == services["api"]["image"]
    for name in ("postgres", "redis", "flower"):  # pinned, never "latest"
        image = services[name]["image"]
        assert ":" in image and not image.endswith(":latest"), image


def test_healthchecks(compose):
    services = compose["services"]
    check = {name: " ".join(s["healthcheck"]["test"]) for name, s in services.items() if "healthcheck" in s}
    assert set(check) == {"postgres", "redis", "api", "worker"}
    assert "pg_isready" in check["postgres"]
    assert check["redis"] == "CMD redis-cli ping"
    assert "/readyz" in check["api"]
    assert "celery -A workers.celery_app inspect ping" in check["worker"]


def test_depends_on_conditions(compose):
    services = compose["services"]
    assert services["migrate"]["depends_on"] == {"postgres": {"condition": "service_healthy"}}
    assert services["migrate"]["command"] == ["alembic", "upgrade", "head"]
    assert services["migrate"]["restart"] == "no"  # one-shot
    for name in ("api", "worker"):
        assert services[name]["depends_on"] == {
            "postgres": {"condition": "service_healthy"},
            "redis": {"condition": "service_healthy"},
            "migrate": {"condition": "service_completed_successfully"},
        }


def test_named_volumes(compose):
    services, volumes = compose["services"], compose["volumes"]
    assert "pgdata:/var/lib/postgresql/data" in services["postgres"]["volumes"]
    assert "redisdata:/data" in services["redis"]["volumes"]
    # the neighbour index files survive a restart or an upgrade of the api (the image creates the folder)
    assert "neighbors:/var/lib/scalescope/neighbors" in services["api"]["volumes"]
    assert services["api"]["environment"]["SCALESCOPE_NEIGHBORS_CACHE_DIR"] == "/var/lib/scalescope/neighbors"
    assert "mkdir -p /var/lib/scalescope/neighbors" in (REPO / "Dockerfile").read_text()
    assert set(volumes) == {"pgdata", "redisdata", "neighbors"}


def test_worker_scales_and_api_is_published(compose):
    api, worker = compose["services"]["api"], compose["services"]["worker"]
    assert "container_name" not in worker and "ports" not in worker  # --scale worker=N needs both absent
    assert "container_name" not in api
    assert api["ports"] == ["8000:8000"]
    assert "--bind=0.0.0.0:8000" in api["environment"]["GUNICORN_CMD_ARGS"]
    assert worker["command"][:4] == ["celery", "-A", "workers.celery_app", "worker"]
    env_file = read_env_file(REPO / ".env.example")
    assert f"--concurrency={env_file['SCALESCOPE_WORKERS']}" in worker["command"]
    for name in APP_SERVICES:
        env = compose["services"][name]["environment"]
        assert env["OPENBLAS_NUM_THREADS"] == env["OMP_NUM_THREADS"] == "1"


def test_concurrency_follows_the_environment(raw):
    for workers in ("1", "7"):
        env = {**read_env_file(REPO / ".env.example"), "SCALESCOPE_WORKERS": workers}
        worker = interpolate(raw, env)["services"]["worker"]
        assert f"--concurrency={workers}" in worker["command"]
        assert worker["environment"]["SCALESCOPE_WORKERS"] == workers


def test_every_setting_reaches_every_app_service(compose):
    names = config_env_names()
    assert {"DATABASE_URL", "CELERY_BROKER_URL", "SCALESCOPE_K_MAX", "SCALESCOPE_T", "SCALESCOPE_API_KEYS"} <= names
    for service in APP_SERVICES:
        missing = names - set(compose["services"][service]["environment"])
        assert not missing, f"{service} does not set {sorted(missing)}"


def test_settings_documented_in_env_example_and_deploy_doc(raw):
    env_example = read_env_file(REPO / ".env.example")
    doc = (REPO / "README.md").read_text()
    table = {m.group(1) for m in re.finditer(r"^\| `([A-Z0-9_]+)`", doc, re.M)}
    # Hosts are fixed by the compose network; everything else a user may set is in .env.example.
    fixed = {"DATABASE_URL", "CELERY_BROKER_URL", "CELERY_RESULT_BACKEND"}
    assert config_env_names() - fixed <= set(env_example)
    assert config_env_names() <= table
    referenced = set(re.findall(r"\$\{([A-Z0-9_]+)", yaml.safe_dump(raw)))
    assert set(env_example) <= referenced, "a .env.example variable that compose never reads"
    assert referenced <= table, "a compose variable missing from the docs table"


def test_no_default_database_password(raw):
    env = read_env_file(REPO / ".env.example")
    del env["POSTGRES_PASSWORD"]
    with pytest.raises(MissingVariable, match="POSTGRES_PASSWORD"):
        interpolate(raw, env)
    ok = interpolate(raw, {**env, "POSTGRES_PASSWORD": "s3cret"})
    assert ok["services"]["api"]["environment"]["DATABASE_URL"] == (
        "postgresql+psycopg://scalescope:s3cret@postgres:5432/scalescope"
    )


def test_docker_compose_config_when_available(tmp_path):
    """`docker compose config` validates against the real Compose schema when the plugin is installed."""
    docker = shutil.which("docker")
    if docker is None or subprocess.run([docker, "compose", "version"], capture_output=True).returncode != 0:
        pytest.skip("the docker compose plugin is not installed here (the YAML tests above still ran)")
    env = {**os.environ, **read_env_file(REPO / ".env.example")}
    done = subprocess.run([docker, "compose", "-f", str(COMPOSE), "config", "-q"], env=env, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()


# ---------------------------------------------------------------- the Dockerfile
def dockerfile_stages() -> list[list[str]]:
    """Instructions (continuation lines joined, comments dropped) grouped by FROM stage."""
    text = re.sub(r"\\\n", " ", (REPO / "Dockerfile").read_text())
    stages: list[list[str]] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.upper().startswith("FROM "):
            stages.append([])
        stages[-1].append(line)
    return stages


def test_dockerfile_slim_nonroot_one_blas_thread():
    stages = dockerfile_stages()
    assert all(re.match(r"FROM python:3\.11-slim\b", stage[0]) for stage in stages)
    final = stages[-1]
    users = [line.split()[1] for line in final if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    env = " ".join(line for line in final if line.startswith("ENV "))
    assert "OPENBLAS_NUM_THREADS=1" in env
    assert not any(line.startswith("RUN pip") or "pip install" in line for line in final)  # no build in final


def test_dockerfile_has_no_secret():
    lines = [line for stage in dockerfile_stages() for line in stage]
    for line in lines:
        if line.startswith(("ENV ", "ARG ")):
            assert not re.search(r"(PASSWORD|SECRET|TOKEN|API_KEY)", line, re.I), line
        assert not re.search(r"postgres(ql)?(\+\w+)?://\S*:\S*@", line), line
        if line.startswith("COPY "):
            assert ".env" not in line.split()[1:-1], line
    ignore = (REPO / ".dockerignore").read_text().split()
    assert ".env" in ignore and ".git" in ignore and ".venv" in ignore


def test_dockerfile_installs_from_the_lock_like_make():
    """The image and make install the locked versions (requirements/*.lock, hash-checked), then the project itself
    without resolving again: the image `.` with the fast extra's lock, CI (make test -> make dev) `-e .` with the
    dev lock."""
    installs = [line for stage in dockerfile_stages() for line in stage if "pip install" in line]
    project_installs = [cmd.strip() for line in installs for cmd in re.findall(r"pip install ([^&]*)", line)
                        if "--upgrade pip" not in cmd]
    assert project_installs == ["--require-hashes -r requirements/image.lock", "--no-deps ."], project_installs
    assert "libsuitesparse-dev" in " ".join(dockerfile_stages()[0])  # CHOLMOD is compiled in the build stage
    assert "libcholmod3" in " ".join(dockerfile_stages()[-1]) and "build-essential" not in " ".join(
        dockerfile_stages()[-1])  # only its runtime library in the final image
    # CI: .ci/run -> make test -> the dev target.
    assert "make test" in (REPO / ".ci" / "run").read_text()
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"^test: dev\b", makefile, re.M)
    dev = re.search(r"^dev:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)
    assert "pip install -q -r $(DEV_LOCK)" in dev and "DEV_LOCK := requirements/dev$(if $(FAST),-fast).lock" in makefile
    assert "pip install -q --no-deps -e ." in dev
    install = re.search(r"^install:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)
    assert "pip install -q -r requirements/base.lock" in install
    assert re.search(r"^lock:", makefile, re.M)  # the one-command refresh
    # Everything the package build reads is copied into the build stage.
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    copied = {part.rstrip("/").removeprefix("./") for line in dockerfile_stages()[0] if line.startswith("COPY ")
              for part in line.split()[1:-1]}
    packages = set(pyproject["tool"]["setuptools"]["package-dir"].values())  # the folders the wheel maps
    assert {"pyproject.toml", pyproject["project"]["readme"]} | packages <= copied
    final_copies = " ".join(line for line in dockerfile_stages()[-1] if line.startswith("COPY "))
    assert "alembic.ini" in final_copies and "migrations" in final_copies  # `alembic upgrade head` in /app


def test_non_editable_install_holds_what_compose_runs(tmp_path):
    """Build the wheel the image installs (`pip install .` is not editable) and look inside it."""
    src = tmp_path / "src"
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    src.mkdir()
    for name in ("pyproject.toml", pyproject["project"]["readme"]):
        shutil.copy(REPO / name, src / name)
    for package in ("service", "workers", "api", "cli", "migrations", "scalescope"):
        shutil.copytree(REPO / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), "."],
        cwd=src, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    (wheel,) = tmp_path.glob("scalescope-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    versions = [p.relative_to(REPO).as_posix() for p in (REPO / "migrations" / "versions").glob("*.py")]
    # one top-level package: the core folders under scalescope/_core/ (README "Packaging: one top-level name")
    expected = {"service/config.py", "cli/__init__.py", "cli/upload.py", "migrations/env.py",
                "migrations/script.py.mako", "workers/celery_app.py", "api/wsgi.py", *versions}
    expected = {f"scalescope/_core/{name}" for name in expected} | {"scalescope/__init__.py", "scalescope/pth.py"}
    assert expected <= names, sorted(expected - names)
    assert {n.split("/")[0] for n in names if not n.startswith("scalescope-")} == {"scalescope"}
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "scalescope = scalescope.__main__:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


# ---------------------------------------------------------------- every command the compose file runs
def _app_commands(compose) -> dict[str, list[str]]:
    return {name: compose["services"][name]["command"] for name in APP_SERVICES}


def test_every_command_resolves_here(compose):
    for name, argv in _app_commands(compose).items():
        assert (BIN / argv[0]).is_file(), f"{name}: {argv[0]} is not installed in the venv"
    alembic_ini = (REPO / "alembic.ini").read_text()
    assert re.search(r"^script_location = %\(here\)s/migrations$", alembic_ini, re.M)
    assert (REPO / "migrations" / "env.py").is_file()
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert pyproject["project"]["scripts"]["scalescope"] == "scalescope.__main__:main"  # `compose exec api scalescope`
    celery_app = compose["services"]["worker"]["command"][2]
    assert (REPO / Path(*celery_app.split("."))).with_suffix(".py").is_file()
    module, _, attr = compose["services"]["api"]["command"][1].partition(":")
    wsgi = (REPO / Path(*module.split("."))).with_suffix(".py")
    if not wsgi.exists():
        pytest.skip(f"{wsgi.relative_to(REPO)} is not written yet (issue 5)")
    assert re.search(rf"^{attr}\s*=", wsgi.read_text(), re.M), f"{module} defines no {attr}"


# ---------------------------------------------------------------- the stack, run here for real
def _reachable(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=1).close()
        return True
    except OSError:
        return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def throwaway_database() -> Iterator[str]:
    """A fresh PostgreSQL database, dropped afterwards; yields its SQLAlchemy URL."""
    import psycopg

    name = f"scalescope_deploy_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@contextmanager
def redis_database() -> Iterator[int]:
    """An empty Redis database number in 1-7 (claimed with a marker key), flushed afterwards.

    0 is a developer's own stack and 8-15 belong to tests/conftest.py's Celery fixtures: never touched here.
    """
    import redis

    numbers = list(range(1, 8))
    random.shuffle(numbers)
    for number in numbers:
        client = redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=number)
        if client.dbsize() == 0 and client.set("scalescope:test-claim", "1", nx=True, ex=900):
            try:
                yield number
            finally:
                client.flushdb()
            return
    pytest.skip("no empty Redis database number 1-7 is free")


@contextmanager
def running(argv: list[str], env: dict[str, str], log: Path) -> Iterator[subprocess.Popen]:
    """A process in its own group; on exit SIGTERM to that group, SIGKILL if it lingers."""
    with log.open("wb") as out:
        proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=10)


def local_service_env(compose_service: dict[str, Any], database_url: str, redis_db: int, queue: str,
                      port: int) -> dict[str, str]:
    """The service's own variables (same names, same values) except those naming hosts: local ones instead."""
    env = dict(compose_service["environment"])
    redis_url = f"redis://{REDIS_HOST}:{REDIS_PORT}/{redis_db}"
    local = {"DATABASE_URL": database_url, "CELERY_BROKER_URL": redis_url, "CELERY_RESULT_BACKEND": redis_url,
             "SCALESCOPE_CELERY_QUEUE": queue}
    assert set(local) <= set(env)
    env.update(local)
    if "GUNICORN_CMD_ARGS" in env:
        env["GUNICORN_CMD_ARGS"], n = re.subn(r"--bind=\S+", f"--bind=127.0.0.1:{port}", env["GUNICORN_CMD_ARGS"])
        assert n == 1
    base = {k: v for k, v in os.environ.items() if not k.startswith(("SCALESCOPE_", "CELERY_", "DATABASE_"))}
    return {**base, **env, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
            "HOSTNAME": socket.gethostname(), "MPLBACKEND": "Agg"}


def write_meshes(folder: Path) -> int:
    """Six small labelled meshes (642 vertices; two classes of three, enough for the three analysis folds),
    made here so that the test needs no dataset."""
    import numpy as np
    import trimesh

    folder.mkdir()
    rng = np.random.default_rng(6)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    rows = ["file,class"]
    for i in range(6):
        label, squash = ("round", 0.0) if i % 2 == 0 else ("squashed", 0.5)
        vertices = (sphere.vertices * (1.0, 1.0 + 0.05 * i, 1.0 - squash)
                    + rng.normal(scale=1e-3, size=sphere.vertices.shape))
        trimesh.Trimesh(vertices, sphere.faces, process=False).export(folder / f"shape{i}.off")
        rows.append(f"shape{i}.off,{label}")
    (folder / "labels.csv").write_text("\n".join(rows) + "\n")
    return len(rows) - 1


def _wait_until(condition, timeout: float, what: str, procs: list[subprocess.Popen], logs: list[Path]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        for proc, log in zip(procs, logs, strict=False):
            if proc.poll() is not None:
                pytest.fail(f"{proc.args[0]} exited with {proc.returncode} while waiting for {what}:\n"
                            + log.read_text()[-3000:])
        time.sleep(0.5)
    pytest.fail(f"timed out after {timeout} s waiting for {what}:\n"
                + "\n".join(log.read_text()[-2000:] for log in logs))


def _missing_components() -> list[str]:
    needed = ["api/wsgi.py", "workers/tasks.py", "migrations/env.py"]
    missing = [p for p in needed if not (REPO / p).exists()]
    apikey = subprocess.run([str(BIN / "scalescope"), "apikey", "--help"], capture_output=True)
    if apikey.returncode != 0:
        missing.append("`scalescope apikey`")
    return missing


@pytest.mark.services
@pytest.mark.timeout(300)
def test_stack_runs_as_compose_says(compose, tmp_path):
    """migrate, api and worker started from their compose command lines drive one upload to `done`."""
    if not (_reachable("127.0.0.1", 5432) and _reachable(REDIS_HOST, REDIS_PORT)):
        pytest.skip("the local PostgreSQL (5432) and Redis (6379) are not running")
    missing = _missing_components()
    if missing:
        pytest.skip(f"not written yet: {', '.join(missing)}")
    import requests

    # What a user would put in .env, with one worker process and one API process on this 2-core machine.
    env_file = {**read_env_file(REPO / ".env.example"), "SCALESCOPE_WORKERS": "1", "SCALESCOPE_API_WORKERS": "1"}
    raw = yaml.safe_load(COMPOSE.read_text())
    services = interpolate(raw, env_file)["services"]
    port = _free_port()
    queue = f"deploy-test-{uuid.uuid4().hex[:8]}"
    folder = tmp_path / "meshes"
    n_meshes = write_meshes(folder)
    with throwaway_database() as database_url, redis_database() as redis_db:
        envs = {name: local_service_env(services[name], database_url, redis_db, queue, port) for name in APP_SERVICES}
        migrate = subprocess.run(services["migrate"]["command"], cwd=REPO, env=envs["migrate"],
                                 capture_output=True, text=True, timeout=120)
        assert migrate.returncode == 0, migrate.stderr  # service_completed_successfully
        logs = [tmp_path / "api.log", tmp_path / "worker.log"]
        with running(services["api"]["command"], envs["api"], logs[0]) as api, \
                running(services["worker"]["command"], envs["worker"], logs[1]) as worker:
            url = f"http://127.0.0.1:{port}"

            def ready() -> bool:
                try:
                    return requests.get(url + "/readyz", timeout=2).status_code == 200
                except requests.RequestException:
                    return False

            _wait_until(ready, 60, "the API's /readyz", [api, worker], logs)
            # The api healthcheck, as written (its port is the container's 8000: here the free port).
            api_check = [a.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
                         for a in services["api"]["healthcheck"]["test"][1:]]
            assert subprocess.run(api_check, env=envs["api"], timeout=30).returncode == 0
            # The worker healthcheck (CMD-SHELL): pings this worker's own node until it answers.
            worker_check = services["worker"]["healthcheck"]["test"]
            assert worker_check[0] == "CMD-SHELL"
            _wait_until(lambda: subprocess.run(["sh", "-c", worker_check[1]], env=envs["worker"],
                                               capture_output=True, timeout=60).returncode == 0,
                        90, "`celery inspect ping` of the worker", [api, worker], logs)
            # `docker compose exec api scalescope apikey create alice`
            created = subprocess.run(["scalescope", "apikey", "create", "deploy-test"], env=envs["api"],
                                     capture_output=True, text=True, timeout=60)
            assert created.returncode == 0, created.stderr
            key = re.search(r"ss_[A-Za-z0-9_-]{20,}", created.stdout).group(0)
            client_env = {k: v for k, v in os.environ.items() if not k.startswith(("SCALESCOPE_", "CELERY_"))}
            uploaded = subprocess.run(
                [str(BIN / "scalescope"), "upload", str(folder), "--url", url, "--key", key, "--dataset", "deploy",
                 "--wait", "--timeout", "120", "--quiet", "--jobs", "1"],  # --jobs 1: labels.csv order exactly
                env=client_env, capture_output=True, text=True, timeout=180,
            )
            assert uploaded.returncode == 0, uploaded.stdout + uploaded.stderr + logs[1].read_text()[-3000:]
            assert f"{n_meshes} uploaded" in uploaded.stdout
            assert f"computed: {n_meshes} done, 0 failed" in uploaded.stdout
            datasets = requests.get(url + "/api/v1/datasets", timeout=10).json()["items"]
            (dataset,) = [d for d in datasets if d["name"] == "deploy"]
            assert dataset["counts"]["done"] == dataset["counts"]["total"] == n_meshes
            meshes = requests.get(f"{url}/api/v1/datasets/{dataset['id']}/meshes", timeout=10).json()["items"]
            assert [m["label"] for m in meshes] == ["round", "squashed"] * 3  # labels.csv order
            assert all(m["n_vertices"] == 642 and m["eigenvalues"]["k_max"] == 150 for m in meshes)
            # An analysis through the worker, then its report, with the remote helpers.
            analyzed = subprocess.run(
                [str(BIN / "scalescope"), "remote", "analyze", "deploy", "--url", url, "--key", key,
                 "--timeout", "120"], env=client_env, capture_output=True, text=True, timeout=180,
            )
            assert analyzed.returncode == 0, analyzed.stdout + analyzed.stderr + logs[1].read_text()[-3000:]
            analysis_id = re.search(r"analysis (\d+) done", analyzed.stdout).group(1)
            report = tmp_path / "report" / "report.md"
            reported = subprocess.run(
                [str(BIN / "scalescope"), "remote", "report", analysis_id, "--url", url, "--out", str(report.parent)],
                env=client_env, capture_output=True, text=True, timeout=60,
            )
            assert reported.returncode == 0, reported.stderr
            assert report.read_text() == requests.get(f"{url}/api/v1/analyses/{analysis_id}/report", timeout=10).text
            assert "WKS" in report.read_text()
            # every file the report links to was downloaded beside it
            listed = requests.get(f"{url}/api/v1/analyses/{analysis_id}/files", timeout=10).json()
            assert listed and all((report.parent / f["path"]).stat().st_size == f["size"] for f in listed)
            for link in re.findall(r"\]\(((?:figures|tables)/[^)\s]+)\)", report.read_text()):
                assert (report.parent / link).is_file(), link
            assert api.poll() is None and worker.poll() is None


# ---------------------------------------------------------------- the image's build stage, run here
def _host_has_debian_packages(names: list[str]) -> list[str]:
    """The names among ``names`` that dpkg does not report as installed on this host."""
    missing = []
    for name in names:
        done = subprocess.run(["dpkg", "-s", name], capture_output=True, text=True)
        if done.returncode or "install ok installed" not in done.stdout:
            missing.append(name)
    return missing


@pytest.mark.slow
def test_dockerfile_build_stage_runs_here(tmp_path):
    """No engine runs here, so the build stage's instructions are carried out as written, in a scratch root:
    its ``apt-get install`` packages must already be on this host (CI's .ci/run installs libsuitesparse-dev),
    every other RUN line runs in a shell with ``/opt/venv`` and ``/src`` moved under tmp_path, COPY copies from
    the checkout, ENV and WORKDIR apply. The stage ends by asserting that CHOLMOD loads from the installed (not
    editable) package; then the final stage's CHOLMOD check runs with that venv from outside the sources."""
    if shutil.which("dpkg") is None:
        pytest.skip("not a Debian host: the build stage's apt packages cannot be checked")
    stages = dockerfile_stages()
    build = stages[0]
    roots = {"/opt/venv": str(tmp_path / "opt" / "venv"), "/src": str(tmp_path / "src")}

    def moved(text: str) -> str:
        for old, new in roots.items():
            text = re.sub(rf"{re.escape(old)}(?=[/\s:]|$)", new, text)
        return text

    env = {"HOME": str(tmp_path), "PATH": os.environ["PATH"], "OPENBLAS_NUM_THREADS": "1",
           "PIP_CACHE_DIR": os.environ.get("PIP_CACHE_DIR", str(Path.home() / ".cache" / "pip"))}
    workdir = tmp_path
    ran = []
    for line in build[1:]:
        op, _, rest = line.partition(" ")
        op = op.upper()
        if op == "ENV":
            for name, value in re.findall(r"(\w+)=(\S+)", rest):
                env[name] = moved(value).replace("$PATH", env["PATH"])
        elif op == "WORKDIR":
            workdir = Path(moved(rest.strip()))
            workdir.mkdir(parents=True, exist_ok=True)
        elif op == "COPY":
            *sources, dest = rest.split()
            target = workdir / dest if not dest.startswith("/") else Path(moved(dest))
            for source in sources:
                origin = REPO / source.removeprefix("./")
                if origin.is_dir():
                    shutil.copytree(origin, target if len(sources) == 1 and not dest.endswith("/") else
                                    target / origin.name, ignore=shutil.ignore_patterns("__pycache__"),
                                    dirs_exist_ok=True)
                else:
                    target.mkdir(parents=True, exist_ok=True) if dest.endswith("/") else None
                    shutil.copy(origin, target / origin.name if dest.endswith("/") else target)
        elif op == "RUN" and "apt-get install" in rest:
            packages = [p for p in re.search(r"apt-get install ([^&]*)", rest).group(1).split()
                        if not p.startswith("-")]
            missing = _host_has_debian_packages(packages)
            if missing:
                pytest.skip(f"the build stage needs {missing} on this host (apt-get install them; .ci/run does)")
            ran.append("apt:" + " ".join(packages))
        elif op == "RUN":
            command = moved(rest)
            done = subprocess.run(["bash", "-euo", "pipefail", "-c", command], cwd=workdir, env=env,
                                  capture_output=True, text=True, timeout=900)
            assert done.returncode == 0, f"RUN {command}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
            ran.append(command)
        else:
            raise AssertionError(f"the build stage uses {op}, which this test does not carry out")
    assert any("import sksparse.cholmod" in c for c in ran) and any("cholmod_available" in c for c in ran)
    # The final stage's check, with the venv the runtime stage copies, from a folder without the sources.
    check = next(line for line in stages[-1] if line.startswith("RUN python -c") and "cholmod_available" in line)
    python = Path(roots["/opt/venv"]) / "bin" / "python"
    code = re.search(r'-c "(.*)"$', check).group(1)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    done = subprocess.run([str(python), "-c", code + "; import service; print(service.__file__)"], cwd=elsewhere,
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith(roots["/opt/venv"])  # the installed package, not the checkout
