"""The die's path as the snapshots carry it: an (N, 3) array grown one iteration at a time."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class Trail:
    """The runner's trajectory (a list of 3-vectors) as an (N, 3) array, grown incrementally.

    Rows are written once, so the views handed to snapshots never change; a new trial or a
    larger buffer gets a new array (old views stay valid).
    """

    def __init__(self) -> None:
        self._buf = np.zeros((256, 3))
        self._n = 0
        self._trial: int | None = None

    def update(self, points: list, trial_id: int) -> NDArray[np.float64]:
        n = len(points)
        if trial_id != self._trial or n < self._n:
            self._buf, self._n, self._trial = np.zeros((max(256, 2 * n), 3)), 0, trial_id
        if n > len(self._buf):
            grown = np.zeros((2 * n, 3))
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        if n > self._n:
            self._buf[self._n : n] = np.asarray(points[self._n : n], float).reshape(-1, 3)
            self._n = n
        view = self._buf[:n]
        view.flags.writeable = False
        return view
