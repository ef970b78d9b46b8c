"""A small progress display for long runs, on stderr.

On a terminal it redraws one line; elsewhere (CI logs, pipes) it prints a line every
tenth of the work, so logs stay short. Each line gives the time left, extrapolated from the
rate so far (the work's rate changes as the load does, so it is an estimate).
"""

from __future__ import annotations

import sys
import time


class Progress:
    """Progress of one task measured in units of ``total`` (e.g. simulated seconds).

    Args:
        label: Shown at the start of the line.
        total: Amount of work.
        unit: Unit of ``total`` for display.
        stream: Where to write; stderr by default. ``None`` disables the display.
    """

    def __init__(self, label: str, total: float, unit: str = "s", stream=sys.stderr):
        self.label, self.total, self.unit, self.stream = label, max(total, 1e-12), unit, stream
        self.start = time.perf_counter()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self._last_draw = 0.0
        self._last_decile = -1

    def left(self, frac: float, now: float) -> str:
        """``, about T left`` from the rate so far; empty before there is a rate."""
        if not 0.0 < frac < 1.0:
            return ""
        seconds = (now - self.start) * (1.0 - frac) / frac
        text = f"{seconds:.0f} s" if seconds < 120 else (
            f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h")
        return f", about {text} left"

    def update(self, done: float, note: str = "") -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        frac = min(max(done / self.total, 0.0), 1.0)
        if self.tty:
            if now - self._last_draw < 0.2 and frac < 1.0:
                return
            bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
            self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%  "
                              f"{done:.3g}/{self.total:.3g} {self.unit}  "
                              f"{now - self.start:6.1f} s{self.left(frac, now)} {note}\x1b[K")
            self.stream.flush()
            self._last_draw = now
        else:
            decile = int(10 * frac)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(f"{self.label}: {100 * frac:3.0f}%  {done:.3g}/{self.total:.3g} "
                                  f"{self.unit}  {now - self.start:.1f} s{self.left(frac, now)} "
                                  f"{note}\n")
                self.stream.flush()

    def close(self, note: str = "") -> float:
        """Finish the line; return the elapsed wall time [s]."""
        elapsed = time.perf_counter() - self.start
        if self.stream is not None:
            if self.tty:
                self.stream.write("\r\x1b[K")
            self.stream.write(f"{self.label}: done in {elapsed:.1f} s {note}\n")
            self.stream.flush()
        return elapsed
