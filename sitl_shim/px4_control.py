"""Compiled firmware of the px4 profile: PX4's multicopter attitude and rate controllers.

(One idea, one module: the cascade's maths on flat arrays, called by the firmware step of
:mod:`sitl_shim.kernel` in the px4 profile; the paper profile keeps its LADRC.)

The cascade as PX4 v1.12-v1.13 runs it (``src/modules/mc_att_control/AttitudeControl``,
``src/modules/mc_rate_control/RateControl``, ``src/modules/sensors/vehicle_angular_velocity``):

1. **Attitude** (:func:`attitude_rate_setpoint`): the reduced attitude error first (the
   shortest rotation of the body z axis onto the setpoint's), the yaw mixed in with weight
   MC_YAW_WEIGHT, then ``rate_sp = MC_*_P * 2 imag(canonical(q^-1 qd))``, each axis clipped
   to MC_*RATE_MAX.
2. **Gyro** (:func:`lowpass2p`): the bias-corrected gyro through PX4's second-order
   Butterworth (``math::LowPassFilter2p``) at IMU_GYRO_CUTOFF; the angular acceleration is
   the difference of the unfiltered gyro, through its own filter at IMU_DGYRO_CUTOFF.
3. **Rate** (:func:`rate_torque`): ``torque = K (P e + I int(e) - D d(omega)/dt)``, ``e =
   rate_sp - omega``, the integral held where the allocator saturates, its gain reduced as
   ``1 - (e / 400 deg/s)^2``, clipped to MC_*_INT_LIM; the output is the normalised torque
   in [-1, 1] that the control allocator turns into motor commands.

Quaternions are (w, x, y, z), body FRD to NED, Hamilton products, as in PX4's ``matrix``.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = [
    "lowpass2p_coefficients",
    "lowpass2p",
    "lowpass2p_reset",
    "euler_quaternion",
    "attitude_rate_setpoint",
    "rate_torque",
    "N_LP",
]

#: A second-order low-pass filter's coefficients in a parameter vector: b0, b1, b2, a1, a2.
N_LP = 5


def lowpass2p_coefficients(sample_hz: float, cutoff_hz: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of PX4's ``LowPassFilter2p``: a Butterworth biquad by the bilinear transform.

    A cutoff of 0 (PX4: the filter off) or at or above Nyquist passes the input unchanged.
    """
    if cutoff_hz <= 0.0 or cutoff_hz >= 0.5 * sample_hz:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    ohm = math.tan(math.pi * cutoff_hz / sample_hz)
    c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    a1 = 2.0 * (ohm * ohm - 1.0) / c
    a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
    return b0, 2.0 * b0, b0, a1, a2


@njit(cache=True, nogil=True, error_model="numpy")
def lowpass2p(state, i, x, c, j):  # pragma: no cover - compiled
    """One sample through the biquad whose delays are ``state[i:i+2]`` and coefficients ``c[j:j+5]``."""
    d0 = x - state[i] * c[j + 3] - state[i + 1] * c[j + 4]
    y = d0 * c[j] + state[i] * c[j + 1] + state[i + 1] * c[j + 2]
    state[i + 1] = state[i]
    state[i] = d0
    return y


@njit(cache=True, nogil=True, error_model="numpy")
def lowpass2p_reset(state, i, x, c, j):  # pragma: no cover - compiled
    """Set the biquad's delays so that its output is ``x`` in steady state (PX4's ``reset``)."""
    gain = c[j] + c[j + 1] + c[j + 2]
    d = x / gain if gain != 0.0 else 0.0
    state[i] = d
    state[i + 1] = d


@njit(cache=True, nogil=True, error_model="numpy")
def euler_quaternion(roll, pitch, yaw):  # pragma: no cover - compiled
    """Unit quaternion (w, x, y, z) of ZYX Euler angles (PX4's ``Quatf(Eulerf(roll, pitch, yaw))``)."""
    cr = math.cos(0.5 * roll)
    sr = math.sin(0.5 * roll)
    cp = math.cos(0.5 * pitch)
    sp = math.sin(0.5 * pitch)
    cy = math.cos(0.5 * yaw)
    sy = math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _mul(a0, a1, a2, a3, b0, b1, b2, b3):  # pragma: no cover - compiled
    """Hamilton product a b."""
    return (
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _normalised(a0, a1, a2, a3):  # pragma: no cover - compiled
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    return a0 / n, a1 / n, a2 / n, a3 / n


@njit(cache=True, nogil=True, error_model="numpy")
def _canonical(a0, a1, a2, a3):  # pragma: no cover - compiled
    """The same rotation with a non-negative real part (PX4's ``canonical``)."""
    if a0 < 0.0 or (a0 == 0.0 and (a1 < 0.0 or (a1 == 0.0 and (a2 < 0.0 or (a2 == 0.0 and a3 < 0.0))))):
        return -a0, -a1, -a2, -a3
    return a0, a1, a2, a3


@njit(cache=True, nogil=True, error_model="numpy")
def _dcm_z(a0, a1, a2, a3):  # pragma: no cover - compiled
    """The body z axis in NED: the third column of the rotation matrix of q."""
    return 2.0 * (a0 * a2 + a1 * a3), 2.0 * (a2 * a3 - a0 * a1), a0 * a0 - a1 * a1 - a2 * a2 + a3 * a3


@njit(cache=True, nogil=True, error_model="numpy")
def attitude_rate_setpoint(q, qd, p, j_gain, j_max, j_yaw_weight, out):  # pragma: no cover - compiled
    """PX4's ``AttitudeControl::update``: the body-rate setpoint (rad/s) into ``out[0:3]``.

    ``q`` the attitude flown, ``qd`` the setpoint (unit quaternions as tuples); from the
    parameter vector ``p``: MC_ROLL_P, MC_PITCH_P, MC_YAW_P at ``j_gain`` (1/s), the rate
    limits at ``j_max`` (rad/s), MC_YAW_WEIGHT at ``j_yaw_weight``. No yaw-rate feed-forward
    (the setpoint's heading is held).
    """
    q0, q1, q2, q3 = q
    d0, d1, d2, d3 = qd
    # reduced attitude: the shortest rotation of the body z axis onto the setpoint's
    ex, ey, ez = _dcm_z(q0, q1, q2, q3)
    fx, fy, fz = _dcm_z(d0, d1, d2, d3)
    cx = ey * fz - ez * fy
    cy = ez * fx - ex * fz
    cz = ex * fy - ey * fx
    dot = ex * fx + ey * fy + ez * fz
    if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and dot < 0.0:
        r0, r1, r2, r3 = d0, d1, d2, d3  # thrust axes opposite: full attitude control (PX4's corner case)
    else:
        r0, r1, r2, r3 = _normalised(dot + math.sqrt((ex * ex + ey * ey + ez * ez) * (fx * fx + fy * fy + fz * fz)), cx, cy, cz)
        if abs(r1) > 1.0 - 1e-5 or abs(r2) > 1.0 - 1e-5:
            r0, r1, r2, r3 = d0, d1, d2, d3
        else:
            r0, r1, r2, r3 = _mul(r0, r1, r2, r3, q0, q1, q2, q3)
    # mix the full and the reduced setpoint: only MC_YAW_WEIGHT of the yaw error
    m0, m1, m2, m3 = _mul(r0, -r1, -r2, -r3, d0, d1, d2, d3)
    m0, m1, m2, m3 = _canonical(m0, m1, m2, m3)
    m0 = min(max(m0, -1.0), 1.0)
    m3 = min(max(m3, -1.0), 1.0)
    w = p[j_yaw_weight]
    s0, s1, s2, s3 = _mul(r0, r1, r2, r3, math.cos(w * math.acos(m0)), 0.0, 0.0, math.sin(w * math.asin(m3)))
    # the error rotation from q to the mixed setpoint, as sin(alpha/2)-scaled axis, times 2
    e0, e1, e2, e3 = _mul(q0, -q1, -q2, -q3, s0, s1, s2, s3)
    e0, e1, e2, e3 = _canonical(e0, e1, e2, e3)
    out[0] = min(max(2.0 * e1 * p[j_gain], -p[j_max]), p[j_max])
    out[1] = min(max(2.0 * e2 * p[j_gain + 1], -p[j_max + 1]), p[j_max + 1])
    out[2] = min(max(2.0 * e3 * p[j_gain + 2], -p[j_max + 2]), p[j_max + 2])


@njit(cache=True, nogil=True, error_model="numpy")
def rate_torque(rate, rate_sp, accel, fw, j_int, j_sat, p, j_p, j_i, j_d, j_lim, dt, out):  # pragma: no cover - compiled
    """PX4's ``RateControl::update``: the normalised torque setpoint into ``out[0:3]``, in [-1, 1].

    ``rate`` the filtered body rates and ``accel`` the filtered angular acceleration (rad/s,
    rad/s^2), ``rate_sp`` the setpoint. In ``fw``: the integrator at ``j_int`` (updated after
    the output, as PX4 does) and, at ``j_sat``, per axis +1 / -1 where the allocator could
    give no more positive / negative torque last step (0: none). In ``p``: the P, I, D gains
    (already times MC_*RATE_K) at ``j_p``, ``j_i``, ``j_d`` and MC_*_INT_LIM at ``j_lim``.
    """
    for a in range(3):
        e = rate_sp[a] - rate[a]
        out[a] = min(max(p[j_p + a] * e + fw[j_int + a] - p[j_d + a] * accel[a], -1.0), 1.0)
        if fw[j_sat + a] > 0.0:
            e = min(e, 0.0)
        elif fw[j_sat + a] < 0.0:
            e = max(e, 0.0)
        f = e / math.radians(400.0)
        i_factor = max(0.0, 1.0 - f * f)
        v = fw[j_int + a] + i_factor * p[j_i + a] * e * dt
        if math.isfinite(v):
            lim = p[j_lim + a]
            fw[j_int + a] = min(max(v, -lim), lim)
