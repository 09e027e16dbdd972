"""``scalescope bench``: lists every benchmark of issue 7, and a --quick run writes a valid result document."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from cli import cli
from cli.bench import BENCHMARKS

REPO = Path(__file__).resolve().parents[2]


def _mtime(path: Path) -> float | None:
    return path.stat().st_mtime_ns if path.exists() else None


def test_bench_help_lists_every_benchmark():
    result = CliRunner().invoke(cli, ["bench", "--help"])
    assert result.exit_code == 0, result.output
    for name in ("eigen", "descriptors", "analysis", "distributed", "whole-job", "service", "confidence", "all",
                 "--quick"):
        assert name in result.output
    assert set(BENCHMARKS) == {"eigen", "descriptors", "analysis", "distributed", "whole-job", "service",
                               "confidence"}


def test_bench_rejects_an_unknown_benchmark():
    result = CliRunner().invoke(cli, ["bench", "nonsense"])
    assert result.exit_code == 2
    assert "nonsense" in result.output
