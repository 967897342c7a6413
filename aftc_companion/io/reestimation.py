"""A log's attitude re-estimated from its IMU, faulted or not: ``aftc replay --inject`` on an IMU channel.

(One idea, one module: PX4's EKF2 replay re-runs the estimator on logged sensors; this re-runs
the px4 profile's estimator, :mod:`aftc_companion.core.estimator`, on a log's sensor_combined
after faulting it, so that an IMU fault reaches the attitude as it would in flight: smoothly,
through the estimator.)

What a re-estimated log holds in place of the logged ATTITUDE and HIGHRES_IMU:

- HIGHRES_IMU at every IMU sample: the faulted gyro and accelerometer (``time_usec`` the
  sample time, as before);
- ATTITUDE at every IMU sample, as EKF2 publishes vehicle_attitude (PX4's logging profile
  keeps only 20 Hz of it): the estimator's attitude after that sample, stamped 0.3 ms after it
  (the px4 profile's publication delay), its rates the faulted gyro plus the estimator's bias
  correction (vehicle_angular_velocity).

The estimator starts at the replay's first IMU sample from the logged attitude there and
minus EKF2's logged gyro bias (estimator_sensor_bias; 0 where the log has none), removes EKF2's
logged accelerometer bias from the accelerometer, and learns the gyro bias from there on as
PX4's attitude_estimator_q does. Its velocity aiding (the motion acceleration it removes from
the accelerometer before taking it as the tilt reference) is EKF2's own: the logged, unfaulted
specific force rotated by the logged attitude (interpolated to the sample), plus gravity, as
EKF2 knows it from the GNSS velocity it fuses; its heading reference is the logged yaw. So in a
healthy replay the estimate stays on EKF2's, and a fault moves it as a fault of the simulated
IMU moves the simulated vehicle's estimate: a gyro bias b by up to b / ATT_W_ACC until the bias
estimate takes it, an accelerometer bias b by atan(b / g). The faults act on the logged IMU as :mod:`sitl_shim.kernel`'s fault chain on the
simulated one: a bias, a gain, a held value, a one-sample impulse, a bias growing from the
onset, and for ``noise`` the channel's own white noise (its robust sample-to-sample spread over
the stretch, divided by sqrt 2) times GAIN - 1 times a seeded normal draw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import FaultSpec
from aftc_companion.io.mavlink_codec import mavlink

__all__ = ["ImuSeries", "Reestimation", "fault_imu", "reestimate_log", "logged_imu_message", "interpolate_quaternions", "NOISE_SEED", "MAX_SPAN_S"]

#: Seed of the ``noise`` faults' draws (one replay, one result).
NOISE_SEED = 0
_PUBLICATION_DELAY_S = 0.0003  # the px4 profile's: vehicle_attitude 0.3 ms after its IMU sample
_MAD_TO_SD = 1.4826
#: Longest spacing of two logged IMU samples taken as dropped samples in between (s), not a gap.
MAX_SPAN_S = 0.1
_G = 9.80665  # PX4's CONSTANTS_ONE_G
_AXES = "xyz"


@dataclass
class ImuSeries:
    """A log's IMU (sensor_combined or HIGHRES_IMU) with what its estimator needs at each sample.

    Rows are IMU samples in time order: ``t_s`` (the log's clock), ``dt_s`` (the sample's own
    integration period), ``gyro`` (rad/s) and ``accel`` (m/s^2), FRD; ``q`` the logged attitude
    at the sample (w, x, y, z; interpolated between the logged ones, held beyond them);
    ``gyro_bias`` and ``accel_bias`` EKF2's logged biases at or before it (0 where none).
    """

    t_s: np.ndarray
    dt_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    q: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    has_bias: bool = False  # estimator_sensor_bias was logged

    @property
    def heading_rad(self) -> np.ndarray:
        """The logged yaw at each sample (the estimator's heading reference)."""
        w, x, y, z = self.q.T
        return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    @classmethod
    def build(cls, t_s, gyro, accel, att_t_s, att_q, dt_s=None, gyro_bias=None, accel_bias=None) -> ImuSeries:
        """A series from IMU samples and the logged attitude (quaternion rows at ``att_t_s``), interpolated to the samples.

        ``dt_s`` defaults to the samples' spacing (the first: the median spacing).
        """
        t_s = np.asarray(t_s, dtype=np.float64)
        n = t_s.size
        if dt_s is None:
            d = np.diff(t_s)
            dt_s = np.concatenate(([float(np.median(d)) if d.size else 0.0], d))
        zeros = np.zeros((n, 3))
        return cls(
            t_s=t_s,
            dt_s=np.asarray(dt_s, dtype=np.float64),
            gyro=np.asarray(gyro, dtype=np.float64).reshape(n, 3),
            accel=np.asarray(accel, dtype=np.float64).reshape(n, 3),
            q=interpolate_quaternions(np.asarray(att_t_s, dtype=np.float64), np.asarray(att_q, dtype=np.float64), t_s),
            gyro_bias=zeros if gyro_bias is None else np.asarray(gyro_bias, dtype=np.float64).reshape(n, 3),
            accel_bias=zeros if accel_bias is None else np.asarray(accel_bias, dtype=np.float64).reshape(n, 3),
            has_bias=gyro_bias is not None,
        )


def interpolate_quaternions(t_s: np.ndarray, q: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """Unit quaternions ``q`` (rows at ``t_s``, increasing) at ``at_s``: normalised linear interpolation on the shorter arc, held beyond the ends.

    Rows that are not finite or zero are left out first.
    """
    good = np.isfinite(q).all(axis=1) & (np.abs(q).sum(axis=1) > 0)
    t_s, q = t_s[good], q[good]
    if t_s.size == 0:
        return np.tile([1.0, 0.0, 0.0, 0.0], (len(at_s), 1))
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q = q * np.where(np.cumprod(np.concatenate(([1.0], np.sign(np.sum(q[1:] * q[:-1], axis=1) + 1e-300)))) < 0, -1.0, 1.0)[:, None]
    hi = np.clip(np.searchsorted(t_s, at_s, side="right"), 1, max(t_s.size - 1, 1))
    lo = hi - 1
    if t_s.size == 1:
        return np.tile(q[0], (len(at_s), 1))
    span = t_s[hi] - t_s[lo]
    w = np.clip(np.where(span > 0, (at_s - t_s[lo]) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)[:, None]
    out = (1.0 - w) * q[lo] + w * q[hi]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Each row of ``v`` (body) rotated by the unit quaternion row of ``q`` (body to NED)."""
    w, x, y, z = q.T
    r = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)
    return np.einsum("nij,nj->ni", r, v)


def fault_imu(t_s: np.ndarray, gyro: np.ndarray, accel: np.ndarray, faults: Sequence[FaultSpec], seed: int = NOISE_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Copies of ``gyro`` and ``accel`` (rows at ``t_s``) with the IMU faults applied, in onset order (IMU 0's: a log has one).

    Raises ValueError for a fault of another IMU than 0 or of the attitude output.
    """
    g, a = np.array(gyro, dtype=np.float64), np.array(accel, dtype=np.float64)
    rng = np.random.default_rng(seed)
    for f in sorted(faults, key=lambda f: f.t_s):
        if not f.on_imu:
            raise ValueError(f"{f.text()}: not an IMU fault")
        if f.imu != 0:
            raise ValueError(f"{f.text()}: a log holds one IMU (imu0), not imu{f.imu}")
        series = g if f.sensor.startswith("gyro") else a
        col = _AXES.index(f.sensor[-1])
        on = t_s + 1e-9 >= f.t_s
        if not on.any():
            continue
        first = int(np.argmax(on))
        y = series[:, col]
        if f.kind is FaultKind.HARD_OVER:
            y[on] += f.value
        elif f.kind is FaultKind.SLOW_VARYING:
            y[on] *= f.value
        elif f.kind is FaultKind.STUCK:
            y[on] = y[first] if f.value is None else f.value
        elif f.kind is FaultKind.OUTLIER:
            y[first] += f.value
        elif f.kind is FaultKind.DRIFT:
            y[on] += f.value * (t_s[on] - f.t_s)
        elif f.kind is FaultKind.NOISE:
            d = np.diff(y)
            sd = _MAD_TO_SD * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2.0) if d.size else 0.0
            y[on] += (f.value - 1.0) * sd * rng.standard_normal(int(on.sum()))
        else:  # pragma: no cover - FaultSpec refuses other kinds on an IMU
            raise ValueError(f"{f.text()}: no such IMU fault")
    return g, a


def logged_imu_message(t_us: int, accel, gyro) -> mavlink.MAVLink_highres_imu_message:
    """HIGHRES_IMU of a logged IMU sample: accelerometer and gyro (their fields_updated bits), the rest 0."""
    return mavlink.MAVLink_highres_imu_message(t_us, float(accel[0]), float(accel[1]), float(accel[2]), float(gyro[0]), float(gyro[1]), float(gyro[2]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0)


@dataclass
class Reestimation:
    """What a re-estimation did: the stretch, and the re-estimated attitude against the logged one where the log has it."""

    t_from_s: float
    samples: int  # IMU samples re-estimated (each one an ATTITUDE now)
    compared: int  # logged attitude samples it was compared with
    deviation_deg: dict[str, dict[str, float]] = field(default_factory=dict)  # per angle: rms, p99, max of re-estimated - logged
    logged_wander_deg: dict[str, float | None] = field(default_factory=dict)  # per angle: the logged angle's sd about its 1 s running mean (None: too short)
    has_bias: bool = False

    def to_json(self) -> dict:
        return {
            "t_from_s": self.t_from_s,
            "samples": self.samples,
            "compared": self.compared,
            "deviation_deg": self.deviation_deg,
            "logged_wander_deg": self.logged_wander_deg,
            "logged_bias": self.has_bias,
        }


def reestimate_log(log, faults: Sequence[FaultSpec], t_from: float = 0.0, t_to: float = math.inf, seed: int = NOISE_SEED) -> Reestimation:
    """Fault ``log``'s IMU with ``faults`` and re-estimate its attitude from it, in place (see the module docstring).

    ``log`` is a :class:`~aftc_companion.io.flightlog.FlightLog` with an ``imu_series``; its
    ATTITUDE and HIGHRES_IMU become the re-estimated ones from ``t_from`` on (none before),
    ``attitude_rate_hz`` the IMU's rate, ``reestimated`` True. Raises ValueError (one line)
    for a log without an IMU series or with too few IMU samples in the stretch.
    """
    from aftc_companion.core.estimator import reestimate

    s: ImuSeries | None = log.imu_series
    if s is None:
        raise ValueError(f"{log.path}: no IMU series (sensor_combined, HIGHRES_IMU or SCALED_IMU) to re-estimate from")
    keep = (s.t_s >= t_from) & (s.t_s <= t_to)
    if keep.sum() < 2:
        raise ValueError(f"{log.path}: fewer than two IMU samples between {t_from:g} s and {t_to:g} s")
    t = s.t_s[keep]
    gyro, accel = fault_imu(t, s.gyro[keep], s.accel[keep], faults, seed)
    # a sample's period: its spacing from the one before, which spans a sample the logger dropped
    # (the estimator on board had it: the next one's rate stands for both, as the daemon's
    # witness assumes); beyond MAX_SPAN_S a gap, over which only the sample's own period counts
    dt = np.concatenate(([0.0], np.diff(t)))  # the start: the logged attitude of this sample
    gap = dt > MAX_SPAN_S
    dt[gap] = s.dt_s[keep][gap]
    q, accel_bias = s.q[keep], s.accel_bias[keep]
    motion = _rotate(q, s.accel[keep] - accel_bias) + np.array([0.0, 0.0, _G])  # EKF2's motion acceleration (module docstring)
    euler, bias = reestimate(dt, gyro, accel - accel_bias, motion, s.heading_rad[keep], q[0], -s.gyro_bias[keep][0])

    logged_att = [(tt, m) for tt, m in log.messages if m.get_type() == "ATTITUDE" and t[0] <= tt <= t[-1] + 0.01]
    rest = [(tt, m) for tt, m in log.messages if m.get_type() not in ("ATTITUDE", "HIGHRES_IMU")]
    rates = gyro + bias
    new = []
    for k in range(t.size):
        t_us = int(round(t[k] * 1e6))
        new.append((t[k], logged_imu_message(t_us, accel[k], gyro[k])))
        pub_us = t_us + int(_PUBLICATION_DELAY_S * 1e6)
        new.append((pub_us * 1e-6, mavlink.MAVLink_attitude_message(pub_us // 1000, float(euler[k, 0]), float(euler[k, 1]), float(euler[k, 2]), float(rates[k, 0]), float(rates[k, 1]), float(rates[k, 2]))))
    log.messages = sorted(rest + new, key=lambda e: e[0])  # stable: an IMU sample before its attitude
    log.attitude_rate_hz = float(1.0 / np.median(np.diff(t))) if t.size > 1 else 0.0
    log.reestimated = True
    return _compare(t, euler, logged_att, t_from, s)


def _compare(t: np.ndarray, euler: np.ndarray, logged_att: list, t_from: float, s: ImuSeries) -> Reestimation:
    """The re-estimated attitude against the logged one at the logged attitude's times (the newest IMU sample at or before each)."""
    out = Reestimation(t_from_s=float(t[0]), samples=int(t.size), compared=len(logged_att), has_bias=s.has_bias)
    if not logged_att:
        return out
    ta = np.array([tt for tt, _ in logged_att])
    logged = np.array([(m.roll, m.pitch, m.yaw) for _, m in logged_att])
    idx = np.clip(np.searchsorted(t, ta - _PUBLICATION_DELAY_S + 1e-7, side="right") - 1, 0, t.size - 1)
    window = max(1, int(round(1.0 / float(np.median(np.diff(ta)))))) if ta.size > 1 else 1  # 1 s of logged attitudes
    for i, name in enumerate(("roll", "pitch", "yaw")):
        d = np.degrees(np.angle(np.exp(1j * (euler[idx, i] - logged[:, i]))))
        out.deviation_deg[name] = {"rms": float(np.sqrt(np.mean(d * d))), "p99": float(np.percentile(np.abs(d), 99)), "max": float(np.max(np.abs(d)))}
        y = np.degrees(np.unwrap(logged[:, i]))
        mean = np.convolve(y, np.ones(window) / window, mode="same")
        out.logged_wander_deg[name] = float(np.std((y - mean)[window:-window])) if ta.size > 2 * window + 1 else None  # a stretch under 2 s: none
    return out
