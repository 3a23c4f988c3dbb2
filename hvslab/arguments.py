"""argparse value types shared by the ``hvslab`` subcommands: one clear message per bad value.

Every numeric type carries its valid range (``range_text``); the CLI's parser appends it to the
option's help, so ``--help`` states every bound that parsing enforces.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Bounded:
    """A number read from text: a whole number (``whole``) or a finite float, in [``low``,
    ``high``], ``low`` excluded when ``strict``. Refusals name the range; ``range_text`` is for --help."""

    low: float
    high: float
    whole: bool = False
    strict: bool = False

    @property
    def range_text(self) -> str:
        if self.whole:
            return f"{self.low}-{self.high}"
        return f"> {self.low:g} and <= {self.high:g}" if self.strict else f"{self.low:g} to {self.high:g}"

    def __call__(self, text: str) -> float:
        try:
            v = int(text) if self.whole else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a {'whole ' if self.whole else ''}number") from None
        finite = self.whole or math.isfinite(v)  # a huge int has no float
        if not (finite and self.low <= v <= self.high) or (self.strict and v == self.low):
            kind = "a whole number" if self.whole else "a finite number"
            raise argparse.ArgumentTypeError(f"{text[:40]!r} must be {kind} {self.range_text}")
        return v


def WholeNumber(low: int, high: int) -> Bounded:  # noqa: N802 - reads as the type it builds
    """A parser for an integer in [``low``, ``high``]."""
    return Bounded(low, high, whole=True)


def Number(low: float, high: float, strict: bool = False) -> Bounded:  # noqa: N802
    """A parser for a finite float in [``low``, ``high``] (``low`` excluded when ``strict``)."""
    return Bounded(low, high, strict=strict)


SEED = WholeNumber(0, 2**32 - 1)
"""Sensor-noise and sweep seeds."""
MAX_ITERATIONS = WholeNumber(1, 100_000)
"""An iteration cap: at 25 iterations a second, 100,000 is over an hour of stage time."""
NOISE = Number(0.0, 100.0)
"""Sensor noise scale (1 = data sheet): from about 1e5 up the image holds nothing but noise."""
DEFOCUS_GAIN = Number(0.0, 1000.0, strict=True)
"""m of eq. 15 in blur px per mm: above 1000 the blur of a 3 mm defocus needs gigabytes."""
WORKERS = WholeNumber(0, 256)
"""Dask worker processes (0 = serial)."""


class UsageError(Exception):
    """A bad argument or an impossible request: reported as one line, exit code 2."""
