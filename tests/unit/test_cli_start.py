"""The ``scalescope`` command starts light: ``--help``, ``upload`` and ``remote`` import no database, queue, web or
SciPy module (each command's module is loaded when that command runs or shows its help, cli/lazy.py), and the
group's one-line help of a command not yet loaded is the command's own."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("sqlalchemy", "scipy", "flask", "celery")


def _loaded_after(code: str) -> list[str]:
    """The heavy top-level packages in ``sys.modules`` after ``code`` ran in a new interpreter (other tests'
    imports cannot mask one)."""
    probe = f"{code}\nimport sys\nprint(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return eval(done.stdout.strip().splitlines()[-1])


def test_importing_the_upload_and_remote_commands_loads_no_heavy_module():
    assert _loaded_after("import cli.upload, cli.remote") == []


@pytest.mark.parametrize("args", [["--help"], ["upload", "--help"], ["remote", "-h"], ["remote", "report", "-h"]])
def test_help_of_the_group_upload_and_remote_loads_no_heavy_module(args):
    code = ("from click.testing import CliRunner\nfrom cli import cli\n"
            f"r = CliRunner().invoke(cli, {args!r})\nassert r.exit_code == 0 and r.output.startswith('Usage:'), r")
    assert _loaded_after(code) == []


def test_the_registry_names_every_command_and_its_one_line_help():
    from cli import COMMANDS, cli
    from cli.remote import REMOTE_COMMANDS, remote_group

    for group, registry in ((cli, COMMANDS), (remote_group, REMOTE_COMMANDS)):
        commands = {name: group.commands[name] for name in list(group.commands)}
        assert set(commands) >= set(registry)
        assert set(group.commands) == set(commands)  # no command registered besides the listed ones
        for name in registry:
            stated = group.commands.placeholder(name)
            for limit in range(20, 130):
                assert stated.get_short_help_str(limit) == commands[name].get_short_help_str(limit), (name, limit)


def test_the_laplacian_names_load_no_numerical_module():
    """cli/options.py, service/storage/models.py and service/laplacian.py share service/laplacian_names.py, which
    must stay light (the CLI's server-only commands import it)."""
    probe = "import sys, service.laplacian_names\nprint('numpy' in sys.modules, 'scipy' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.split() == ["False", "False"], done.stderr
    from service.laplacian import LAPLACIANS
    from service.laplacian_names import LAPLACIANS as NAMES

    assert LAPLACIANS is NAMES == ("cotan", "robust")
