"""A progress bar with ETA on stderr: redrawn in place on a terminal, a line every few
seconds in a log."""
from __future__ import annotations

import sys
import time


def _clock(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    def __init__(self, total: int, label: str = "", stream=None, width: int = 28, every: float = 5.0):
        self.total = max(total, 0)
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.every = every
        self.done = 0
        self.start = time.monotonic()
        self._last = 0.0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def line(self, note: str = "") -> str:
        elapsed = time.monotonic() - self.start
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        eta = elapsed / self.done * (self.total - self.done) if self.done else float("nan")
        eta_s = _clock(eta) if self.done else "?"
        bar = "#" * fill + "-" * (self.width - fill)
        text = f"{self.label} [{bar}] {self.done}/{self.total} {frac:4.0%} {_clock(elapsed)} elapsed, ETA {eta_s}"
        return text + (f" | {note}" if note else "")

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.line(note) + "\x1b[K")
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        elif now - self._last >= self.every or self.done >= self.total:
            self._last = now
            self.stream.write(self.line(note) + "\n")
            self.stream.flush()
