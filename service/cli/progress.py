"""Progress for ``brass render`` (tile by tile) and ``brass submit --wait``.

On a terminal: a rich progress bar on stderr (rich: already the common choice for
Python CLIs, and it redraws cleanly with messages printed above the bar). Elsewhere
(a pipe, a log file, CI): plain lines, one per change of state and per tenth done,
so a log shows how far a job got without a line per tile.
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


class Progress:
    """``update(fraction, status)`` as work goes on; ``note(text)`` for a message;
    ``close()`` at the end (also as a context manager). ``enabled=False``: silent."""

    def __init__(self, label: str, *, stream=None, enabled: bool = True):
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = enabled and self.stream.isatty()
        self.t0 = time.monotonic()
        self._last: tuple[str | None, int] | None = None
        self._bar = None
        if self.tty:
            self._start_bar()

    def _start_bar(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, TaskProgressColumn, TextColumn, TimeElapsedColumn
        from rich.progress import Progress as RichProgress

        self._bar = RichProgress(
            TextColumn("{task.description}"),
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            console=Console(file=self.stream),
        )
        self._task = self._bar.add_task(self.label, total=1.0, status="")
        self._bar.start()

    def update(self, fraction: float, status: str | None = None) -> None:
        if not self.enabled:
            return
        fraction = min(max(float(fraction), 0.0), 1.0)
        if self._bar is not None:
            self._bar.update(self._task, completed=fraction, status=status or "")
            return
        tenth = int(fraction * 10 + 1e-9)
        if self._last == (status, tenth):
            return
        self._last = (status, tenth)
        state = f" {status}" if status else ""
        elapsed = time.monotonic() - self.t0
        print(f"{self.label}:{state} {fraction * 100:.0f}% ({elapsed:.1f} s)", file=self.stream)

    def note(self, text: str) -> None:
        """A line above the bar (or a plain line): printed even when disabled."""
        if self._bar is not None:
            self._bar.console.print(text, markup=False, highlight=False)
        else:
            print(text, file=self.stream)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
