"""glibc heap calls of the neighbour index's batch threads (no-ops where libc.so.6 is not there)."""

from __future__ import annotations

import ctypes
import sys


def _libc():
    try:
        return ctypes.CDLL("libc.so.6") if sys.platform.startswith("linux") else None
    except OSError:
        return None


_LIBC = _libc()


def share_main_heap() -> None:
    """Threads created from now on allocate from glibc's main heap (``M_ARENA_MAX`` = 1) instead of an arena of
    their own: a batch thread's arena kept ~40 MB per API process after each batch (in-process at 1M x 64, 100
    queries), which :func:`trim_heap` did not give back; with the main heap the process ends where a batch on one
    thread ends, at the same speed (alternated runs, within noise)."""
    if _LIBC is not None:
        _LIBC.mallopt(-8, 1)  # M_ARENA_MAX (malloc.h)


def trim_heap() -> None:
    """Give freed heap pages back to the system. A batch's or a full pass's temporaries (tens of MB) would
    otherwise stay in glibc's heap and count as this process's memory (PSS) for as long as it lives."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
