"""``scalescope bench [eigen|descriptors|analysis|distributed|whole-job|service|all] [--quick]``.

Runs the benchmark scripts of the checkout's ``bench/`` folder as subprocesses, one BLAS thread each,
and writes their JSON to ``bench/results/`` (``bench/results/quick/`` with ``--quick``, so a smoke run never
overwrites the measured results). Benchmarks are never part of the tests.

:func:`machine_info` (cores, memory, CPU model, BLAS) is shared by the bench scripts, so every result file names
the machine it ran on.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import click

REPO = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO / "bench"

# name -> (script, full-run arguments, --quick arguments, JSON file the script writes, accepts --out)
BENCHMARKS: dict[str, tuple[str, list[str], list[str], str, bool]] = {
    "eigen": ("eigen.py", [], ["--meshes", "1", "--repeats", "1"], "eigen.json", False),
    "descriptors": ("descriptors.py", [], ["--quick"], "descriptors.json", True),
    "analysis": ("analysis.py", [], ["--sizes", "2000", "--repeats", "1"], "analysis.json", True),
    # the whole suite on real Celery workers (1 and 2 processes) at 2k/10k/20k shapes and the memory probe at 50k:
    # ~40 min on a quiet 2-core machine (bench/README.md)
    "distributed": ("analysis_scale.py", [], ["--sizes", "600", "--workers", "1", "2", "--memory-probe"],
                    "analysis_scale.json", True),
    "whole-job": ("whole_job.py", [], ["--quick"], "whole_job.json", True),
    "service": ("service_throughput.py", [], ["--quick"], "service_throughput.json", True),
    "confidence": ("confidence.py", [], ["--sizes", "600", "2000"], "confidence.json", True),
}


def machine_info() -> dict:
    """Cores, memory, CPU model (/proc/cpuinfo), BLAS (threadpoolctl) and versions of the machine running now."""
    import numpy as np  # noqa: F401  (loads the BLAS that threadpoolctl reports)
    import scipy
    from threadpoolctl import threadpool_info

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gib = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    blas = [{k: p.get(k) for k in ("internal_api", "version", "num_threads", "threading_layer", "architecture")}
            for p in threadpool_info() if p.get("user_api") == "blas"]
    return {
        "cpu_model": model, "cores": os.cpu_count(), "memory_GiB": mem_gib, "blas": blas,
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"), "platform": platform.platform(),
        "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
        "load_average_1m": round(os.getloadavg()[0], 2),  # others share the machine: say how busy it was
    }


def write_result(path: str | Path, document: dict) -> Path:
    """Write a benchmark document (with ``machine``) as indented JSON, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"machine": machine_info(), **document}, indent=2, default=float) + "\n")
    return path


def _run_one(name: str, quick: bool, results_dir: Path) -> tuple[int, float, Path]:
    script, full_args, quick_args, out_name, has_out = BENCHMARKS[name]
    path = BENCH_DIR / script
    if not path.is_file():
        raise click.ClickException(f"{path} not found: `scalescope bench` runs the scripts of a source checkout")
    out = results_dir / out_name
    args = [sys.executable, str(path), *(quick_args if quick else full_args)]
    if has_out:
        args += ["--out", str(out)]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    default_out = BENCH_DIR / "results" / out_name
    saved = None
    if not has_out and out != default_out and default_out.exists():  # eigen.py always writes results/eigen.json
        saved = default_out.read_bytes()
    started = time.perf_counter()
    try:
        code = subprocess.call(args, cwd=REPO, env=env)
    finally:
        if not has_out and out != default_out:
            if default_out.exists():
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(default_out), out)
            if saved is not None:
                default_out.write_bytes(saved)
    return code, time.perf_counter() - started, out


def register(group: click.Group) -> None:
    names = [*BENCHMARKS, "all"]

    @group.command("bench")
    @click.argument("benchmark", type=click.Choice(names), default="all")
    @click.option("--quick", is_flag=True, help="Tiny inputs (a smoke run); results go to bench/results/quick/.")
    @click.option("--results", "results_dir", type=click.Path(file_okay=False), default=None,
                  help="Folder for the JSON results (default bench/results, or bench/results/quick with --quick).")
    def bench(benchmark: str, quick: bool, results_dir: str | None) -> None:
        """Run one benchmark, or all of them in turn.

        \b
        eigen        eigen stage vs pyFM and LaPy (FAUST-5k + a 20k mesh)
        descriptors  18 descriptor sets from cached eigenpairs vs one solve per K
        analysis     analysis suite at 600 and evaluate() at 2k/10k/20k
        distributed  the whole analysis suite on 1 and 2 Celery worker processes (2k-20k shapes)
        whole-job    scalescope reproduce faust-5k vs a plain NumPy/SciPy script
        service      meshes/s through API + 2 workers; neighbours latency at 600 and 100,000 shapes
        """
        out_dir = Path(results_dir) if results_dir else BENCH_DIR / "results" / ("quick" if quick else "")
        todo = list(BENCHMARKS) if benchmark == "all" else [benchmark]
        failed = []
        for name in todo:
            click.echo(f"== bench {name}{' --quick' if quick else ''}", err=True)
            code, seconds, out = _run_one(name, quick, out_dir)
            click.echo(f"== bench {name}: exit {code} in {seconds:.0f} s -> {out}", err=True)
            if code:
                failed.append(name)
        if failed:
            raise click.ClickException(f"benchmark(s) failed: {', '.join(failed)}")
