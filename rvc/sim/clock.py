"""Clocks for the procedure loop (DESIGN.md: a step-driven sim clock keeps tests
deterministic and faster than real time; the console runs the same loop on the
wall clock).  Both satisfy :class:`rvc.interfaces.Clock`."""

from __future__ import annotations

import math
import time


class SimClock:
    """Deterministic clock that moves only when :meth:`advance` is called."""

    def __init__(self, start: float = 0.0):
        if not math.isfinite(start):
            raise ValueError(f"start must be finite, got {start!r}")
        self._t = float(start)

    def now(self) -> float:
        """Simulated seconds."""
        return self._t

    def advance(self, dt: float) -> float:
        """Move time forward by ``dt`` seconds (finite, >= 0); returns the new time."""
        if not math.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        self._t += float(dt)
        return self._t


class WallClock:
    """Seconds of ``time.monotonic()`` since this clock was created."""

    def __init__(self):
        self._start = time.monotonic()

    def now(self) -> float:
        """Wall seconds since creation."""
        return time.monotonic() - self._start
