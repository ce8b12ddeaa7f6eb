"""Progress of long work on stderr, shown only when stderr is a terminal.

One bar for every long run (``softctl track``, hardware checks, design studies, the
examples that take tens of seconds): :class:`Progress`, a context manager that is also the
``progress(done, total)`` callback the run loop (:func:`softctl.loop.run_loop`) and the
design optimiser (:func:`design.optimiser.run_study`) call. On a terminal it draws rich's
progress bar (rich comes with typer), transient: it disappears when the work ends, so the
command's output stays as it was. When stderr is redirected (a file, a pipe, a CI log) it
draws nothing at all: no ``\\r`` frames in log files. Updates are throttled (at most
:attr:`Progress.min_interval` apart), so a 1 kHz loop can call it every step.

rich is imported only when a bar is drawn.
"""
from __future__ import annotations

import sys
import time


def stderr_is_terminal(stream=None) -> bool:
    """True when ``stream`` (default ``sys.stderr``) is a terminal."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except (ValueError, OSError):          # a closed stream
        return False


class Progress:
    """A progress bar on stderr for ``total`` units of work (steps, tasks, channels).

    Parameters
    ----------
    description : what is being done (``"tracking figure8"``)
    total : units of work in all (None: not known yet; every call may give it)
    unit : what the units are, shown after the count (``"steps"``)
    stream : where to draw (default ``sys.stderr``)
    enabled : draw at all; default: when ``stream`` is a terminal
    min_interval : s between two redraws

    Use ``with Progress(...) as bar: ... bar(done, total)``; outside a ``with`` block a call
    starts the bar and :meth:`close` ends it.
    """

    def __init__(self, description: str, total: float | None = None, unit: str = "", *, stream=None,
                 enabled: bool | None = None, min_interval: float = 0.1):
        self.description = description
        self.total = total
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = stderr_is_terminal(self.stream) if enabled is None else bool(enabled)
        self.min_interval = float(min_interval)
        self.done = 0
        self._bar = None
        self._task = None
        self._last = -1e300

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self) -> None:
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        # drawn only when enabled (a terminal, or asked for): rich must not second-guess it
        console = Console(file=self.stream, stderr=self.stream is sys.stderr, force_terminal=True)
        cols = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn()]
        if self.unit:
            cols.append(TextColumn(self.unit))
        cols += [TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn()]
        self._bar = RichProgress(*cols, console=console, transient=True, auto_refresh=False)
        self._bar.start()
        self._task = self._bar.add_task(self.description, total=self.total)

    def __call__(self, done: float, total: float | None = None) -> None:
        """``done`` units of ``total`` (None: the total given before) are finished."""
        self.done = done
        if total is not None:
            self.total = total
        if not self.enabled:
            return
        now = time.monotonic()
        final = self.total is not None and done >= self.total
        if now - self._last < self.min_interval and not final:
            return
        self._last = now
        if self._bar is None:
            self._start()
        self._bar.update(self._task, completed=done, total=self.total)
        self._bar.refresh()

    update = __call__

    def close(self) -> None:
        """End the bar (it disappears from the terminal)."""
        if self._bar is not None:
            try:
                self._bar.stop()
            finally:
                self._bar = None
