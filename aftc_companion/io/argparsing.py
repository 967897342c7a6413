"""Command-line parsing shared by ``aftc simulate``, ``aftc sitl``, ``aftc run`` and ``aftc demo``.

One-line errors naming the argument, exit code 2; the ``DEG@T,...`` reference
and ``NM@T`` gust syntaxes.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


__all__ = ["EXIT_USAGE", "OneLineParser", "parse_reference", "parse_gust", "arg_type", "bounded"]

EXIT_USAGE = 2


class OneLineParser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line (``prog: error: argument --x: ...``), exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


#: The ``--fault`` / ``--inject`` help: the fault syntax of core.faults.parse_fault (docs/simulate.md).
FAULT_HELP = (
    "[SENSOR=]KIND:SIZE@T. SENSOR: pitch (the default), roll, yaw: the attitude output, SIZE in deg; "
    "[imuN.]gyro_x|gyro_y|gyro_z (deg/s) or [imuN.]accel_x|accel_y|accel_z (m/s^2) of IMU N (0 by default). "
    "KIND: hard_over, stuck (SIZE, or hold), slow_varying (SIZE a gain), outlier; on an IMU also noise "
    "(SIZE a gain on its white noise) and drift (SIZE per second); repeatable"
)


def parse_reference(text: str, max_t_s: float = 1e6) -> tuple[tuple[float, float], ...]:
    """``DEG@T,DEG@T...`` -> ((t_s, pitch_rad), ...), sorted; degrees within +-60."""
    from aftc_companion.core.faults import finite  # pydantic's import, only when parsing one

    steps = []
    for part in text.split(","):
        if "@" not in part:
            raise ValueError(f"expected DEG@T[,DEG@T...], got {part.strip()!r}")
        deg_s, t_s = part.split("@", 1)
        deg, t = finite(deg_s.strip(), "DEG"), finite(t_s.strip(), "T")
        if not -60.0 <= deg <= 60.0:
            raise ValueError(f"DEG must be within +-60, got {deg:g}")
        if not 0.0 <= t <= max_t_s:
            raise ValueError(f"T must be within [0, {max_t_s:g}] s, got {t:g}")
        steps.append((t, math.radians(deg)))
    if len({t for t, _ in steps}) != len(steps):
        raise ValueError("two reference steps at the same time")
    return tuple(sorted(steps))


def parse_gust(text: str, max_t_s: float = 1e6) -> tuple[float, float]:
    """``NM@T`` -> (t_s, moment_nm), within +-5 N m."""
    if "@" not in text:
        raise ValueError(f"expected NM@T, got {text!r}")
    nm_s, t_s = text.split("@", 1)
    from aftc_companion.core.faults import finite

    nm, t = finite(nm_s.strip(), "NM"), finite(t_s.strip(), "T")
    if not -5.0 <= nm <= 5.0:
        raise ValueError(f"NM must be within +-5 N m, got {nm:g}")
    if not 0.0 <= t <= max_t_s:
        raise ValueError(f"T must be within [0, {max_t_s:g}] s, got {t:g}")
    return (t, nm)


def arg_type(fn: Callable[[str], object], what: str):
    """An argparse ``type=`` whose ValueError becomes argparse's one-line message."""

    def parse(text: str):
        try:
            return fn(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = what
    return parse


def bounded(lo: float, hi: float, what: str, kind=float):
    """An argparse ``type=`` for a number (float or int) within [lo, hi]."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a {'whole ' if kind is int else ''}number, got {text!r}") from None
        if not (lo <= v <= hi) or (kind is float and not math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"{what} must be within [{lo:g}, {hi:g}], got {text}")
        return v

    parse.__name__ = what
    return parse
