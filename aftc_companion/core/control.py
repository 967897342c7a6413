"""Control primitives of linear ADRC, shared by the firmware loop and the companion.

Paper Sec. 2.2.1. The same compiled functions run inside the SITL shim's
firmware loop and inside the companion's residual tracker, so the firmware and
the tracker see one implementation of Eq. 8, 9 and 11.

Symbols (a math kernel, so textbook names):

=========  ==========================================================  ==========
symbol     meaning                                                     unit
=========  ==========================================================  ==========
z1, z2     LESO estimates of the output and its rate                   y, y/s
z3         LESO estimate of the total disturbance (extended state)     y/s^2
beta1..3   LESO gains, bandwidth parameterised from omega_o            1/s^k
b0         nominal input gain of  y'' = f + b0 u                       y/(s^2 u)
v1, v2     tracking-differentiator output and its rate                 y, y/s
r'         TD speed factor                                             rad/s
kp, kd     PD gains from omega_c (kp = omega_c^2, kd = 2 omega_c)      1/s^2, 1/s
=========  ==========================================================  ==========

How the garbled text was read (see ``../shared/docs/paper-notes.md``):

- Eq. 8 bandwidth parameterisation: beta1 = 3 omega_o, beta2 = 3 omega_o^2,
  beta3 = omega_o^3 (the paper prints 3 omega_o^3, which puts the observer
  poles off the triple pole at -omega_o).
- Eq. 9 is the discrete linear TD
  v1(k+1) = v1 + h v2,  v2(k+1) = v2 + h (-r'^2 (v1 - r) - 2 r' v2).
- Eq. 11/12: u0 = kp (r - z1) + kd (r_dot - z2), u = (u0 - z3) / b0, with
  kp = omega_c^2 and kd = 2 omega_c; the loop is then the critically damped
  second-order system of Eq. 12 with both poles at -omega_c.

All functions are discretised with the forward-Euler step the firmware uses,
which is stable for omega_o * dt < 2 / 3 (0.1 at 100 rad/s and 1 kHz).
"""

from __future__ import annotations

import math

import numpy as np

from aftc_companion.core.kernels import kernel

__all__ = [
    "leso_gains",
    "pd_gains",
    "leso3_update",
    "td_update",
    "ladrc_control",
    "second_order_lag_update",
    "Leso3",
]


def leso_gains(omega_o_rad_s: float) -> tuple[float, float, float]:
    """Bandwidth-parameterised third-order LESO gains (Eq. 8, as corrected)."""
    if not (omega_o_rad_s > 0.0 and math.isfinite(omega_o_rad_s)):
        raise ValueError(f"omega_o_rad_s must be a positive finite number, got {omega_o_rad_s!r}")
    return 3.0 * omega_o_rad_s, 3.0 * omega_o_rad_s**2, omega_o_rad_s**3


def pd_gains(omega_c_rad_s: float) -> tuple[float, float]:
    """PD gains placing both closed-loop poles at -omega_c (Eq. 11-12)."""
    if not (omega_c_rad_s > 0.0 and math.isfinite(omega_c_rad_s)):
        raise ValueError(f"omega_c_rad_s must be a positive finite number, got {omega_c_rad_s!r}")
    return omega_c_rad_s**2, 2.0 * omega_c_rad_s


@kernel("(f8[::1], f8, f8, f8, f8, f8, f8, f8) -> f8")
def leso3_update(z, y, u, dt_s, beta1, beta2, beta3, b0):  # pragma: no cover - compiled
    """One forward-Euler step of the third-order LESO (Eq. 8), in place.

    ``z`` is a float64 array of length >= 3 holding (z1, z2, z3); ``y`` is the
    measured output at this step and ``u`` the control applied over the
    previous step. Returns the observer residual e = z1 - y (before update).
    """
    e = z[0] - y  # Eq. 8, e = z1 - y
    z1 = z[0] + dt_s * (z[1] - beta1 * e)  # Eq. 8, z1' = z2 - beta1 e
    z2 = z[1] + dt_s * (z[2] - beta2 * e + b0 * u)  # Eq. 8, z2' = z3 - beta2 e + b u
    z3 = z[2] + dt_s * (-beta3 * e)  # Eq. 8, z3' = -beta3 e
    z[0] = z1
    z[1] = z2
    z[2] = z3
    return e


@kernel()
def td_update(v, r, dt_s, speed_rad_s):  # pragma: no cover - compiled
    """One step of the linear tracking differentiator (Eq. 9, as read), in place."""
    v1 = v[0] + dt_s * v[1]  # Eq. 9, v1(k+1) = v1 + h v2
    v2 = v[1] + dt_s * (-speed_rad_s * speed_rad_s * (v[0] - r) - 2.0 * speed_rad_s * v[1])  # Eq. 9
    v[0] = v1
    v[1] = v2


@kernel()
def ladrc_control(r, r_dot, z, kp, kd, b0):  # pragma: no cover - compiled
    """LADRC law: u0 = kp (r - z1) + kd (r_dot - z2) (Eq. 11); u = (u0 - z3) / b0."""
    u0 = kp * (r - z[0]) + kd * (r_dot - z[1])  # Eq. 11
    return (u0 - z[2]) / b0  # Fig. 2: disturbance cancellation


@kernel()
def second_order_lag_update(a, u, omega_n_rad_s, zeta, dt_s):  # pragma: no cover - compiled
    """One step of the rotor model of Eq. 3, w_n^2 / (s^2 + 2 zeta w_n s + w_n^2), in place.

    ``a`` holds (value, rate). Semi-implicit Euler: rate first, then value.
    Returns the new value.
    """
    acc = omega_n_rad_s * omega_n_rad_s * (u - a[0]) - 2.0 * zeta * omega_n_rad_s * a[1]
    a[1] = a[1] + dt_s * acc
    a[0] = a[0] + dt_s * a[1]
    return a[0]


class Leso3:
    """Streaming third-order LESO (Eq. 8) for Python callers.

    One sample in, one update out; the state is three floats. The maths is the
    compiled :func:`leso3_update`, the very function the firmware loop runs.

    Parameters
    ----------
    omega_o_rad_s : observer bandwidth (paper: 100 rad/s).
    b0 : nominal input gain of the modelled channel.
    dt_s : sample period (paper: 1e-3 s, the 1 kHz IMU).
    """

    def __init__(self, omega_o_rad_s: float, b0: float, dt_s: float) -> None:
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
        if not (b0 != 0.0 and math.isfinite(b0)):
            raise ValueError(f"b0 must be non-zero and finite, got {b0!r}")
        self.omega_o_rad_s = omega_o_rad_s
        self.b0 = b0
        self.dt_s = dt_s
        self.beta = leso_gains(omega_o_rad_s)
        self.z = np.zeros(3)
        self.residual = 0.0

    def reset(self, y0: float = 0.0) -> None:
        """Start the observer at rest on output ``y0``."""
        self.z[:] = (y0, 0.0, 0.0)
        self.residual = 0.0

    def update(self, y: float, u: float) -> float:
        """Feed one measurement and the control applied over the last step; returns e = z1 - y."""
        b1, b2, b3 = self.beta
        self.residual = float(leso3_update(self.z, float(y), float(u), self.dt_s, b1, b2, b3, self.b0))
        return self.residual
