"""How fast the servo thread iterates: the speed cap and the loop rate it reaches."""

from __future__ import annotations

import time
from collections import deque


class Pace:
    """The speed cap (iterations per second, None = as fast as possible) and the measured rate."""

    def __init__(self, iterations_per_s: float | None, window: int = 30):
        self.iterations_per_s = iterations_per_s
        self.next_due = 0.0
        """time.monotonic() at which the next iteration is due."""
        self._times: deque[float] = deque(maxlen=window)

    def restart(self) -> None:
        """The next iteration is due now (after a Start or a new cap)."""
        self.next_due = time.monotonic()

    def ticked(self, now: float) -> None:
        """An iteration ran at ``now``: the next one is due one period later (or now, if late)."""
        self._times.append(now)
        period = 0.0 if self.iterations_per_s is None else 1.0 / self.iterations_per_s
        self.next_due = max(self.next_due + period, now) if period else now

    def clear(self) -> None:
        """A new trial: its rate is measured afresh."""
        self._times.clear()

    def rate(self) -> float:
        """Iterations per second over the last (up to ``window``) iterations of this trial."""
        t = self._times
        if len(t) < 2:
            return 0.0
        return (len(t) - 1) / max(t[-1] - t[0], 1e-9)
