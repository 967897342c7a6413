"""Compiled IMU selection of the px4 profile: PX4's DataValidator, its voter and the EKF2 selector's IMU check.

(One idea, one module: how a PX4 picks among its one to three IMUs, on flat arrays, called by
the px4 sensing step of :mod:`sitl_shim.kernel` on every published IMU sample.)

As PX4 v1.14 does it (``src/modules/sensors/data_validator``, ``voted_sensors_update.cpp``,
``src/modules/ekf2/EKF2Selector.cpp``; the facts and their sources are in docs/px4.md, "IMU
selection"):

- **DataValidator**, one per IMU and sensor (gyro, accelerometer): a put per IMU sample; the
  sample is *stale* once more than 100 axis values in a row repeated the previous sample's
  within 1e-6 (one run length over x, y, z, x, ...: all three axes must repeat, 34 samples);
  *timed out* when the newest put is more than 40 ms old; no data before the first put.
  Confidence 1, or 0 with the reason's flag (sticky while 0). (The error density of PX4's
  drivers has no counterpart here: the simulated IMU reports no driver errors, as PX4's own
  simulated IMUs do not.)
- **The voter** (``DataValidatorGroup::get_best``, v1.14): starts from the current best; a
  candidate takes over when the reference is below 0.9 and it is not, or its confidence is
  higher and its priority not lower, or its confidence is within 0.01 and its priority higher;
  never with confidence 0. A change away from a sensor with an error is a failover: its
  priority drops to 1 (``checkFailover``) and the vehicle reports ``Gyro #i fail: ...``.
- **Inconsistency** (``calcGyroInconsistency``): each IMU's sample minus the mean of all enabled
  IMUs, low-passed per axis as ``0.95 d + 0.05 (x - mean)``, its norm; zeroed on a change of
  selection.
- **EKF2 selector's IMU check** (``EKF2Selector::UpdateErrorScores``): per IMU, the accumulated
  error ``max(0, e + (inconsistency - EKF2_SEL_IMU_RAT) dt)`` with ``dt`` the time since the
  previous update clamped to 20 ms; above EKF2_SEL_IMU_ANG the gyro is faulty, the accelerometer
  likewise with EKF2_SEL_IMU_ACC and EKF2_SEL_IMU_VEL. With three IMUs the one with the largest
  error is named; with two a fault is known but not which IMU. The selector runs only in
  PX4's multi-EKF mode (SENS_IMU_MODE = 0, PX4's SITL); the vehicle here runs PX4's hardware
  default (SENS_IMU_MODE = 1: one estimator on the voted IMU), so the selector's verdict is
  measured, the anchor of what PX4 can tell, and changes nothing.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = [
    "V_TLAST",
    "V_EQ",
    "V_PREV",
    "V_PRIO",
    "V_FLAGS",
    "V_CONF",
    "N_V",
    "FLAG_NO_DATA",
    "FLAG_STALE",
    "FLAG_TIMEOUT",
    "validator_reset",
    "validator_put",
    "validator_confidence",
    "vote",
    "inconsistency",
    "accumulate_errors",
    "faulty_imu",
    "flag_names",
]

#: A validator's state: time of the newest put (s; NaN: none yet), the run of equal axis values,
#: the previous sample (3), the voter's priority, the error flags, the newest confidence.
V_TLAST, V_EQ, V_PREV, V_PRIO, V_FLAGS, V_CONF = 0, 1, 2, 5, 6, 7
N_V = 8

#: DataValidator's error flags (ERROR_FLAG_*).
FLAG_NO_DATA, FLAG_STALE, FLAG_TIMEOUT = 0x01, 0x02, 0x04

#: The voter's regular confidence (DataValidatorGroup's MIN_REGULAR_CONFIDENCE).
MIN_REGULAR_CONFIDENCE = 0.9


def flag_names(flags: int) -> str:
    """The failover text's reasons, as ``checkFailover`` writes them (each with its leading space)."""
    return "".join(name for bit, name in ((FLAG_NO_DATA, " OFF"), (FLAG_STALE, " STALE"), (FLAG_TIMEOUT, " TIMEOUT")) if flags & bit)


@njit(cache=True, nogil=True, error_model="numpy")
def validator_reset(v, j, priority):  # pragma: no cover - compiled
    """A validator at ``v[j:j+N_V]`` with no data yet and the voter's ``priority``."""
    v[j + V_TLAST] = math.nan
    v[j + V_EQ] = 0.0
    for a in range(3):
        v[j + V_PREV + a] = 0.0
    v[j + V_PRIO] = priority
    v[j + V_FLAGS] = 0.0
    v[j + V_CONF] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def validator_put(v, j, t_s, x0, x1, x2):  # pragma: no cover - compiled
    """``DataValidator::put``: a sample at ``t_s``; the run of equal axis values goes on or restarts."""
    if not math.isnan(v[j + V_TLAST]):
        xs = (x0, x1, x2)
        for a in range(3):
            if abs(v[j + V_PREV + a] - xs[a]) < 1e-6:
                v[j + V_EQ] += 1.0
            else:
                v[j + V_EQ] = 0.0
    v[j + V_PREV] = x0
    v[j + V_PREV + 1] = x1
    v[j + V_PREV + 2] = x2
    v[j + V_TLAST] = t_s


@njit(cache=True, nogil=True, error_model="numpy")
def validator_confidence(v, j, t_s, timeout_s, equal_max):  # pragma: no cover - compiled
    """``DataValidator::confidence`` at ``t_s``: 1, or 0 with its flag (kept while 0, cleared when good)."""
    flags = int(v[j + V_FLAGS])
    conf = 1.0
    if math.isnan(v[j + V_TLAST]):
        flags |= FLAG_NO_DATA
        conf = 0.0
    elif t_s > v[j + V_TLAST] + timeout_s + 1e-9:
        flags |= FLAG_TIMEOUT
        conf = 0.0
    elif v[j + V_EQ] > equal_max:
        flags |= FLAG_STALE
        conf = 0.0
    if conf > 0.0:
        flags = 0
    v[j + V_FLAGS] = flags
    v[j + V_CONF] = conf
    return conf


@njit(cache=True, nogil=True, error_model="numpy")
def vote(v, base, stride, n, current):  # pragma: no cover - compiled
    """``DataValidatorGroup::get_best`` (v1.14) over ``n`` validators at ``v[base + i stride]``.

    Reads each one's newest confidence and priority. Returns (best, failed): the index
    selected (``current`` when none qualifies) and the index that failed over on this call
    (-1 if none); a failed sensor's priority drops to 1.
    """
    best = current
    max_c = -1.0
    max_p = -1000.0
    pre_p = -1.0
    pre_c = -1.0
    if current >= 0:
        max_c = v[base + current * stride + V_CONF]
        max_p = v[base + current * stride + V_PRIO]
        pre_p = max_p
        pre_c = max_c
    for i in range(n):
        c = v[base + i * stride + V_CONF]
        pr = v[base + i * stride + V_PRIO]
        better = (max_c < MIN_REGULAR_CONFIDENCE and c >= MIN_REGULAR_CONFIDENCE) or (c > max_c and pr >= max_p) or (abs(c - max_c) < 0.01 and pr > max_p)
        if better and c > 0.0:
            best = i
            max_c = c
            max_p = pr
    failed = -1
    if current >= 0 and (best != current or max_c < 1e-7):
        # a failover (v1.14 counts one on every call while no sensor is good); checkFailover
        # reports it when the sensor left has an error
        true_failsafe = not (best != current and pre_p != -1.0 and pre_p < max_p and abs(pre_c - max_c) < 0.1)
        j = base + current * stride
        if true_failsafe and v[j + V_FLAGS] != 0.0:
            failed = current
            v[j + V_PRIO] = 1.0  # checkFailover: the failed sensor's priority to the minimum
    return best, failed


@njit(cache=True, nogil=True, error_model="numpy")
def inconsistency(sample, diff, n, out):  # pragma: no cover - compiled
    """``calcGyroInconsistency``: ``diff[3 i: 3 i + 3]`` low-passed toward sample i minus the mean; the norms into ``out``.

    ``sample[3 i: 3 i + 3]`` is IMU i's newest sample (a stopped IMU keeps its last one, as PX4's
    voter keeps ``_last_sensor_data``).
    """
    for a in range(3):
        mean = 0.0
        for i in range(n):
            mean += sample[3 * i + a]
        mean /= n
        for i in range(n):
            diff[3 * i + a] = 0.95 * diff[3 * i + a] + 0.05 * (sample[3 * i + a] - mean)
    for i in range(n):
        out[i] = math.sqrt(diff[3 * i] ** 2 + diff[3 * i + 1] ** 2 + diff[3 * i + 2] ** 2)


@njit(cache=True, nogil=True, error_model="numpy")
def accumulate_errors(incons, errors, n, rate_threshold, step_s):  # pragma: no cover - compiled
    """``UpdateErrorScores``: each IMU's accumulated error, floored at 0, over a step clamped to 20 ms."""
    dt = min(max(step_s, 0.0), 0.02)
    for i in range(n):
        errors[i] = max(errors[i] + (incons[i] - rate_threshold) * dt, 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def faulty_imu(errors, n, threshold):  # pragma: no cover - compiled
    """The selector's verdict: the IMU named faulty (three or more IMUs), -2 for a fault of unknown IMU (two), -1 for none."""
    worst = -1
    exceed = 0
    for i in range(n):
        if errors[i] > threshold:
            exceed += 1
        if worst < 0 or errors[i] > errors[worst]:
            worst = i
    if exceed == 0 or n < 2:
        return -1
    return worst if n >= 3 else -2
