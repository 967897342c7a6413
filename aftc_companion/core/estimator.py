"""Compiled attitude estimator in the manner of PX4's attitude_estimator_q: the px4 profile's, and the replay's.

(One idea, one module: the estimator's maths on flat arrays. The px4 sensing step of
:mod:`sitl_shim.kernel` calls :func:`estimator_update` on every simulated IMU sample;
:func:`estimate_series` runs it over a logged IMU series, as ``aftc replay`` re-estimates the
attitude of a log whose IMU it faulted, the way PX4's EKF2 replay re-runs its estimator on
logged sensors. It lives in the core so that both can reach it.)

PX4's quaternion complementary filter (``src/modules/attitude_estimator_q``, as in PX4 1.12):
gyro propagation, an accelerometer tilt correction with the motion acceleration removed
(velocity aiding, PX4's ATT_ACC_COMP), a heading correction and an integral estimate of the
gyro bias. Per IMU sample of period dt:

==============  =========================================================  ==========
symbol          meaning                                                    unit
==============  =========================================================  ==========
q               estimated attitude, body FRD to NED, (w, x, y, z)          -
k               R(q)^T e_z, the NED down axis seen in the estimated body   -
f               accelerometer (specific force) minus its bias estimate     m/s^2
a               motion acceleration from velocity aiding, NED              m/s^2
b               gyro bias correction (added to the gyro: PX4's sign)       rad/s
w_acc, w_mag    tilt and heading correction weights                        rad/s
w_b             bias learning gain                                         1/s
==============  =========================================================  ==========

    c  = w_acc k x normalize(f - R(q)^T a)          tilt: f - R^T a = -g k when q is right
       + w_mag k wrap(psi_ref - psi(q))             heading, about the NED down axis
    b += w_b c dt   (only while |omega| < spin limit; clamped to +-b_max)
    q += 0.5 q (x) (0, omega + b + c) dt,  then normalised

The Euler angles (ZYX, PX4's convention) are read from q as
:func:`aftc_companion.core.samples.quaternion_to_euler` does.
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np

from aftc_companion.core.kernels import kernel

__all__ = ["estimator_update", "quaternion_euler", "estimate_series", "EstimatorGains", "reestimate", "E_Q", "E_BIAS", "N_E"]

#: Layout of the estimator's state: quaternion (4) at E_Q, gyro bias correction (3) at E_BIAS.
E_Q, E_BIAS, N_E = 0, 4, 7


@dataclass(frozen=True)
class EstimatorGains:
    """The estimator's weights, PX4's defaults (attitude_estimator_q's parameters)."""

    accel_weight: float = 0.2  # ATT_W_ACC (rad/s per rad of tilt error)
    heading_weight: float = 0.1  # ATT_W_MAG
    gyro_bias_weight: float = 0.1  # ATT_W_GYRO_BIAS (1/s)
    gyro_bias_max_rad_s: float = 0.05  # ATT_BIAS_MAX
    bias_spin_rate_max_rad_s: float = 0.175  # the bias is learnt below this body rate (10 deg/s)


@kernel()
def quaternion_euler(q, out):  # pragma: no cover - compiled
    """ZYX Euler angles (roll, pitch, yaw) of the unit quaternion ``q[0:4]`` into ``out[0:3]``."""
    w = q[0]
    x = q[1]
    y = q[2]
    z = q[3]
    out[0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    out[1] = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    out[2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@kernel()
def estimator_update(s, gx, gy, gz, fx, fy, fz, an, ae, ad, heading_ref, dt, w_acc, w_mag, w_b, b_max, spin_max):  # pragma: no cover - compiled
    """One IMU sample of the estimator, in place on ``s`` (layout :data:`E_Q`, :data:`E_BIAS`).

    ``g*`` the gyro (rad/s), ``f*`` the bias-corrected accelerometer (m/s^2), both FRD;
    ``a*`` the aiding's motion acceleration (m/s^2, NED); ``heading_ref`` the heading
    reference (rad); ``dt`` the sample period (s).
    """
    q0 = s[0]
    q1 = s[1]
    q2 = s[2]
    q3 = s[3]
    # k = R^T e_z: PX4's "rotated gravity", the third row of R
    kx = 2.0 * (q1 * q3 - q0 * q2)
    ky = 2.0 * (q2 * q3 + q0 * q1)
    kz = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    # R^T a: the motion acceleration in the estimated body axes (rows of R^T = columns of R)
    r00 = 1.0 - 2.0 * (q2 * q2 + q3 * q3)
    r01 = 2.0 * (q1 * q2 - q0 * q3)
    r10 = 2.0 * (q1 * q2 + q0 * q3)
    r11 = 1.0 - 2.0 * (q1 * q1 + q3 * q3)
    r20 = 2.0 * (q1 * q3 - q0 * q2)
    r21 = 2.0 * (q2 * q3 + q0 * q1)
    r02 = 2.0 * (q1 * q3 + q0 * q2)
    r12 = 2.0 * (q2 * q3 - q0 * q1)
    r22 = kz
    bx = r00 * an + r10 * ae + r20 * ad
    by = r01 * an + r11 * ae + r21 * ad
    bz = r02 * an + r12 * ae + r22 * ad
    # tilt: c = w_acc k x normalize(f - R^T a)
    vx = fx - bx
    vy = fy - by
    vz = fz - bz
    n = math.sqrt(vx * vx + vy * vy + vz * vz)
    cx = 0.0
    cy = 0.0
    cz = 0.0
    if n > 0.0:
        vx /= n
        vy /= n
        vz /= n
        cx = w_acc * (ky * vz - kz * vy)
        cy = w_acc * (kz * vx - kx * vz)
        cz = w_acc * (kx * vy - ky * vx)
    # heading: rotate about the NED down axis (k in body axes) by the heading error
    yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    err = heading_ref - yaw
    err = math.atan2(math.sin(err), math.cos(err))
    cx += w_mag * err * kx
    cy += w_mag * err * ky
    cz += w_mag * err * kz
    # gyro bias: integral of the correction while the vehicle turns slowly
    if math.sqrt(gx * gx + gy * gy + gz * gz) < spin_max:
        s[4] = min(max(s[4] + w_b * cx * dt, -b_max), b_max)
        s[5] = min(max(s[5] + w_b * cy * dt, -b_max), b_max)
        s[6] = min(max(s[6] + w_b * cz * dt, -b_max), b_max)
    wx = gx + s[4] + cx
    wy = gy + s[5] + cy
    wz = gz + s[6] + cz
    # q' = 0.5 q (x) (0, w)
    h = 0.5 * dt
    d0 = h * (-q1 * wx - q2 * wy - q3 * wz)
    d1 = h * (q0 * wx + q2 * wz - q3 * wy)
    d2 = h * (q0 * wy - q1 * wz + q3 * wx)
    d3 = h * (q0 * wz + q1 * wy - q2 * wx)
    q0 += d0
    q1 += d1
    q2 += d2
    q3 += d3
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    s[0] = q0 / n
    s[1] = q1 / n
    s[2] = q2 / n
    s[3] = q3 / n


@kernel("(f8[::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8, f8, f8, f8, f8, f8[:, ::1]) -> void")
def estimate_series(dt, gyro, accel, motion, heading, state, w_acc, w_mag, w_b, b_max, spin_max, out):  # pragma: no cover - compiled
    """:func:`estimator_update` over a series, in place on ``state`` (layout :data:`E_Q`, :data:`E_BIAS`).

    Row k: ``dt[k]`` the sample's own integration period (s; 0 or less: the estimate is
    repeated), ``gyro[k]`` (rad/s) and ``accel[k]`` (bias-corrected, m/s^2), FRD,
    ``motion[k]`` the motion acceleration (m/s^2, NED), ``heading[k]`` the heading reference
    (rad). ``out[k]`` receives roll, pitch, yaw (rad) after the sample and the bias
    correction (rad/s, three).
    """
    e = np.empty(3)
    for k in range(dt.shape[0]):
        if dt[k] > 0.0:
            estimator_update(state, gyro[k, 0], gyro[k, 1], gyro[k, 2], accel[k, 0], accel[k, 1], accel[k, 2], motion[k, 0], motion[k, 1], motion[k, 2], heading[k], dt[k], w_acc, w_mag, w_b, b_max, spin_max)
        quaternion_euler(state, e)
        out[k, 0] = e[0]
        out[k, 1] = e[1]
        out[k, 2] = e[2]
        out[k, 3] = state[E_BIAS]
        out[k, 4] = state[E_BIAS + 1]
        out[k, 5] = state[E_BIAS + 2]


def reestimate(dt, gyro, accel, motion, heading, q0, bias0, gains: EstimatorGains = EstimatorGains()) -> tuple[np.ndarray, np.ndarray]:
    """The attitude (roll, pitch, yaw per row, rad) and the bias correction (rad/s) of a series, from ``q0`` and ``bias0``.

    ``q0`` is the attitude at the start (w, x, y, z; body FRD to NED), ``bias0`` the gyro bias
    correction then (added to the gyro: minus the bias). The other arguments as
    :func:`estimate_series`; arrays of any float dtype.
    """
    n = len(dt)
    f = lambda a, shape: np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(shape))  # noqa: E731
    state = np.zeros(N_E)
    state[E_Q : E_Q + 4] = f(q0, (4,)) / np.linalg.norm(q0)
    state[E_BIAS : E_BIAS + 3] = f(bias0, (3,))
    out = np.empty((n, 6))
    estimate_series(f(dt, (n,)), f(gyro, (n, 3)), f(accel, (n, 3)), f(motion, (n, 3)), f(heading, (n,)), state, gains.accel_weight, gains.heading_weight, gains.gyro_bias_weight, gains.gyro_bias_max_rad_s, gains.bias_spin_rate_max_rad_s, out)
    return out[:, :3].copy(), out[:, 3:].copy()
