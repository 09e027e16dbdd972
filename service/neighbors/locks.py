"""The host-wide lock of a shared file: an exclusive ``flock`` on ``<file>.lock`` (builds, appends, projections)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path


def exclusive(path: Path) -> int:
    """Take the lock of ``path`` (blocking); returns the descriptor :func:`release` lets go of."""
    fd = os.open(str(path) + ".lock", os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def release(fd: int) -> None:
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
