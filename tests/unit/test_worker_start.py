"""A worker process and the local pool start without the analysis stack: the jobs import the suite (SciPy's
stats) and the report (matplotlib) where an analysis runs, so every Celery worker process and every CLI
subprocess that imports the jobs does not pay for them (about a second each)."""

from __future__ import annotations

import subprocess
import sys

ANALYSIS_STACK = ("scipy.stats", "matplotlib", "service.report", "service.analysis.suite")


def test_importing_the_tasks_and_the_local_pool_loads_no_analysis_stack():
    probe = (f"import sys, workers.tasks, workers.local\n"
             f"print(sorted(m for m in {ANALYSIS_STACK!r} if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"
