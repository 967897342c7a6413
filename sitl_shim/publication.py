"""When the px4 sensing profile publishes a sample: nominal times, jitter, drops and gaps, seeded.

Sample n has the nominal time t_n = n / rate_hz. It is published at the first firmware step
at or after t_n (so a rate that does not divide the 1 kHz step rate gives periods of the two
neighbouring whole steps, e.g. 4 and 5 ms at 225 Hz, averaging the nominal period), moved by
its jitter, unless it is dropped or falls in a gap:

- jitter: j_n of standard deviation ``jitter_std_s``, clipped to 0.45 periods, moves the
  sample by round(j_n / dt) whole steps (a jitter below half a step does not show on the
  1 kHz grid, as on an IMU sampled at 1 kHz; the order of the samples is kept and a sample
  never shares a step with another);
- a drop: each sample independently with ``drop_probability``;
- a gap: each sample starts one with probability ``gap_rate_hz / rate_hz``; no sample whose
  nominal time lies within ``gap_duration_s`` from it is published.

:class:`Px4SensingParams` documents the defaults, measured on the real logs: jitter, drops
and gaps off, as on the real board. The draws come from their own seeded stream in chunks of
:data:`CHUNK_SAMPLES` samples, three per sample whatever the settings, so that the same seed
gives the same schedule to a stepwise vehicle (asking a block at a time) and to a whole
scenario (asking for every step at once).
"""

from __future__ import annotations

import math

import numpy as np

from sitl_shim.params import Px4SensingParams

__all__ = ["PublicationSchedule", "CHUNK_SAMPLES"]

CHUNK_SAMPLES = 1024
_EPS_STEPS = 1e-9  # a nominal time on a step boundary lands on that step


class PublicationSchedule:
    """The steps that publish a sample, generated lazily from a seeded stream.

    Parameters
    ----------
    rate_hz : nominal sample rate (Hz).
    dt_s : firmware step (s).
    timing : jitter, drop and gap settings.
    rng : the schedule's own random stream.
    """

    def __init__(self, rate_hz: float, dt_s: float, timing: Px4SensingParams, rng: np.random.Generator) -> None:
        if not (rate_hz > 0 and dt_s > 0 and rate_hz * dt_s <= 1.0 + 1e-12):
            raise ValueError(f"the sample rate must be positive and at most the step rate, got {rate_hz} Hz at a {dt_s} s step")
        self.rate_hz = float(rate_hz)
        self.dt_s = float(dt_s)
        self._steps_per_sample = 1.0 / (self.rate_hz * self.dt_s)
        self._jitter_steps = timing.jitter_std_s / self.dt_s
        self._jitter_clip_steps = 0.45 * self._steps_per_sample
        self._drop = timing.drop_probability
        self._gap_start = min(1.0, timing.gap_rate_hz / self.rate_hz)
        self._gap_samples = timing.gap_duration_s * self.rate_hz
        self._rng = rng
        self._next_sample = 0
        self._last_step = -1  # step of the last sample generated, published or not
        self._gap_until = -math.inf  # in samples: a gap suppresses nominal indices below this
        self._pending = np.empty(0, dtype=np.int64)  # published steps generated, not yet asked for

    def _generate(self) -> None:
        n0 = self._next_sample
        n = np.arange(n0, n0 + CHUNK_SAMPLES, dtype=np.float64)
        z = self._rng.standard_normal(CHUNK_SAMPLES)
        u_drop = self._rng.random(CHUNK_SAMPLES)
        u_gap = self._rng.random(CHUNK_SAMPLES)
        jitter = np.clip(z * self._jitter_steps, -self._jitter_clip_steps, self._jitter_clip_steps)
        steps = np.maximum(np.ceil(n * self._steps_per_sample - _EPS_STEPS) + np.rint(jitter), 0).astype(np.int64)
        # strictly increasing: k_i >= k_{i-1} + 1, i.e. k_i - i never decreases
        idx = np.arange(CHUNK_SAMPLES, dtype=np.int64)
        steps = np.maximum.accumulate(np.concatenate(([self._last_step + 1], steps - idx)))[1:] + idx
        ends = np.where(u_gap < self._gap_start, n + self._gap_samples, -math.inf)
        ends[0] = max(ends[0], self._gap_until)
        cover = np.maximum.accumulate(ends)
        keep = (u_drop >= self._drop) & (n >= cover)
        self._gap_until = float(cover[-1])
        self._last_step = int(steps[-1])
        self._next_sample = n0 + CHUNK_SAMPLES
        self._pending = np.concatenate((self._pending, steps[keep]))

    def flags(self, k0: int, k1: int) -> np.ndarray:
        """uint8 flags of steps ``k0`` to ``k1 - 1`` (1: publishes); call with consecutive ranges."""
        while self._last_step < k1:
            self._generate()
        out = np.zeros(k1 - k0, dtype=np.uint8)
        mine = self._pending[(self._pending >= k0) & (self._pending < k1)]
        out[mine - k0] = 1
        self._pending = self._pending[self._pending >= k1]
        return out
