"""argparse value types shared by the ``hvslab`` subcommands: one clear message per bad value."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def whole_number(at_least: int) -> Callable[[str], int]:
    """A parser for an integer >= ``at_least``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if v < at_least:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {at_least}")
        return v

    return parse


def finite_number(at_least: float = 0.0, strict: bool = False) -> Callable[[str], float]:
    """A parser for a finite float >= ``at_least`` (> when ``strict``)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v) or v < at_least or (strict and v == at_least):
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number {'>' if strict else '>='} {at_least:g}")
        return v

    return parse
