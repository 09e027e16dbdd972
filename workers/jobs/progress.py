"""An analysis' progress: written to its row (the single source of truth) and told to this process' listeners."""

from __future__ import annotations

import time
from collections.abc import Callable

from service.config import Settings
from service.storage import repository as repo
from service.storage.db import session_scope

# ``listener(stage or None, overall fraction 0-1 or None)`` called after each progress write of an analysis run
# in this process (the database stays the source of truth; a terminal bar listens here instead of polling it).
PROGRESS_LISTENERS: list[Callable[[str | None, float | None], None]] = []


class ProgressWriter:
    """``progress(stage, fraction)`` callback writing the analysis row in its own short transaction.

    ``span``: the part of the overall progress this writer reports (its fraction 0-1 is mapped into it). Writes
    are throttled (at most ~4 per second) except when the stage changes.
    """

    def __init__(self, settings: Settings, analysis_id: int, span: tuple[float, float] = (0.0, 1.0)):
        self.settings, self.analysis_id, self.span = settings, analysis_id, span
        self._last = (None, 0.0)

    def __call__(self, stage: str | float | None = None, fraction: float | None = None, *_args, **_kwargs) -> None:
        if isinstance(stage, (int, float)) and fraction is None:  # progress(fraction) form
            stage, fraction = None, float(stage)
        low, high = self.span
        overall = None if fraction is None else low + (high - low) * min(1.0, max(0.0, float(fraction)))
        now = time.monotonic()
        if stage == self._last[0] and now - self._last[1] < 0.25:
            return
        self._last = (stage, now)
        with session_scope(self.settings) as session:
            repo.set_analysis_progress(session, self.analysis_id, stage=stage, progress=overall)
        for listener in PROGRESS_LISTENERS:  # this process's terminal (workers.dispatch, the local path)
            listener(stage, overall)
