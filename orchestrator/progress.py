"""One progress bar for every long command (data generation, training, evaluation)."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

LOG_LINES = 10  # where stderr is a file or a pipe: a line at the start and per tenth


class ProgressBar:
    """A one-line bar on stderr: count, seconds per item, time left, and any figures
    the caller passes (`update(done, loss=0.12)`). Disabled, it prints nothing.

    On a terminal the line is redrawn in place; into a log file or a CI pipe, where every
    redraw would stay as text, it writes a whole line at each tenth of the work instead."""

    def __init__(self, total: int, label: str, unit: str = "step", enabled: bool = True,
                 stream: TextIO | None = None, width: int = 24) -> None:
        self.total, self.label, self.unit, self.width = total, label, unit, width
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.redraw = bool(isatty and isatty())
        self.logged = -1  # the last tenth of the work written as a line
        self.start = time.perf_counter()

    def update(self, done: int, **figures: Any) -> None:
        if not self.enabled:
            return
        if not self.redraw:
            tenth = min(LOG_LINES, done * LOG_LINES // max(1, self.total))
            if tenth <= self.logged:
                return
            self.logged = tenth
        elapsed = time.perf_counter() - self.start
        rate = elapsed / done if done else 0.0
        filled = int(self.width * done / max(1, self.total))
        shown = "".join(f" {k} {v:.3f}" if isinstance(v, float) else f" {k} {v}"
                        for k, v in figures.items())
        line = (f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] "
                f"{done}/{self.total}{shown}  {rate:.2f} s/{self.unit}  "
                f"{rate * (self.total - done) / 60:.1f} min left")
        self.stream.write(f"\r{line} " if self.redraw else f"{line}\n")
        self.stream.flush()

    def finish(self) -> None:
        if self.enabled and self.redraw:
            self.stream.write("\n")
            self.stream.flush()
