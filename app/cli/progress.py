"""A small text progress bar on stderr (no dependency); plain lines when not a terminal."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """``update(n)`` after each finished piece of work; ``close()`` at the end."""

    def __init__(self, total: int, label: str = "", *, stream: TextIO | None = None, width: int = 30,
                 unit: str = "points") -> None:
        self.total, self.label, self.width, self.unit = max(int(total), 1), label, width, unit
        self.stream = stream or sys.stderr
        self.done = 0
        self.t0 = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_tenth = -1
        self._last_draw = 0.0

    def update(self, n: int, *, skipped: bool = False) -> None:
        """Count ``n`` more points done (``skipped``: restored from a checkpoint, not timed)."""
        self.done += n
        if skipped:
            self.t0 = time.perf_counter()
            self._base = self.done
        self._draw()

    def _draw(self, final: bool = False) -> None:
        frac = min(self.done / self.total, 1.0)
        elapsed = time.perf_counter() - self.t0
        fresh = self.done - getattr(self, "_base", 0)
        rate = fresh / elapsed if elapsed > 0 and fresh > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        text = (f"{self.label} {self.done}/{self.total} {self.unit}, {rate:.{0 if rate >= 10 else 2}f} {self.unit}/s, "
                f"ETA {eta:.0f} s")
        if self._tty:
            now = time.perf_counter()
            if not final and now - self._last_draw < 0.1:
                return
            self._last_draw = now
            bar = "#" * int(frac * self.width)
            self.stream.write(f"\r[{bar:<{self.width}}] {text}" + ("\n" if final else ""))
            self.stream.flush()
        else:
            tenth = int(frac * 10)
            if tenth != self._last_tenth or final:
                self._last_tenth = tenth
                self.stream.write(text + "\n")
                self.stream.flush()

    def close(self) -> None:
        if self._tty or self._last_tenth != 10:
            self._draw(final=True)
