"""The machine's yardstick: a fixed reference workload that ``aftc bench`` times first.

Absolute times on a shared 2-core VM move 2-4 x between runs, and differ again on another
machine. So every ``aftc bench`` run first times a *reference step*, and states each figure
also as a multiple of it: figures from different days and machines then compare as ratios.

The unit is the **cal**: the median wall time of one reference step in this run (about
8.5 us on the project's 2-core VM, 8.3-8.6 us on 2026-12-22: a few of a sample's interpreted
operations). A time ``t`` is ``t / cal`` cal (``0.060 ms = 7.1 cal`` there); a share of one
core at a stream's rate is the CPU time it implies per sample, in cal (``15 % of a core at
1 kHz`` is 0.15 ms a sample, ``= 17.6 cal per sample`` there): how many reference steps'
worth of work each sample costs. A figure that halves on a machine twice as fast keeps its
ratio.

One reference step does, in interpreted Python, what the project's per-sample paths are made
of, and nothing of the project itself (so its figure stays comparable across commits):

- float arithmetic of a third-order observer update (a LESO in plain floats, ``math.sin`` and
  ``math.exp`` for the input and a gain), with branches;
- small objects: a ``__slots__`` record built per step, a tuple, a ``deque`` of the last 64
  records, a dict counting the step's branch, a short list comprehension over the window;
- small NumPy calls on a 64-element window (``sum``, ``dot``, ``abs().max()``, a slice
  assignment): their call overhead, not their arithmetic, as in the diagnoser.

The work is deterministic (no randomness, no clock, no allocation that depends on timing;
each repeat's checksum is checked equal); the repeats differ only by what the machine does.
``measure_calibration`` runs a short warm-up, then repeats of ``STEPS`` steps each (9 in a full
run, about 1 s on that VM; 3 with ``quick``, about 0.3 s), and reports the median step time and
the spread of the repeats (their interquartile range, beside the fastest and slowest). The
workload is frozen: changing it changes the unit, so a change must bump
``CALIBRATION_VERSION`` (in the JSON beside the figure). NumPy's and Python's versions are
recorded too, since either can move it.
"""

from __future__ import annotations

import math
import platform
import statistics
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["Calibration", "measure_calibration", "CALIBRATION_VERSION", "STEPS"]

CALIBRATION_VERSION = 1
STEPS = 12_000  # reference steps per repeat (about 0.1 s on the project's VM)
WARM_UP_STEPS = 3_000
WINDOW = 64  # the samples the step's small objects and NumPy calls see
FULL_REPEATS = 9
QUICK_REPEATS = 3


class _Record:
    __slots__ = ("t_s", "z1", "z2", "z3", "e")

    def __init__(self, t_s: float, z1: float, z2: float, z3: float, e: float) -> None:
        self.t_s, self.z1, self.z2, self.z3, self.e = t_s, z1, z2, z3, e


def _reference_run(steps: int) -> float:
    """``steps`` reference steps from the same start; returns a checksum (the work's result)."""
    dt_s, omega = 1e-3, 40.0
    beta1, beta2, beta3 = 3 * omega, 3 * omega**2, omega**3  # a LESO's gains (bandwidth omega)
    z1 = z2 = z3 = 0.0
    window: deque[_Record] = deque(maxlen=WINDOW)
    values = np.zeros(WINDOW)
    weights = np.linspace(0.0, 1.0, WINDOW)
    branches = {"small": 0, "large": 0}
    check = 0.0
    for k in range(steps):
        t_s = k * dt_s
        y = 0.17 * math.sin(2.0 * t_s) + 0.01 * math.sin(37.0 * t_s)
        e = z1 - y
        z1 += dt_s * (z2 - beta1 * e)
        z2 += dt_s * (z3 - beta2 * e + 0.5 * math.exp(-t_s))
        z3 += dt_s * (-beta3 * e)
        rec = _Record(t_s, z1, z2, z3, e)
        window.append(rec)
        branches["small" if abs(e) < 1e-3 else "large"] += 1
        values[k % WINDOW] = e
        recent = [r.e for r in window if r.t_s > t_s - 0.016]
        level = float(values.sum()) / WINDOW
        energy = float(np.dot(values, weights))
        peak = float(np.abs(values).max())
        check += level + 1e-3 * energy + 1e-6 * peak + len(recent) * 1e-9 + (z1, z2)[k & 1] * 1e-9
    return check + branches["small"] * 1e-12


@dataclass(frozen=True)
class Calibration:
    """One run's reference-step time (the cal) and its spread; figures in cal from it."""

    cal_s: float  # median wall time of one reference step
    min_s: float  # the fastest repeat's step time
    max_s: float  # the slowest repeat's
    iqr_s: float  # the repeats' interquartile range of the step time
    repeats: int
    steps: int
    total_s: float  # wall time of the whole measurement, warm-up included

    @property
    def spread_pct(self) -> float:
        """The repeats' interquartile range over their median, in percent (one repeat the machine
        interrupted moves the slowest, not this)."""
        return 100.0 * self.iqr_s / self.cal_s

    def ratio(self, seconds: float | None) -> float | None:
        """``seconds`` in cal (None stays None, NaN stays NaN)."""
        return None if seconds is None else seconds / self.cal_s

    def per_sample(self, share: float | None, rate_hz: float) -> float | None:
        """A share of one core (0..1) at ``rate_hz`` as cal of CPU per sample."""
        return None if share is None or not rate_hz else share / rate_hz / self.cal_s

    def text(self, seconds: float | None) -> str:
        """`` = 1.23 cal`` for a time (empty for None or NaN)."""
        r = self.ratio(seconds)
        return "" if r is None or not math.isfinite(r) else f" = {_number(r)} cal"

    def share_text(self, share: float | None, rate_hz: float) -> str:
        """`` = 3.0 cal per sample`` for a share of one core at ``rate_hz``."""
        r = self.per_sample(share, rate_hz)
        return "" if r is None or not math.isfinite(r) else f" = {_number(r)} cal per sample"

    def line(self) -> str:
        return (f"calibration: one reference step (interpreted floats, small objects, small NumPy calls) median {self.cal_s * 1e6:.1f} us "
                f"over {self.repeats} repeats of {self.steps} (interquartile spread {self.spread_pct:.1f} %, fastest {self.min_s * 1e6:.1f}, slowest {self.max_s * 1e6:.1f}); "
                f"1 cal = {self.cal_s * 1e6:.1f} us below")

    def as_dict(self) -> dict:
        return {
            "cal_us": self.cal_s * 1e6, "min_us": self.min_s * 1e6, "max_us": self.max_s * 1e6, "iqr_us": self.iqr_s * 1e6, "spread_pct": self.spread_pct,
            "repeats": self.repeats, "steps_per_repeat": self.steps, "total_s": self.total_s, "version": CALIBRATION_VERSION,
            "python": platform.python_version(), "numpy": np.__version__, "implementation": sys.implementation.name,
        }


def _number(r: float) -> str:
    """3 significant digits; thousands with separators."""
    return f"{r:,.0f}" if abs(r) >= 1000 else f"{r:.3g}"


def measure_calibration(quick: bool = False) -> Calibration:
    """Time the reference step: a warm-up repeat, then 9 repeats (3 with ``quick``) of ``STEPS`` steps."""
    repeats = QUICK_REPEATS if quick else FULL_REPEATS
    t_start = time.perf_counter()
    _reference_run(WARM_UP_STEPS)  # warm-up: the caches, NumPy's first calls
    expected = None
    per_step = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        check = _reference_run(STEPS)
        per_step.append((time.perf_counter() - t0) / STEPS)
        expected = check if expected is None else expected
        if check != expected:  # deterministic work: the same result every time
            raise RuntimeError(f"the calibration's reference workload is not deterministic ({check!r} != {expected!r})")
    q1, _, q3 = statistics.quantiles(per_step, n=4)
    return Calibration(statistics.median(per_step), min(per_step), max(per_step), q3 - q1, repeats, STEPS, time.perf_counter() - t_start)
