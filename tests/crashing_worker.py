"""The Celery app of ``workers.celery_app`` with a poison-mesh trigger, for fault tests only.

``celery -A tests.crashing_worker worker ...`` with ``SCALESCOPE_TEST_CRASH_MESH=<glob>``: a mesh job whose mesh
name matches the glob SIGKILLs its own pool process after its claim (the delivery is counted), before computing,
like an out-of-memory kill or a segfault in a native library. Without the variable it is the plain app. The
production code has no such hook: this module wraps ``workers.jobs.mesh.compute_work`` in the worker process only.
"""

from __future__ import annotations

import fnmatch
import os
import signal

from workers.celery_app import app  # noqa: F401  (what `celery -A` looks for)
from workers.jobs import mesh

_compute_work = mesh.compute_work


def _crashing_compute_work(work):
    pattern = os.environ.get("SCALESCOPE_TEST_CRASH_MESH")
    if pattern and fnmatch.fnmatchcase(work.name or "", pattern):
        os.kill(os.getpid(), signal.SIGKILL)
    return _compute_work(work)


mesh.compute_work = _crashing_compute_work  # compute_mesh_job looks the name up in its module at call time
