"""Compiled step kernel of the simulated vehicle: plant, IMU, faults, firmware.

(One idea, one module: the numba-compiled step on flat arrays, whose state layout and
parameter indices must stay side by side with the code that reads them.)

Paper Sec. 2 (Eq. 1-3, 8-14) and Sec. 4. The kernel works on flat float64
arrays so that one step costs about a microsecond; :mod:`sitl_shim.vehicle`
and :mod:`sitl_shim.scenario` give it names and types. One step ``k`` (time
``t_k = k dt``) is, in this order:

1. **sense**: sample the IMU and attitude outputs from the plant state x_k;
   the pitch measurement passes the fault chain of Eq. 13-14;
2. **hook**: an optional external pitch (the companion's theta_AFTC of
   Eq. 25) replaces the firmware's own pitch measurement while it is fresh;
3. **firmware**: TD (Eq. 9), LESO (Eq. 8) and LADRC law (Eq. 11) on pitch;
   the same structure on roll, yaw and altitude; mixer to rotor commands;
4. **integrate**: RK4 over dt with the rotor commands and the gust held
   (zero-order hold) to reach x_{k+1}.

Frames. Attitude follows PX4: FRD body axes in a NED world, positive pitch
nose up, positive roll right wing down, positive yaw clockwise seen from
above. Eq. 1 is therefore written in NED (the paper's z is up, -z_ned): the
thrust acts along body -z, a = R(phi, theta, psi) (0, 0, -U1/m) + g e_z
- D v|v|/m. (Eq. 1 prints the drag as D v^2; v|v| keeps its sign right, and
its y line, which repeats the x line's angles, is read as the standard
rotation-matrix row.) Eq. 2 is used as printed, in Euler-angle
rates, except that the gyroscopic term of the pitch line carries the minus
sign that energy conservation requires (the two terms are one cross product).

Rotors, X configuration, seen from above: 1 front-right, 2 front-left,
3 rear-left, 4 rear-right; 1 and 3 turn clockwise, 2 and 4 anticlockwise, so
the gyroscopic speed of Eq. 2 is Omega_r = -w1 + w2 - w3 + w4.

Timing reading of the faults (Eq. 14): a fault with onset t_f acts on every
sample k with t_k >= t_f; the outlier's impulse delta_o is one sample long
(the sample at onset). Faults act on the sensor's output, which already
carries its noise, so a stuck sensor repeats one value exactly. Several faults
compose in onset order (Table 8): each acts on the output of the previous.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from aftc_companion.core.control import ladrc_control, leso3_update, second_order_lag_update, td_update

# --- parameter vector ---------------------------------------------------------
P_MASS, P_JX, P_JY, P_JZ, P_JR, P_KF, P_KM, P_ARM, P_DX, P_DY, P_DZ = range(11)
P_WN, P_ZETA, P_WMIN, P_WMAX, P_G = range(11, 16)
P_MASS_N, P_JX_N, P_JY_N, P_JZ_N, P_KF_N, P_KM_N, P_ARM_N = range(16, 23)
P_PITCH_KP, P_PITCH_KD, P_PITCH_B1, P_PITCH_B2, P_PITCH_B3, P_TD_SPEED = range(23, 29)
P_ROLL_KP, P_ROLL_KD, P_ROLL_B1, P_ROLL_B2, P_ROLL_B3 = range(29, 34)
P_ALT_KP, P_ALT_KD, P_ALT_B1, P_ALT_B2, P_ALT_B3 = range(34, 39)
P_EXT_TIMEOUT, P_DT = 39, 40
P_N_PITCH, P_N_RY, P_N_GYRO, P_N_GYRO_WALK, P_N_ACC, P_N_ALT = range(41, 47)
P_ACT_WN, P_ACT_ZETA, P_ACT_ON = 47, 48, 49
P_YAW_KP, P_YAW_KD, P_YAW_B1, P_YAW_B2, P_YAW_B3 = range(50, 55)
P_INV_MASS, P_INV_JX, P_INV_JY, P_INV_JZ = range(55, 59)  # reciprocals: the plant step has no divisions
P_B0_PITCH, P_B0_ROLL, P_B0_YAW, P_B0_ALT = range(59, 63)  # nominal input gains 1/J_y, 1/J_x, 1/J_z, 1/m
N_PARAMS = 63

# --- plant state ----------------------------------------------------------------
# position NED (3), velocity NED (3), Euler angles (3), Euler rates (3),
# rotor speeds (4), rotor accelerations (4)
X_POS, X_VEL, X_EUL, X_RATE, X_W, X_DW = 0, 3, 6, 9, 12, 16
N_X = 20

# --- firmware state -----------------------------------------------------------
FW_TD = 0  # v1, v2
FW_LESO_PITCH, FW_LESO_ROLL, FW_LESO_YAW, FW_LESO_ALT = 2, 5, 8, 11
FW_U_PITCH, FW_U_ROLL, FW_U_YAW, FW_U_ALT = 14, 15, 16, 17
FW_WCMD = 18  # four rotor commands
FW_EXT_VALUE, FW_EXT_STAMP = 22, 23
FW_ACT = 24  # actuator-model filter: (value, rate) for pitch, roll, yaw, altitude
N_FW = 32

# --- sensor state -------------------------------------------------------------
S_GYRO_BIAS = 0
N_S = 3

# --- noise channels, standard normal draws per step --------------------------
NZ_PITCH, NZ_ROLL, NZ_YAW, NZ_GYRO, NZ_GYRO_WALK, NZ_ACC, NZ_ALT = 0, 1, 2, 3, 6, 9, 12
N_NOISE = 13

# --- fault table columns and kinds ----------------------------------------------
F_KIND, F_SIZE, F_ONSET_STEP = 0, 1, 2
KIND_NONE, KIND_HARD_OVER, KIND_STUCK, KIND_SLOW_VARYING, KIND_OUTLIER = 0, 1, 2, 3, 4

# --- trace channels (one row per step) -----------------------------------------
(
    T_TIME,
    T_PITCH_TRUE,
    T_PITCH_MEAS,
    T_PITCH_FEEDBACK,
    T_REF,
    T_REF_TD,
    T_REF_TD_RATE,
    T_U_PITCH,
    T_Z1,
    T_Z2,
    T_Z3,
    T_GYRO_X,
    T_GYRO_Y,
    T_GYRO_Z,
    T_ACC_X,
    T_ACC_Y,
    T_ACC_Z,
    T_ROLL_MEAS,
    T_YAW_MEAS,
    T_ALT_MEAS,
    T_ROLL_TRUE,
    T_YAW_TRUE,
    T_PITCH_RATE_TRUE,
    T_ALT_TRUE,
    T_GUST,
    T_EXT_USED,
    T_DIST_TRUE,
    T_U_APPLIED,
    T_ROTOR_CMD,
) = range(29)
N_TRACE = T_ROTOR_CMD + 4
TRACE_NAMES = (
    "time_s",
    "pitch_true_rad",
    "pitch_meas_rad",
    "pitch_feedback_rad",
    "reference_rad",
    "reference_td_rad",
    "reference_td_rate_rad_s",
    "u_pitch_nm",
    "leso_z1_rad",
    "leso_z2_rad_s",
    "leso_z3_rad_s2",
    "gyro_x_rad_s",
    "gyro_y_rad_s",
    "gyro_z_rad_s",
    "accel_x_m_s2",
    "accel_y_m_s2",
    "accel_z_m_s2",
    "roll_meas_rad",
    "yaw_meas_rad",
    "altitude_meas_m",
    "roll_true_rad",
    "yaw_true_rad",
    "pitch_rate_true_rad_s",
    "altitude_true_m",
    "gust_nm",
    "external_pitch_used",
    "total_disturbance_true_rad_s2",
    "u_pitch_applied_nm",
    "rotor1_cmd_rad_s",
    "rotor2_cmd_rad_s",
    "rotor3_cmd_rad_s",
    "rotor4_cmd_rad_s",
)
assert len(TRACE_NAMES) == N_TRACE


@njit(cache=True, nogil=True, error_model="numpy")
def plant_rhs(x, wcmd, gust_nm, p, dx):  # pragma: no cover - compiled
    """Right-hand side of Eq. 1-3: dx = f(x, w_cmd, gust)."""
    inv_m = p[P_INV_MASS]
    inv_jx = p[P_INV_JX]
    inv_jy = p[P_INV_JY]
    inv_jz = p[P_INV_JZ]
    jx = p[P_JX]
    jy = p[P_JY]
    jz = p[P_JZ]
    jr = p[P_JR]
    kf = p[P_KF]
    km = p[P_KM]
    d = p[P_ARM]
    phi = x[X_EUL]
    theta = x[X_EUL + 1]
    psi = x[X_EUL + 2]
    dphi = x[X_RATE]
    dtheta = x[X_RATE + 1]
    dpsi = x[X_RATE + 2]
    w1 = x[X_W]
    w2 = x[X_W + 1]
    w3 = x[X_W + 2]
    w4 = x[X_W + 3]
    f1 = kf * w1 * w1
    f2 = kf * w2 * w2
    f3 = kf * w3 * w3
    f4 = kf * w4 * w4
    thrust = f1 + f2 + f3 + f4  # U1
    u_roll = d * (-f1 + f2 + f3 - f4)  # U2, right wing down positive
    u_pitch = d * (f1 + f2 - f3 - f4)  # U3, nose up positive
    u_yaw = km * (-w1 * w1 + w2 * w2 - w3 * w3 + w4 * w4)  # U4, clockwise from above positive
    omega_r = -w1 + w2 - w3 + w4  # Eq. 2 gyroscopic rotor speed
    sphi = math.sin(phi)
    cphi = math.cos(phi)
    sth = math.sin(theta)
    cth = math.cos(theta)
    spsi = math.sin(psi)
    cpsi = math.cos(psi)
    vn = x[X_VEL]
    ve = x[X_VEL + 1]
    vd = x[X_VEL + 2]
    # Eq. 1 in NED: a = R (0, 0, -U1/m) + g e_z - D v|v| / m
    a_t = thrust * inv_m
    dx[X_POS] = vn
    dx[X_POS + 1] = ve
    dx[X_POS + 2] = vd
    dx[X_VEL] = -a_t * (cphi * sth * cpsi + sphi * spsi) - p[P_DX] * vn * abs(vn) * inv_m
    dx[X_VEL + 1] = -a_t * (cphi * sth * spsi - sphi * cpsi) - p[P_DY] * ve * abs(ve) * inv_m
    dx[X_VEL + 2] = -a_t * (cphi * cth) + p[P_G] - p[P_DZ] * vd * abs(vd) * inv_m
    # Eq. 2 (Euler-rate form), pitch gyroscopic sign as noted in the module docstring
    dx[X_EUL] = dphi
    dx[X_EUL + 1] = dtheta
    dx[X_EUL + 2] = dpsi
    dx[X_RATE] = ((jy - jz) * dtheta * dpsi + jr * dtheta * omega_r + u_roll) * inv_jx
    dx[X_RATE + 1] = ((jz - jx) * dphi * dpsi - jr * dphi * omega_r + u_pitch + gust_nm) * inv_jy
    dx[X_RATE + 2] = ((jx - jy) * dphi * dtheta + u_yaw) * inv_jz
    # Eq. 3: w'' = wn^2 (w_cmd - w) - 2 xi wn w'
    wn = p[P_WN]
    wn2 = wn * wn
    two_zeta_wn = 2.0 * p[P_ZETA] * wn
    for i in range(4):
        dx[X_W + i] = x[X_DW + i]
        dx[X_DW + i] = wn2 * (wcmd[i] - x[X_W + i]) - two_zeta_wn * x[X_DW + i]


@njit(cache=True, nogil=True, error_model="numpy")
def pitch_accel(x, gust_nm, p):  # pragma: no cover - compiled
    """theta'' of Eq. 2 at state x (the pitch line of :func:`plant_rhs`)."""
    kf = p[P_KF]
    w1 = x[X_W]
    w2 = x[X_W + 1]
    w3 = x[X_W + 2]
    w4 = x[X_W + 3]
    u_pitch = p[P_ARM] * kf * (w1 * w1 + w2 * w2 - w3 * w3 - w4 * w4)
    omega_r = -w1 + w2 - w3 + w4
    dphi = x[X_RATE]
    dpsi = x[X_RATE + 2]
    return ((p[P_JZ] - p[P_JX]) * dphi * dpsi - p[P_JR] * dphi * omega_r + u_pitch + gust_nm) * p[P_INV_JY]


@njit(cache=True, nogil=True, error_model="numpy")
def rk4_step(x, wcmd, gust_nm, p, dt_s, work):  # pragma: no cover - compiled
    """Classical fourth-order Runge-Kutta step, inputs held over dt (in place)."""
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
    n = x.shape[0]
    plant_rhs(x, wcmd, gust_nm, p, k1)
    for j in range(n):
        xt[j] = x[j] + 0.5 * dt_s * k1[j]
    plant_rhs(xt, wcmd, gust_nm, p, k2)
    for j in range(n):
        xt[j] = x[j] + 0.5 * dt_s * k2[j]
    plant_rhs(xt, wcmd, gust_nm, p, k3)
    for j in range(n):
        xt[j] = x[j] + dt_s * k3[j]
    plant_rhs(xt, wcmd, gust_nm, p, k4)
    for j in range(n):
        x[j] = x[j] + dt_s / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@njit(cache=True, nogil=True, error_model="numpy")
def apply_faults(y, k, faults, fault_state):  # pragma: no cover - compiled
    """Eq. 13-14: pass the sensor output through the active faults, in onset order."""
    for i in range(faults.shape[0]):
        kind = int(faults[i, F_KIND])
        onset = faults[i, F_ONSET_STEP]
        if kind == KIND_NONE or k < onset:
            continue
        size = faults[i, F_SIZE]
        if kind == KIND_HARD_OVER:
            y = y + size  # Eq. 14, + Delta
        elif kind == KIND_SLOW_VARYING:
            y = y * size  # Eq. 14, + (K_g - 1) theta
        elif kind == KIND_STUCK:
            if math.isnan(fault_state[i]):
                # Remark 3: hold theta(t_f) when no value is given (size NaN)
                fault_state[i] = y if math.isnan(size) else size
            y = fault_state[i]  # Eq. 14, theta_s
        elif kind == KIND_OUTLIER:
            if k == onset:
                y = y + size  # Eq. 14, delta_o(t_f): one-sample impulse
    return y


@njit(cache=True, nogil=True, error_model="numpy")
def schedule_value(table, count, t_s, initial):  # pragma: no cover - compiled
    """Value of a piecewise-constant schedule (rows of (t_s, value), sorted by t)."""
    v = initial
    for i in range(count):
        if t_s + 1e-12 >= table[i, 0]:
            v = table[i, 1]
        else:
            break
    return v


@njit(cache=True, nogil=True, error_model="numpy")
def schedule_sum(table, count, t_s):  # pragma: no cover - compiled
    """Sum of the step inputs (rows of (t_s, value)) that have started by t."""
    v = 0.0
    for i in range(count):
        if t_s + 1e-12 >= table[i, 0]:
            v += table[i, 1]
    return v


@njit(cache=True, nogil=True, error_model="numpy")
def vehicle_sense(k, x, fw, sens, faults, fault_state, p, refs, n_refs, noise, out):  # pragma: no cover - compiled
    """Phase 1 of step k: sample the IMU and attitude outputs into ``out``.

    Also records what a companion needs alongside them: the reference in force
    and the pitch control the firmware's LESO takes as applied over the last
    step (``T_U_APPLIED``).
    """
    dt = p[P_DT]
    t = k * dt
    phi = x[X_EUL]
    theta = x[X_EUL + 1]
    psi = x[X_EUL + 2]
    dphi = x[X_RATE]
    dtheta = x[X_RATE + 1]
    dpsi = x[X_RATE + 2]
    sphi = math.sin(phi)
    cphi = math.cos(phi)
    sth = math.sin(theta)
    cth = math.cos(theta)
    spsi = math.sin(psi)
    cpsi = math.cos(psi)
    # gyro bias random walk
    for a in range(3):
        sens[S_GYRO_BIAS + a] += p[P_N_GYRO_WALK] * noise[NZ_GYRO_WALK + a]
    # body rates from Euler rates (ZYX kinematics)
    rate_p = dphi - dpsi * sth
    rate_q = dtheta * cphi + dpsi * cth * sphi
    rate_r = -dtheta * sphi + dpsi * cth * cphi
    out[T_GYRO_X] = rate_p + sens[S_GYRO_BIAS] + p[P_N_GYRO] * noise[NZ_GYRO]
    out[T_GYRO_Y] = rate_q + sens[S_GYRO_BIAS + 1] + p[P_N_GYRO] * noise[NZ_GYRO + 1]
    out[T_GYRO_Z] = rate_r + sens[S_GYRO_BIAS + 2] + p[P_N_GYRO] * noise[NZ_GYRO + 2]
    # specific force in FRD body axes: thrust along -z plus drag rotated into the body
    kf = p[P_KF]
    thrust = 0.0
    for i in range(4):
        thrust += kf * x[X_W + i] * x[X_W + i]
    vn = x[X_VEL]
    ve = x[X_VEL + 1]
    vd = x[X_VEL + 2]
    inv_m = p[P_INV_MASS]
    dn = -p[P_DX] * vn * abs(vn) * inv_m
    de = -p[P_DY] * ve * abs(ve) * inv_m
    dd = -p[P_DZ] * vd * abs(vd) * inv_m
    # R^T d, R the body-to-NED rotation
    fx = cth * cpsi * dn + cth * spsi * de - sth * dd
    fy = (sphi * sth * cpsi - cphi * spsi) * dn + (sphi * sth * spsi + cphi * cpsi) * de + sphi * cth * dd
    fz = (cphi * sth * cpsi + sphi * spsi) * dn + (cphi * sth * spsi - sphi * cpsi) * de + cphi * cth * dd
    out[T_ACC_X] = fx + p[P_N_ACC] * noise[NZ_ACC]
    out[T_ACC_Y] = fy + p[P_N_ACC] * noise[NZ_ACC + 1]
    out[T_ACC_Z] = fz - thrust * inv_m + p[P_N_ACC] * noise[NZ_ACC + 2]
    # attitude outputs; the pitch goes through the sensor-fault chain
    y = theta + p[P_N_PITCH] * noise[NZ_PITCH]
    out[T_PITCH_MEAS] = apply_faults(y, k, faults, fault_state)
    out[T_ROLL_MEAS] = phi + p[P_N_RY] * noise[NZ_ROLL]
    out[T_YAW_MEAS] = psi + p[P_N_RY] * noise[NZ_YAW]
    out[T_ALT_MEAS] = -x[X_POS + 2] + p[P_N_ALT] * noise[NZ_ALT]
    out[T_TIME] = t
    out[T_REF] = schedule_value(refs, n_refs, t, 0.0)
    out[T_U_APPLIED] = fw[FW_U_PITCH]
    out[T_PITCH_TRUE] = theta
    out[T_ROLL_TRUE] = phi
    out[T_YAW_TRUE] = psi
    out[T_PITCH_RATE_TRUE] = dtheta
    out[T_ALT_TRUE] = -x[X_POS + 2]


@njit(cache=True, nogil=True, error_model="numpy")
def mixer(fw, p, thrust, u_roll, u_pitch, u_yaw):  # pragma: no cover - compiled
    """Nominal X mixer: (U1..U4) -> rotor commands in fw; returns realised moments.

    Rotor forces are clipped to the speed limits; the LESOs are fed the
    moments the clipped commands actually produce (anti-windup).
    """
    kf = p[P_KF_N]
    d = p[P_ARM_N]
    c = p[P_KM_N] / kf  # yaw torque per unit thrust
    r = u_roll / d
    q = u_pitch / d
    y = u_yaw / c
    f1 = 0.25 * (thrust - r + q - y)
    f2 = 0.25 * (thrust + r + q + y)
    f3 = 0.25 * (thrust + r - q - y)
    f4 = 0.25 * (thrust - r - q + y)
    fmin = kf * p[P_WMIN] * p[P_WMIN]
    fmax = kf * p[P_WMAX] * p[P_WMAX]
    f1 = min(max(f1, fmin), fmax)
    f2 = min(max(f2, fmin), fmax)
    f3 = min(max(f3, fmin), fmax)
    f4 = min(max(f4, fmin), fmax)
    fw[FW_WCMD] = math.sqrt(f1 / kf)
    fw[FW_WCMD + 1] = math.sqrt(f2 / kf)
    fw[FW_WCMD + 2] = math.sqrt(f3 / kf)
    fw[FW_WCMD + 3] = math.sqrt(f4 / kf)
    fw[FW_U_ROLL] = d * (-f1 + f2 + f3 - f4)
    fw[FW_U_PITCH] = d * (f1 + f2 - f3 - f4)
    fw[FW_U_YAW] = c * (-f1 + f2 - f3 + f4)
    return f1 + f2 + f3 + f4


@njit(cache=True, nogil=True, error_model="numpy")
def actuator_model(a, u, p, dt_s):  # pragma: no cover - compiled
    """Nominal rotor model of Eq. 3 applied to a commanded control, in place.

    ``a`` holds (value, rate). Returns the modelled value, what the LESO is
    fed as the applied control.
    """
    if p[P_ACT_ON] == 0.0:
        a[0] = u
        a[1] = 0.0
        return u
    return second_order_lag_update(a, u, p[P_ACT_WN], p[P_ACT_ZETA], dt_s)


@njit(cache=True, nogil=True, error_model="numpy")
def vehicle_actuate(k, x, fw, p, refs, n_refs, gusts, n_gusts, ext_value, ext_stamp_s, out, work):  # pragma: no cover - compiled
    """Phases 2-4 of step k: external-pitch hook, firmware, plant integration.

    ``ext_stamp_s`` is the sample time the external pitch refers to, NaN when
    this step brings none; the last value received is kept and used while
    t_k - stamp <= the timeout (and not from the future).
    """
    dt = p[P_DT]
    t = k * dt
    # --- hook: the companion's theta_AFTC (Eq. 25) ---
    if not math.isnan(ext_stamp_s):
        fw[FW_EXT_VALUE] = ext_value
        fw[FW_EXT_STAMP] = ext_stamp_s
    age = t - fw[FW_EXT_STAMP]
    use_ext = (not math.isnan(fw[FW_EXT_STAMP])) and age <= p[P_EXT_TIMEOUT] + 1e-9 and age >= -1e-9
    y_pitch = fw[FW_EXT_VALUE] if use_ext else out[T_PITCH_MEAS]
    # --- pitch: TD (Eq. 9) + LESO (Eq. 8) + LADRC (Eq. 11) ---
    r = out[T_REF]  # written by vehicle_sense
    td = fw[FW_TD : FW_TD + 2]
    td_update(td, r, dt, p[P_TD_SPEED])
    z_p = fw[FW_LESO_PITCH : FW_LESO_PITCH + 3]
    b0_pitch = p[P_B0_PITCH]
    gust = schedule_sum(gusts, n_gusts, t)
    # the total disturbance the pitch LESO should see (Eq. 6-7): f = theta'' - b0 u
    out[T_DIST_TRUE] = pitch_accel(x, gust, p) - b0_pitch * fw[FW_U_PITCH]
    leso3_update(z_p, y_pitch, fw[FW_U_PITCH], dt, p[P_PITCH_B1], p[P_PITCH_B2], p[P_PITCH_B3], b0_pitch)
    u_pitch = ladrc_control(td[0], td[1], z_p, p[P_PITCH_KP], p[P_PITCH_KD], b0_pitch)
    # --- roll and yaw held at zero by the same LADRC structure ---
    z_r = fw[FW_LESO_ROLL : FW_LESO_ROLL + 3]
    b0_roll = p[P_B0_ROLL]
    leso3_update(z_r, out[T_ROLL_MEAS], fw[FW_U_ROLL], dt, p[P_ROLL_B1], p[P_ROLL_B2], p[P_ROLL_B3], b0_roll)
    u_roll = ladrc_control(0.0, 0.0, z_r, p[P_ROLL_KP], p[P_ROLL_KD], b0_roll)
    z_y = fw[FW_LESO_YAW : FW_LESO_YAW + 3]
    b0_yaw = p[P_B0_YAW]
    leso3_update(z_y, out[T_YAW_MEAS], fw[FW_U_YAW], dt, p[P_YAW_B1], p[P_YAW_B2], p[P_YAW_B3], b0_yaw)
    u_yaw = ladrc_control(0.0, 0.0, z_y, p[P_YAW_KP], p[P_YAW_KD], b0_yaw)
    # --- altitude held at zero: u is the vertical force above hover, b0 = 1/m ---
    z_a = fw[FW_LESO_ALT : FW_LESO_ALT + 3]
    b0_alt = p[P_B0_ALT]
    leso3_update(z_a, out[T_ALT_MEAS], fw[FW_U_ALT], dt, p[P_ALT_B1], p[P_ALT_B2], p[P_ALT_B3], b0_alt)
    u_alt = ladrc_control(0.0, 0.0, z_a, p[P_ALT_KP], p[P_ALT_KD], b0_alt)
    tilt = math.cos(out[T_ROLL_MEAS]) * math.cos(y_pitch)
    tilt = max(tilt, 0.5)
    thrust_cmd = (p[P_MASS_N] * p[P_G] + u_alt) / tilt
    thrust = mixer(fw, p, thrust_cmd, u_roll, u_pitch, u_yaw)
    # what the LESOs take as the applied control next step: the realised
    # (clipped) commands, through the nominal rotor lag when enabled
    fw[FW_U_PITCH] = actuator_model(fw[FW_ACT : FW_ACT + 2], fw[FW_U_PITCH], p, dt)
    fw[FW_U_ROLL] = actuator_model(fw[FW_ACT + 2 : FW_ACT + 4], fw[FW_U_ROLL], p, dt)
    fw[FW_U_YAW] = actuator_model(fw[FW_ACT + 4 : FW_ACT + 6], fw[FW_U_YAW], p, dt)
    fw[FW_U_ALT] = actuator_model(fw[FW_ACT + 6 : FW_ACT + 8], thrust * tilt - p[P_MASS_N] * p[P_G], p, dt)
    # --- integrate the plant over dt ---
    rk4_step(x, fw[FW_WCMD : FW_WCMD + 4], gust, p, dt, work)
    # --- record ---
    out[T_PITCH_FEEDBACK] = y_pitch
    out[T_REF_TD] = td[0]
    out[T_REF_TD_RATE] = td[1]
    out[T_U_PITCH] = fw[FW_U_PITCH]
    out[T_Z1] = z_p[0]
    out[T_Z2] = z_p[1]
    out[T_Z3] = z_p[2]
    out[T_GUST] = gust
    out[T_EXT_USED] = 1.0 if use_ext else 0.0
    for i in range(4):
        out[T_ROTOR_CMD + i] = fw[FW_WCMD + i]


@njit(cache=True, nogil=True, error_model="numpy")
def run_one(x, fw, sens, p, faults, fault_state, refs, n_refs, gusts, n_gusts, noise, trace):  # pragma: no cover - compiled
    """Advance one scenario over all rows of ``trace`` with no external pitch."""
    work = np.empty((5, x.shape[0]))
    for k in range(trace.shape[0]):
        row = trace[k]
        vehicle_sense(k, x, fw, sens, faults, fault_state, p, refs, n_refs, noise[k], row)
        vehicle_actuate(k, x, fw, p, refs, n_refs, gusts, n_gusts, 0.0, np.nan, row, work)


@njit(cache=True, parallel=True, error_model="numpy")
def run_batch_kernel(x, fw, sens, p, faults, fault_state, refs, n_refs, gusts, n_gusts, noise, trace):  # pragma: no cover - compiled
    """Advance N independent scenarios (leading axis) in parallel, each as :func:`run_one`."""
    for i in prange(x.shape[0]):
        run_one(x[i], fw[i], sens[i], p[i], faults[i], fault_state[i], refs[i], n_refs[i], gusts[i], n_gusts[i], noise[i], trace[i])
