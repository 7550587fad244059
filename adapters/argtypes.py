"""Argument types shared by the command lines (the daemon's and the fake robots')."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def number_in(text: str, low: float, high: float, *, low_open: bool, high_open: bool, what: str) -> float:
    """``text`` as a finite number within the bounds, or an ``ArgumentTypeError`` saying ``what``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    above = value > low if low_open else value >= low
    below = value < high if high_open else value <= high
    if not (math.isfinite(value) and above and below):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive(text: str) -> float:
    return number_in(text, 0.0, math.inf, low_open=True, high_open=True, what="a positive number")


def non_negative(text: str) -> float:
    return number_in(text, 0.0, math.inf, low_open=False, high_open=True, what="a number >= 0")


def fraction(text: str) -> float:
    return number_in(text, 0.0, 1.0, low_open=False, high_open=True, what="a number in [0, 1)")


def lat_lon_alt(what: str) -> Callable[[str], tuple[float, float, float]]:
    """A parser of ``LAT,LON,ALT`` (degrees, metres) whose errors name ``what`` (home, origin)."""

    def parse(text: str) -> tuple[float, float, float]:
        try:
            lat, lon, alt = (float(p) for p in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{what} {text!r}: expected LAT,LON,ALT in degrees and metres"
            ) from None
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise argparse.ArgumentTypeError(f"{what} {text!r}: latitude or longitude out of range")
        return lat, lon, alt

    return parse
