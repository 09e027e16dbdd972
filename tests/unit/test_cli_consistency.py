"""The command line says the same thing everywhere: ``-h`` on every command, one set of analysis options for
``analyze`` and ``remote analyze``, "did you mean" for a descriptor typo with no analysis row left behind (CLI and
API), ``analyses list`` / ``report ID`` from the database, readable errors when the server is down."""

from __future__ import annotations

import socket

import click
import pytest
from click.testing import CliRunner

from cli import cli

REMOTE_ONLY = {"url", "key", "wait", "timeout"}
LOCAL_ONLY = {"out_dir"}


def _commands(group: click.Group, path: tuple[str, ...] = ()):
    for name, command in sorted(group.commands.items()):
        yield (*path, name), command
        if isinstance(command, click.Group):
            yield from _commands(command, (*path, name))


def test_every_command_takes_dash_h():
    paths = [path for path, _ in _commands(cli)]
    assert ("remote", "report") in paths and ("analyses", "list") in paths and ("report",) in paths
    for path in [(), *paths]:
        result = CliRunner().invoke(cli, [*path, "-h"])
        assert result.exit_code == 0, (path, result.output)
        assert result.output.startswith("Usage: ") and "-h, --help" in result.output, path


def _options(command: click.Command) -> dict[str, tuple]:
    return {p.name: (tuple(p.opts), p.default, p.multiple, getattr(p.type, "name", None))
            for p in command.params if isinstance(p, click.Option) and p.name != "help"}


def test_analyze_and_remote_analyze_have_the_same_options():
    local, remote = _options(cli.commands["analyze"]), _options(cli.commands["remote"].commands["analyze"])
    shared = set(local) - LOCAL_ONLY
    assert shared == set(remote) - REMOTE_ONLY, (shared ^ (set(remote) - REMOTE_ONLY))
    for name in shared:
        assert local[name] == remote[name], name
    assert {"descriptors", "primary", "seed", "n_boot", "hks_c", "n_random", "exact_budget", "quiet"} <= shared
    assert local["descriptors"][2]  # repeatable: the set to audit, in both


# ---------------------------------------------------------------- the local database path (SQLite here)


@pytest.fixture()
def sqlite_env(tmp_path, monkeypatch):
    for name in ("CELERY_BROKER_URL", "SCALESCOPE_WORKERS"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{tmp_path / 'cli.db'}")
    from service.config import get_settings

    return get_settings()


@pytest.fixture()
def toy(sqlite_env, tmp_path):
    """A dataset ``toy`` of 8 labelled meshes (not computed)."""
    import trimesh

    from service.storage.db import ensure_schema
    from service.usecases import ingest_dataset

    folder = tmp_path / "shapes"
    (folder / "m").mkdir(parents=True)
    sphere = trimesh.creation.icosphere(subdivisions=2)
    rows = []
    for i in range(8):
        trimesh.Trimesh(sphere.vertices * (1, 1 + 0.05 * i, 1), sphere.faces, process=False).export(folder / "m" /
                                                                                                     f"s{i}.off")
        rows.append(f"m/s{i}.off,c{i % 2}")
    (folder / "labels.csv").write_text("file,class\n" + "\n".join(rows) + "\n")
    ensure_schema(sqlite_env)
    ingest_dataset(folder, dataset="toy", settings=sqlite_env)
    return "toy"


def _analysis_count(settings) -> int:
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(settings) as session:
        return len(repo.list_analyses(session))


def test_a_descriptor_typo_is_refused_with_a_suggestion_and_nothing_stored(toy, sqlite_env):
    before = _analysis_count(sqlite_env)
    result = CliRunner().invoke(cli, ["analyze", "toy", "--descriptor", "WSK", "--descriptor", "mine2", "--quiet"])
    assert result.exit_code != 0
    message = str(result.exception or "") + result.output
    assert "did you mean 'WKS'?" in message and "'mine2'" in message
    assert _analysis_count(sqlite_env) == before  # no failed analysis row left behind


# ---------------------------------------------------------------- the remote commands without a server


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("args", [["remote", "report", "1"], ["remote", "results", "1"],
                                  ["remote", "analyze", "x", "--key", "k"], ["upload", "{dir}", "--key", "k"]])
def test_a_server_that_is_down_is_one_readable_line(args, tmp_path):
    (tmp_path / "a.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    url = f"http://127.0.0.1:{_free_port()}"
    result = CliRunner().invoke(cli, [*(a.replace("{dir}", str(tmp_path)) for a in args), "--url", url])
    assert result.exit_code == 1
    assert f"cannot reach the server at {url} (connection refused" in result.output
    assert "Max retries" not in result.output and "HTTPConnectionPool" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_url_without_scheme_is_refused():
    result = CliRunner().invoke(cli, ["remote", "results", "1", "--url", "localhost:8000"])
    assert result.exit_code == 2 and "must start with http://" in result.output


def test_the_analysis_progress_reaches_the_terminal(toy, sqlite_env):
    """The job's progress writer (the database row, the source of truth) also tells this process's listeners:
    the local analyze/reproduce bar (workers/dispatch.py) shows each stage and fraction."""
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from workers.jobs.progress import PROGRESS_LISTENERS, ProgressWriter

    with session_scope(sqlite_env) as session:
        analysis_id = repo.create_analysis(session, repo.require_dataset(session, toy), {"K": 100, "T": 32}).id
    heard = []
    PROGRESS_LISTENERS.append(lambda stage, fraction: heard.append((stage, fraction)))
    try:
        write = ProgressWriter(sqlite_env, analysis_id, (0.0, 0.5))
        write("blocks: saliency", 0.5)
        write("reduce", 1.0)
    finally:
        PROGRESS_LISTENERS.clear()
    assert heard == [("blocks: saliency", 0.25), ("reduce", 0.5)]
    with session_scope(sqlite_env) as session:
        row = repo.require_analysis(session, analysis_id)
        assert (row.stage, row.progress) == ("reduce", 0.5)
