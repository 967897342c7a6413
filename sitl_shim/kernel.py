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

**The px4 sensing profile** (:func:`px4_sense` replaces phase 1): the IMU samples gyro
and accelerometer with white noise, vibration and biases at every step; the attitude
estimator of :mod:`aftc_companion.core.estimator` runs on them; on the steps that publish a sample
(at ``rate_hz``, the schedule is an input) the IMU sample integrated since the previous one
and the estimate, its pitch through the fault chain, become the published sample. The
firmware flies on the newest sample carried forward by the estimate's own change since it
(PX4's attitude controller runs on each vehicle_attitude, its rate loop on the gyro in
between); the external pitch likewise. A hover turbulence moment acts on pitch and roll.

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
from aftc_companion.core.estimator import N_E, estimator_update, quaternion_euler
from sitl_shim.imu_selection import N_V, V_FLAGS, accumulate_errors, faulty_imu, inconsistency, validator_confidence, validator_put, vote
from sitl_shim.px4_control import N_LP, attitude_rate_setpoint, euler_quaternion, lowpass2p, lowpass2p_reset, rate_torque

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
P_PROFILE = 63  # 0: paper, 1: px4
# px4 profile: raw white-noise sd of gyro and accelerometer; vibration AR(2) coefficients and
# input gains; turbulence and aiding first-order (phi, input gain); estimator weights; the
# heading noise; the attitude publication latency
P_X_GYRO_WN, P_X_ACC_WN, P_X_VIB_A1, P_X_VIB_A2, P_X_GYRO_VIB, P_X_ACC_VIB_XY, P_X_ACC_VIB_Z = range(64, 71)
P_X_TURB_PHI, P_X_TURB_G, P_X_AID_PHI, P_X_AID_G = range(71, 75)
P_X_W_ACC, P_X_W_MAG, P_X_W_BIAS, P_X_BIAS_MAX, P_X_SPIN_MAX, P_X_HEAD_NOISE, P_X_LATENCY = range(75, 82)
# px4 profile's firmware (sitl_shim.px4_control), three entries (roll, pitch, yaw) each unless
# noted: MC_*_P; the rate limits (rad/s); MC_YAW_WEIGHT (one); the rate loop's P, I, D (times
# MC_*RATE_K) and integrator limits; the moment of a unit torque setpoint (N m); the gyro's
# and the angular acceleration's low-pass coefficients (N_LP each)
P_MC_ATT_P, P_MC_RATE_MAX, P_MC_YAW_W = 82, 85, 88
P_MC_RATE_P, P_MC_RATE_I, P_MC_RATE_D, P_MC_INT_LIM, P_MC_TORQUE_NM = 89, 92, 95, 98, 101
P_MC_LP_GYRO = 104
P_MC_LP_DGYRO = P_MC_LP_GYRO + N_LP
# px4 profile's IMUs (sitl_shim.imu_selection): how many; the DataValidator's timeout (s) and
# its run of equal axis values; the EKF2 selector's EKF2_SEL_IMU_RAT (rad/s), _ANG (rad), _ACC
# (m/s^2), _VEL (m/s); the voter's priority of each IMU (3)
P_N_IMUS = P_MC_LP_DGYRO + N_LP
P_DV_TIMEOUT, P_DV_EQUAL = P_N_IMUS + 1, P_N_IMUS + 2
P_SEL_RAT, P_SEL_ANG, P_SEL_ACC, P_SEL_VEL = P_N_IMUS + 3, P_N_IMUS + 4, P_N_IMUS + 5, P_N_IMUS + 6
P_IMU_PRIO = P_N_IMUS + 7
N_PARAMS = P_IMU_PRIO + 3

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
# px4 profile: hover turbulence moments on pitch and roll (N m), set by px4_sense; the
# estimate's pitch and the time of the newest published sample; the estimate's pitch at the
# sample the external pitch refers to
FW_TURB = 32
FW_PUB_EST, FW_PUB_TIME, FW_EXT_EST = 34, 35, 36
# px4 profile's firmware: rate integrators (3), the allocator's saturation of last step (3:
# +1, -1 or 0), the gyro's and the angular acceleration's low-pass delays (2 per axis), the
# previous bias-corrected gyro (3)
FW_MC_INT, FW_MC_SAT, FW_MC_GLP, FW_MC_DLP, FW_MC_GPREV = 37, 40, 43, 49, 55
# px4 profile: the estimate's roll and yaw at the newest published sample (as FW_PUB_EST's pitch)
FW_PUB_EST_ROLL, FW_PUB_EST_YAW = 58, 59
N_FW = 60

# --- sensor state -------------------------------------------------------------
S_GYRO_BIAS = 0
N_S = 3
# px4 profile, after the paper's (whose S_GYRO_BIAS it leaves unused): estimator (quaternion,
# bias correction), the estimator's accelerometer bias, aiding error, turbulence, previous
# velocity, the published sample (pitch, roll, yaw, gyro, accelerometer, attitude time), the
# true body rates and specific force of the previous step, the selected gyro's and
# accelerometer's IMU, the time of the previous IMU sample; then one block per IMU
S_EST = 3
S_ACC_BIAS_EST = S_EST + N_E
S_AID = S_ACC_BIAS_EST + 3
S_TURB = S_AID + 3
S_VPREV = S_TURB + 2
S_PUB = S_VPREV + 3
PUB_PITCH, PUB_ROLL, PUB_YAW, PUB_GYRO, PUB_ACC, PUB_ATT_TIME = 0, 1, 2, 3, 6, 9
S_RATE_PREV = S_PUB + 10  # the body rates and specific force of the previous step
S_FORCE_PREV = S_RATE_PREV + 3
S_SEL_GYRO, S_SEL_ACC, S_SEL_TPREV = S_FORCE_PREV + 3, S_FORCE_PREV + 4, S_FORCE_PREV + 5
S_SEL_GFAULTY, S_SEL_AFAULTY = S_FORCE_PREV + 6, S_FORCE_PREV + 7  # the EKF2 selector's newest verdicts
S_IMU = S_FORCE_PREV + 8
# an IMU's block: gyro and accelerometer bias (3 each), the biases learnt on the ground (what the
# estimator starts from when it flies on this IMU), vibration filters (two lags per axis, gyro
# then accelerometer), the integrator's sums and count, the newest integrated sample (gyro,
# accelerometer), the newest raw sample (gyro, accelerometer: held while the IMU is off), the
# gyro's and the accelerometer's validator (imu_selection.N_V each), the inconsistency filters
# (3 each), the EKF2 selector's accumulated errors (gyro, accelerometer), off flags (gyro, accelerometer)
SI_GBIAS, SI_ABIAS, SI_GBIAS_LEARNT, SI_ABIAS_LEARNT = 0, 3, 6, 9
SI_GVIB, SI_AVIB = 12, 18
SI_GSUM, SI_ASUM, SI_NSUM = 24, 27, 30
SI_GPUB, SI_APUB = 31, 34
SI_GRAW, SI_ARAW = 37, 40
SI_VG = 43
SI_VA = SI_VG + N_V
SI_GDIFF = SI_VA + N_V
SI_ADIFF = SI_GDIFF + 3
SI_GERR, SI_AERR = SI_ADIFF + 3, SI_ADIFF + 4
SI_GOFF, SI_AOFF = SI_ADIFF + 5, SI_ADIFF + 6
N_SI = SI_ADIFF + 7
MAX_IMUS = 3
N_S_PX4 = S_IMU + MAX_IMUS * N_SI

# --- noise channels, standard normal draws per step --------------------------
NZ_PITCH, NZ_ROLL, NZ_YAW, NZ_GYRO, NZ_GYRO_WALK, NZ_ACC, NZ_ALT = 0, 1, 2, 3, 6, 9, 12
N_NOISE = 13
# px4 profile, after the paper's (it reads NZ_YAW as the heading noise and leaves NZ_PITCH,
# NZ_ROLL unused): vibration drives of gyro and accelerometer, aiding error, turbulence
NZ_GYRO_VIB, NZ_ACC_VIB, NZ_AID, NZ_TURB = 13, 16, 19, 22
N_NOISE_PX4 = 24  # with one IMU; each further IMU draws its own gyro white noise, bias walk,
# accelerometer white noise, gyro and accelerometer vibration (3 each) after these
NZ_PER_IMU = 15

# --- fault table columns and kinds ----------------------------------------------
# a row: kind, SI size, onset step, sensor code (core.faults.SENSORS: 0 pitch, 1 roll, 2 yaw,
# 3-5 gyro x-z, 6-8 accelerometer x-z), IMU index. A table of 3 columns is all pitch faults.
F_KIND, F_SIZE, F_ONSET_STEP, F_SENSOR, F_IMU = 0, 1, 2, 3, 4
N_F = 5
KIND_NONE, KIND_HARD_OVER, KIND_STUCK, KIND_SLOW_VARYING, KIND_OUTLIER = 0, 1, 2, 3, 4
KIND_NOISE, KIND_DRIFT = 6, 7  # core.fault_kind's values; 5 (unknown) is never injected
SENSOR_PITCH, SENSOR_ROLL, SENSOR_YAW, SENSOR_GYRO, SENSOR_ACCEL = 0, 1, 2, 3, 6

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
# px4 profile only, appended (the paper trace keeps exactly its N_TRACE columns)
T_PUBLISHED = N_TRACE  # 1 on a step that publishes a sample
T_ROLL_EST, T_PITCH_EST, T_YAW_EST = N_TRACE + 1, N_TRACE + 2, N_TRACE + 3  # the estimate at every step, before the fault chain
T_GYRO_RAW = N_TRACE + 4  # the 1 kHz IMU the estimator reads (3 + 3)
T_ACC_RAW = N_TRACE + 7
T_BIAS_EST = N_TRACE + 10  # the estimator's gyro bias (3)
T_TURB_PITCH, T_TURB_ROLL = N_TRACE + 13, N_TRACE + 14
T_ATT_TIME = N_TRACE + 15  # publication time of the published estimate (s)
T_REF_ROLL = N_TRACE + 16  # the roll setpoint (rad)
T_RATE_SP = N_TRACE + 17  # PX4's rate setpoint (3, rad/s), its filtered gyro (3), its normalised torque setpoint (3)
T_RATE_FILT = N_TRACE + 20
T_TORQUE_SP = N_TRACE + 23
T_ACCEL_FILT = N_TRACE + 26  # its filtered angular acceleration (3, rad/s^2), the D term's input
# the IMUs: each one's newest integrated sample (gyro 3, accelerometer 3; SCALED_IMU, _IMU2,
# _IMU3), the selected gyro's and accelerometer's IMU, each IMU's gyro and accelerometer
# validator flags, the EKF2 selector's accumulated errors (gyro rad, accelerometer m/s), the IMU
# whose gyro / accelerometer failed over on this step (-1: none), the selector's verdict on the
# gyros / accelerometers (an IMU, -2: a fault of unknown IMU, -1: none)
T_IMU_PUB = N_TRACE + 29
T_SEL_GYRO, T_SEL_ACC = N_TRACE + 47, N_TRACE + 48
T_GYRO_FLAGS, T_ACC_FLAGS = N_TRACE + 49, N_TRACE + 52
T_GYRO_ERR, T_ACC_ERR = N_TRACE + 55, N_TRACE + 58
T_GYRO_FAILOVER, T_ACC_FAILOVER = N_TRACE + 61, N_TRACE + 62
T_GYRO_FAULTY, T_ACC_FAULTY = N_TRACE + 63, N_TRACE + 64
N_TRACE_PX4 = N_TRACE + 65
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
TRACE_NAMES_PX4 = TRACE_NAMES + (
    "published",
    "roll_est_rad",
    "pitch_est_rad",
    "yaw_est_rad",
    "gyro_raw_x_rad_s",
    "gyro_raw_y_rad_s",
    "gyro_raw_z_rad_s",
    "accel_raw_x_m_s2",
    "accel_raw_y_m_s2",
    "accel_raw_z_m_s2",
    "gyro_bias_est_x_rad_s",
    "gyro_bias_est_y_rad_s",
    "gyro_bias_est_z_rad_s",
    "turbulence_pitch_nm",
    "turbulence_roll_nm",
    "attitude_time_s",
    "reference_roll_rad",
    "rate_sp_x_rad_s",
    "rate_sp_y_rad_s",
    "rate_sp_z_rad_s",
    "rate_filtered_x_rad_s",
    "rate_filtered_y_rad_s",
    "rate_filtered_z_rad_s",
    "torque_sp_x",
    "torque_sp_y",
    "torque_sp_z",
    "angular_accel_filtered_x_rad_s2",
    "angular_accel_filtered_y_rad_s2",
    "angular_accel_filtered_z_rad_s2",
    *(f"imu{i}_{c}" for i in range(3) for c in ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "accel_x_m_s2", "accel_y_m_s2", "accel_z_m_s2")),
    "selected_gyro_imu",
    "selected_accel_imu",
    "imu0_gyro_flags", "imu1_gyro_flags", "imu2_gyro_flags",
    "imu0_accel_flags", "imu1_accel_flags", "imu2_accel_flags",
    "imu0_gyro_error_rad", "imu1_gyro_error_rad", "imu2_gyro_error_rad",
    "imu0_accel_error_m_s", "imu1_accel_error_m_s", "imu2_accel_error_m_s",
    "gyro_failover_imu",
    "accel_failover_imu",
    "gyro_faulty_imu",
    "accel_faulty_imu",
)
assert len(TRACE_NAMES_PX4) == N_TRACE_PX4


@njit(cache=True, nogil=True, error_model="numpy")
def plant_rhs(x, wcmd, gust_nm, roll_nm, p, dx):  # pragma: no cover - compiled
    """Right-hand side of Eq. 1-3: dx = f(x, w_cmd, gust); ``gust_nm`` and ``roll_nm`` are external pitch and roll moments."""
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
    dx[X_RATE] = ((jy - jz) * dtheta * dpsi + jr * dtheta * omega_r + u_roll + roll_nm) * inv_jx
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
def rk4_step(x, wcmd, gust_nm, roll_nm, p, dt_s, work):  # pragma: no cover - compiled
    """Classical fourth-order Runge-Kutta step, inputs held over dt (in place)."""
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
    n = x.shape[0]
    plant_rhs(x, wcmd, gust_nm, roll_nm, p, k1)
    for j in range(n):
        xt[j] = x[j] + 0.5 * dt_s * k1[j]
    plant_rhs(xt, wcmd, gust_nm, roll_nm, p, k2)
    for j in range(n):
        xt[j] = x[j] + 0.5 * dt_s * k2[j]
    plant_rhs(xt, wcmd, gust_nm, roll_nm, p, k3)
    for j in range(n):
        xt[j] = x[j] + dt_s * k3[j]
    plant_rhs(xt, wcmd, gust_nm, roll_nm, p, k4)
    for j in range(n):
        x[j] = x[j] + dt_s / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@njit(cache=True, nogil=True, error_model="numpy")
def apply_faults(y, k, faults, fault_state, sampled, sensor=SENSOR_PITCH, noise=0.0, dt=0.0, imu=0):  # pragma: no cover - compiled
    """Eq. 13-14: pass sensor ``sensor``'s output through its active faults, in onset order.

    ``sampled``: the output is a published sample that not every step carries (the px4
    profile); the outlier then hits the first sample at or after its onset (its
    ``fault_state`` marks it done), rather than the onset step. The IMU's own kinds need
    the output's white-noise part ``noise`` (a noise gain multiplies it) and the step ``dt``
    (a drift grows by its rate times the time since onset); an IMU channel's faults are those
    of its IMU ``imu``.
    """
    tagged = faults.shape[1] > F_SENSOR
    for i in range(faults.shape[0]):
        kind = int(faults[i, F_KIND])
        onset = faults[i, F_ONSET_STEP]
        if kind == KIND_NONE or k < onset:
            continue
        if tagged:
            if int(faults[i, F_SENSOR]) != sensor or int(faults[i, F_IMU]) != imu:
                continue
        elif sensor != SENSOR_PITCH:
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
            if sampled:
                if math.isnan(fault_state[i]):
                    fault_state[i] = 1.0
                    y = y + size  # Eq. 14, delta_o(t_f): the first published sample
            elif k == onset:
                y = y + size  # Eq. 14, delta_o(t_f): one-sample impulse
        elif kind == KIND_NOISE:
            y = y + (size - 1.0) * noise  # the white noise's sd times the gain
        elif kind == KIND_DRIFT:
            y = y + size * (k - onset) * dt  # a bias growing at the rate from the onset step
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
def schedule_column(table, count, t_s, col, initial):  # pragma: no cover - compiled
    """Column ``col`` of a piecewise-constant schedule whose rows are (t_s, values...); ``initial`` if it has no such column."""
    if table.shape[1] <= col:
        return initial
    v = initial
    for i in range(count):
        if t_s + 1e-12 >= table[i, 0]:
            v = table[i, col]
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
def body_rates_and_force(x, p):  # pragma: no cover - compiled
    """True body rates (p, q, r from the Euler rates, ZYX kinematics) and specific force in FRD axes.

    The specific force is thrust along body -z plus the drag of Eq. 1 rotated into the body
    (R^T d, R the body-to-NED rotation): what an ideal gyro and accelerometer read.
    """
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
    rate_p = dphi - dpsi * sth
    rate_q = dtheta * cphi + dpsi * cth * sphi
    rate_r = -dtheta * sphi + dpsi * cth * cphi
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
    fx = cth * cpsi * dn + cth * spsi * de - sth * dd
    fy = (sphi * sth * cpsi - cphi * spsi) * dn + (sphi * sth * spsi + cphi * cpsi) * de + sphi * cth * dd
    fz = (cphi * sth * cpsi + sphi * spsi) * dn + (cphi * sth * spsi - sphi * cpsi) * de + cphi * cth * dd
    return rate_p, rate_q, rate_r, fx, fy, fz - thrust * inv_m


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
    dtheta = x[X_RATE + 1]
    # gyro bias random walk
    for a in range(3):
        sens[S_GYRO_BIAS + a] += p[P_N_GYRO_WALK] * noise[NZ_GYRO_WALK + a]
    rate_p, rate_q, rate_r, fx, fy, fz = body_rates_and_force(x, p)
    # the IMU, each channel through its faults (the companion's witness reads the gyro)
    rates = (rate_p, rate_q, rate_r)
    force = (fx, fy, fz)
    for a in range(3):
        wn = p[P_N_GYRO] * noise[NZ_GYRO + a]
        out[T_GYRO_X + a] = apply_faults(rates[a] + sens[S_GYRO_BIAS + a] + wn, k, faults, fault_state, False, SENSOR_GYRO + a, wn, dt)
    for a in range(3):
        wn = p[P_N_ACC] * noise[NZ_ACC + a]
        out[T_ACC_X + a] = apply_faults(force[a] + wn, k, faults, fault_state, False, SENSOR_ACCEL + a, wn, dt)
    # attitude outputs, each through the sensor-fault chain (the paper's: the pitch)
    y = theta + p[P_N_PITCH] * noise[NZ_PITCH]
    out[T_PITCH_MEAS] = apply_faults(y, k, faults, fault_state, False)
    out[T_ROLL_MEAS] = apply_faults(phi + p[P_N_RY] * noise[NZ_ROLL], k, faults, fault_state, False, SENSOR_ROLL)
    out[T_YAW_MEAS] = apply_faults(psi + p[P_N_RY] * noise[NZ_YAW], k, faults, fault_state, False, SENSOR_YAW)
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
def _first_order(state, i, phi, gain, n):  # pragma: no cover - compiled
    """Advance the first-order (Ornstein-Uhlenbeck) process ``state[i]`` by one step; returns it."""
    state[i] = phi * state[i] + gain * n
    return state[i]


@njit(cache=True, nogil=True, error_model="numpy")
def _resonance(state, i, a1, a2, gain, n):  # pragma: no cover - compiled
    """Advance the AR(2) resonance held in ``state[i:i+2]`` (newest first) by one step; returns it."""
    v = a1 * state[i] + a2 * state[i + 1] + gain * n
    state[i + 1] = state[i]
    state[i] = v
    return v


@njit(cache=True, nogil=True, error_model="numpy")
def _imu_noise(i):  # pragma: no cover - compiled
    """Columns of IMU i's draws in a px4 noise row: gyro white noise, bias walk, accelerometer white noise, gyro and accelerometer vibration."""
    if i == 0:
        return NZ_GYRO, NZ_GYRO_WALK, NZ_ACC, NZ_GYRO_VIB, NZ_ACC_VIB
    b = N_NOISE_PX4 + (i - 1) * NZ_PER_IMU
    return b, b + 3, b + 6, b + 9, b + 12


@njit(cache=True, nogil=True, error_model="numpy")
def _sense_imu(i, k, sens, faults, fault_state, p, noise, rates, force, dt):  # pragma: no cover - compiled
    """IMU i's 1 kHz raw sample (gyro, accelerometer, through their faults) into its block; summed unless off."""
    b = S_IMU + i * N_SI
    nz_g, nz_walk, nz_a, nz_gvib, nz_avib = _imu_noise(i)
    a1 = p[P_X_VIB_A1]
    a2 = p[P_X_VIB_A2]
    for a in range(3):
        sens[b + SI_GBIAS + a] += p[P_N_GYRO_WALK] * noise[nz_walk + a]
        vib = _resonance(sens, b + SI_GVIB + 2 * a, a1, a2, p[P_X_GYRO_VIB], noise[nz_gvib + a])
        wn = p[P_X_GYRO_WN] * noise[nz_g + a]
        g = apply_faults(rates[a] + sens[b + SI_GBIAS + a] + wn + vib, k, faults, fault_state, False, SENSOR_GYRO + a, wn, dt, i)
        vib = _resonance(sens, b + SI_AVIB + 2 * a, a1, a2, p[P_X_ACC_VIB_XY] if a < 2 else p[P_X_ACC_VIB_Z], noise[nz_avib + a])
        wn = p[P_X_ACC_WN] * noise[nz_a + a]
        f = apply_faults(force[a] + sens[b + SI_ABIAS + a] + wn + vib, k, faults, fault_state, False, SENSOR_ACCEL + a, wn, dt, i)
        if sens[b + SI_GOFF] == 0.0:  # an IMU that is off gives nothing new: its consumers keep the last sample
            sens[b + SI_GRAW + a] = g
            sens[b + SI_GSUM + a] += g
        if sens[b + SI_AOFF] == 0.0:
            sens[b + SI_ARAW + a] = f
            sens[b + SI_ASUM + a] += f
    sens[b + SI_NSUM] += 1.0


@njit(cache=True, nogil=True, error_model="numpy")
def _select_imus(sens, p, t, out):  # pragma: no cover - compiled
    """On a published step: each IMU's integrated sample, its validators, the EKF2 selector's check, the vote.

    The selector's verdict is measured only (PX4's hardware default runs one estimator on the
    voted IMU, and no selector: :mod:`sitl_shim.imu_selection`).

    Returns (gyro IMU, accelerometer IMU) selected from the next step on; records the IMUs'
    samples, flags, accumulated errors, failovers and the selector's verdicts in ``out``.
    """
    n = int(p[P_N_IMUS])
    gsample = np.zeros(3 * MAX_IMUS)
    asample = np.zeros(3 * MAX_IMUS)
    for i in range(n):
        b = S_IMU + i * N_SI
        n_sum = sens[b + SI_NSUM]
        if sens[b + SI_GOFF] == 0.0:
            for a in range(3):
                sens[b + SI_GPUB + a] = sens[b + SI_GSUM + a] / n_sum
            validator_put(sens, b + SI_VG, t, sens[b + SI_GPUB], sens[b + SI_GPUB + 1], sens[b + SI_GPUB + 2])
        if sens[b + SI_AOFF] == 0.0:
            for a in range(3):
                sens[b + SI_APUB + a] = sens[b + SI_ASUM + a] / n_sum
            validator_put(sens, b + SI_VA, t, sens[b + SI_APUB], sens[b + SI_APUB + 1], sens[b + SI_APUB + 2])
        for a in range(3):
            sens[b + SI_GSUM + a] = 0.0
            sens[b + SI_ASUM + a] = 0.0
            gsample[3 * i + a] = sens[b + SI_GPUB + a]
            asample[3 * i + a] = sens[b + SI_APUB + a]
        sens[b + SI_NSUM] = 0.0
    # the EKF2 selector's IMU check on the inconsistency of each IMU with their mean
    step = t - sens[S_SEL_TPREV]
    sens[S_SEL_TPREV] = t
    g_faulty = -1
    a_faulty = -1
    if n >= 2:
        gdiff = np.empty(3 * n)
        adiff = np.empty(3 * n)
        gerr = np.empty(n)
        aerr = np.empty(n)
        for i in range(n):
            b = S_IMU + i * N_SI
            for a in range(3):
                gdiff[3 * i + a] = sens[b + SI_GDIFF + a]
                adiff[3 * i + a] = sens[b + SI_ADIFF + a]
            gerr[i] = sens[b + SI_GERR]
            aerr[i] = sens[b + SI_AERR]
        incons = np.empty(n)
        inconsistency(gsample, gdiff, n, incons)
        accumulate_errors(incons, gerr, n, p[P_SEL_RAT], step)
        inconsistency(asample, adiff, n, incons)
        accumulate_errors(incons, aerr, n, p[P_SEL_ACC], step)
        g_faulty = faulty_imu(gerr, n, p[P_SEL_ANG])
        a_faulty = faulty_imu(aerr, n, p[P_SEL_VEL])
        for i in range(n):
            b = S_IMU + i * N_SI
            for a in range(3):
                sens[b + SI_GDIFF + a] = gdiff[3 * i + a]
                sens[b + SI_ADIFF + a] = adiff[3 * i + a]
            sens[b + SI_GERR] = gerr[i]
            sens[b + SI_AERR] = aerr[i]
    # the voters: each validator's confidence now, then the best gyro and accelerometer
    for i in range(n):
        b = S_IMU + i * N_SI
        validator_confidence(sens, b + SI_VG, t, p[P_DV_TIMEOUT], p[P_DV_EQUAL])
        validator_confidence(sens, b + SI_VA, t, p[P_DV_TIMEOUT], p[P_DV_EQUAL])
    g_now = int(sens[S_SEL_GYRO])
    a_now = int(sens[S_SEL_ACC])
    g_best, g_failed = vote(sens, S_IMU + SI_VG, N_SI, n, g_now)
    a_best, a_failed = vote(sens, S_IMU + SI_VA, N_SI, n, a_now)
    if g_best != g_now or a_best != a_now:  # PX4 zeroes the inconsistency filters on a change of selection
        for i in range(n):
            b = S_IMU + i * N_SI
            for a in range(6):
                sens[b + SI_GDIFF + a] = 0.0
    sens[S_SEL_GFAULTY] = g_faulty
    sens[S_SEL_AFAULTY] = a_faulty
    out[T_GYRO_FAILOVER] = g_failed
    out[T_ACC_FAILOVER] = a_failed
    return g_best, a_best


@njit(cache=True, nogil=True, error_model="numpy")
def _record_imus(sens, p, out):  # pragma: no cover - compiled
    """The IMUs' state into the trace row, every step: samples, selection, flags, errors, verdicts (unused IMUs 0)."""
    n = int(p[P_N_IMUS])
    for i in range(MAX_IMUS):
        b = S_IMU + i * N_SI
        used = i < n
        for a in range(3):
            out[T_IMU_PUB + 6 * i + a] = sens[b + SI_GPUB + a] if used else 0.0
            out[T_IMU_PUB + 6 * i + 3 + a] = sens[b + SI_APUB + a] if used else 0.0
        out[T_GYRO_FLAGS + i] = sens[b + SI_VG + V_FLAGS] if used else 0.0
        out[T_ACC_FLAGS + i] = sens[b + SI_VA + V_FLAGS] if used else 0.0
        out[T_GYRO_ERR + i] = sens[b + SI_GERR] if used else 0.0
        out[T_ACC_ERR + i] = sens[b + SI_AERR] if used else 0.0
    out[T_SEL_GYRO] = sens[S_SEL_GYRO]
    out[T_SEL_ACC] = sens[S_SEL_ACC]
    out[T_GYRO_FAULTY] = sens[S_SEL_GFAULTY]
    out[T_ACC_FAULTY] = sens[S_SEL_AFAULTY]


@njit(cache=True, nogil=True, error_model="numpy")
def px4_sense(k, x, fw, sens, faults, fault_state, p, refs, n_refs, noise, published, out):  # pragma: no cover - compiled
    """Phase 1 of step k in the px4 profile: the IMUs, the estimator and, if ``published``, a new sample.

    Each of the one to three 1 kHz IMUs (gyro: rate + bias + white noise + vibration;
    accelerometer: specific force + bias + white noise + vibration; each channel through its
    own faults) is integrated since the previous published step (PX4's vehicle_imu). The
    attitude estimator (:func:`aftc_companion.core.estimator.estimator_update`) and the firmware's rate
    loop read the selected IMUs' raw samples (``T_GYRO_RAW``, ``T_ACC_RAW``). A published step
    turns the selected IMUs' integrated samples (PX4's sensor_combined) and the estimate (each
    angle through its fault chain, Eq. 13-14) into the published sample, and runs PX4's
    selection (:func:`_select_imus`): a change of IMU takes effect from the next step, the
    estimator then starting from the biases learnt for the new IMU. The attitude columns of the
    trace hold the newest published sample, which :func:`vehicle_actuate` carries forward by
    the estimate's change; the estimate at every step is in ``T_ROLL_EST`` .. ``T_YAW_EST``.
    """
    dt = p[P_DT]
    t = k * dt
    phi = x[X_EUL]
    theta = x[X_EUL + 1]
    psi = x[X_EUL + 2]
    dtheta = x[X_RATE + 1]
    # the truth over the step a raw sample closes, (t_{k-1}, t_k], as an IMU's delta angle and
    # delta velocity: the mean of the two ends (the first sample has no previous step)
    rate_p, rate_q, rate_r, fx, fy, fz = body_rates_and_force(x, p)
    rates = (rate_p, rate_q, rate_r)
    force = (fx, fy, fz)
    if k == 0:
        for a in range(3):
            sens[S_RATE_PREV + a] = rates[a]
            sens[S_FORCE_PREV + a] = force[a]
    mean_rates = (0.5 * (rates[0] + sens[S_RATE_PREV]), 0.5 * (rates[1] + sens[S_RATE_PREV + 1]), 0.5 * (rates[2] + sens[S_RATE_PREV + 2]))
    mean_force = (0.5 * (force[0] + sens[S_FORCE_PREV]), 0.5 * (force[1] + sens[S_FORCE_PREV + 1]), 0.5 * (force[2] + sens[S_FORCE_PREV + 2]))
    for a in range(3):
        sens[S_RATE_PREV + a] = rates[a]
        sens[S_FORCE_PREV + a] = force[a]
    for i in range(int(p[P_N_IMUS])):
        _sense_imu(i, k, sens, faults, fault_state, p, noise, mean_rates, mean_force, dt)
    bg = S_IMU + int(sens[S_SEL_GYRO]) * N_SI
    ba = S_IMU + int(sens[S_SEL_ACC]) * N_SI
    for a in range(3):
        out[T_GYRO_RAW + a] = sens[bg + SI_GRAW + a]
        out[T_ACC_RAW + a] = sens[ba + SI_ARAW + a]
    # velocity aiding: the motion acceleration over the same step, NED, with its error
    vn = x[X_VEL]
    ve = x[X_VEL + 1]
    vd = x[X_VEL + 2]
    aid_n = (vn - sens[S_VPREV]) / dt + _first_order(sens, S_AID, p[P_X_AID_PHI], p[P_X_AID_G], noise[NZ_AID])
    aid_e = (ve - sens[S_VPREV + 1]) / dt + _first_order(sens, S_AID + 1, p[P_X_AID_PHI], p[P_X_AID_G], noise[NZ_AID + 1])
    aid_d = (vd - sens[S_VPREV + 2]) / dt + _first_order(sens, S_AID + 2, p[P_X_AID_PHI], p[P_X_AID_G], noise[NZ_AID + 2])
    sens[S_VPREV] = vn
    sens[S_VPREV + 1] = ve
    sens[S_VPREV + 2] = vd
    # hover turbulence on pitch and roll, applied by vehicle_actuate
    fw[FW_TURB] = _first_order(sens, S_TURB, p[P_X_TURB_PHI], p[P_X_TURB_G], noise[NZ_TURB])
    fw[FW_TURB + 1] = _first_order(sens, S_TURB + 1, p[P_X_TURB_PHI], p[P_X_TURB_G], noise[NZ_TURB + 1])
    # the estimator on the selected IMUs' sample
    est = sens[S_EST : S_EST + N_E]
    estimator_update(
        est,
        out[T_GYRO_RAW], out[T_GYRO_RAW + 1], out[T_GYRO_RAW + 2],
        out[T_ACC_RAW] - sens[S_ACC_BIAS_EST], out[T_ACC_RAW + 1] - sens[S_ACC_BIAS_EST + 1], out[T_ACC_RAW + 2] - sens[S_ACC_BIAS_EST + 2],
        aid_n, aid_e, aid_d,
        psi + p[P_X_HEAD_NOISE] * noise[NZ_YAW],
        dt if k > 0 else 0.0,  # the first sample closes no step: the estimate starts there
        p[P_X_W_ACC], p[P_X_W_MAG], p[P_X_W_BIAS], p[P_X_BIAS_MAX], p[P_X_SPIN_MAX],
    )
    quaternion_euler(est, out[T_ROLL_EST : T_ROLL_EST + 3])
    for a in range(3):
        out[T_BIAS_EST + a] = -est[4 + a]  # the sensor's bias; PX4 keeps the correction, its negative
    pub = sens[S_PUB : S_PUB + 10]
    if published:
        g_best, a_best = _select_imus(sens, p, t, out)
        for a in range(3):
            pub[PUB_GYRO + a] = sens[bg + SI_GPUB + a]
            pub[PUB_ACC + a] = sens[ba + SI_APUB + a]
        pub[PUB_PITCH] = apply_faults(out[T_PITCH_EST], k, faults, fault_state, True)
        pub[PUB_ROLL] = apply_faults(out[T_ROLL_EST], k, faults, fault_state, True, SENSOR_ROLL)
        pub[PUB_YAW] = apply_faults(out[T_YAW_EST], k, faults, fault_state, True, SENSOR_YAW)
        pub[PUB_ATT_TIME] = t + p[P_X_LATENCY]
        fw[FW_PUB_EST] = out[T_PITCH_EST]
        fw[FW_PUB_EST_ROLL] = out[T_ROLL_EST]
        fw[FW_PUB_EST_YAW] = out[T_YAW_EST]
        fw[FW_PUB_TIME] = t
        if g_best != int(sens[S_SEL_GYRO]):  # the estimator flies the new gyro with the bias learnt for it
            for a in range(3):
                est[4 + a] = -sens[S_IMU + g_best * N_SI + SI_GBIAS_LEARNT + a]
            sens[S_SEL_GYRO] = g_best
        if a_best != int(sens[S_SEL_ACC]):
            for a in range(3):
                sens[S_ACC_BIAS_EST + a] = sens[S_IMU + a_best * N_SI + SI_ABIAS_LEARNT + a]
            sens[S_SEL_ACC] = a_best
    else:
        out[T_GYRO_FAILOVER] = -1.0
        out[T_ACC_FAILOVER] = -1.0
    _record_imus(sens, p, out)
    out[T_PITCH_MEAS] = pub[PUB_PITCH]
    out[T_ROLL_MEAS] = pub[PUB_ROLL]
    out[T_YAW_MEAS] = pub[PUB_YAW]
    for a in range(3):
        out[T_GYRO_X + a] = pub[PUB_GYRO + a]
        out[T_ACC_X + a] = pub[PUB_ACC + a]
    out[T_ATT_TIME] = pub[PUB_ATT_TIME]
    out[T_REF_ROLL] = schedule_column(refs, n_refs, t, 2, 0.0)
    out[T_PUBLISHED] = 1.0 if published else 0.0
    out[T_TURB_PITCH] = fw[FW_TURB]
    out[T_TURB_ROLL] = fw[FW_TURB + 1]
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
def px4_firmware(k, fw, p, out, y_roll, y_pitch, y_yaw, dt):  # pragma: no cover - compiled
    """The px4 profile's attitude and rate loops for step k (:mod:`sitl_shim.px4_control`).

    Flies the attitude ``y_*`` (rad) to the setpoint of the trace row (``T_REF`` pitch,
    ``T_REF_ROLL`` roll, heading 0) on the bias-corrected 1 kHz gyro (the raw IMU minus the
    estimator's bias) through PX4's gyro filters; returns the roll, pitch and yaw moments
    (N m) of the normalised torque setpoint, which the trace row records with the rate
    setpoint, the filtered gyro and angular acceleration.
    """
    for a in range(3):
        g = out[T_GYRO_RAW + a] - out[T_BIAS_EST + a]
        if k == 0:
            lowpass2p_reset(fw, FW_MC_GLP + 2 * a, g, p, P_MC_LP_GYRO)
            lowpass2p_reset(fw, FW_MC_DLP + 2 * a, 0.0, p, P_MC_LP_DGYRO)
            fw[FW_MC_GPREV + a] = g
        accel = (g - fw[FW_MC_GPREV + a]) / dt
        fw[FW_MC_GPREV + a] = g
        out[T_RATE_FILT + a] = lowpass2p(fw, FW_MC_GLP + 2 * a, g, p, P_MC_LP_GYRO)
        out[T_ACCEL_FILT + a] = lowpass2p(fw, FW_MC_DLP + 2 * a, accel, p, P_MC_LP_DGYRO)
    q = euler_quaternion(y_roll, y_pitch, y_yaw)
    qd = euler_quaternion(out[T_REF_ROLL], out[T_REF], 0.0)
    attitude_rate_setpoint(q, qd, p, P_MC_ATT_P, P_MC_RATE_MAX, P_MC_YAW_W, out[T_RATE_SP : T_RATE_SP + 3])
    rate_torque(
        out[T_RATE_FILT : T_RATE_FILT + 3], out[T_RATE_SP : T_RATE_SP + 3], out[T_ACCEL_FILT : T_ACCEL_FILT + 3],
        fw, FW_MC_INT, FW_MC_SAT, p, P_MC_RATE_P, P_MC_RATE_I, P_MC_RATE_D, P_MC_INT_LIM, dt, out[T_TORQUE_SP : T_TORQUE_SP + 3],
    )
    return (
        out[T_TORQUE_SP] * p[P_MC_TORQUE_NM],
        out[T_TORQUE_SP + 1] * p[P_MC_TORQUE_NM + 1],
        out[T_TORQUE_SP + 2] * p[P_MC_TORQUE_NM + 2],
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _saturation(torque_sp, commanded, realised):  # pragma: no cover - compiled
    """+1 / -1 where the allocator gave less positive / negative moment than commanded (or the setpoint is at its limit), else 0."""
    tol = 1e-9 * max(1.0, abs(commanded))
    if torque_sp >= 1.0 or commanded - realised > tol:
        return 1.0
    if torque_sp <= -1.0 or realised - commanded > tol:
        return -1.0
    return 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def vehicle_actuate(k, x, fw, p, refs, n_refs, gusts, n_gusts, ext_value, ext_stamp_s, out, work):  # pragma: no cover - compiled
    """Phases 2-4 of step k: external-pitch hook, firmware, plant integration.

    ``ext_stamp_s`` is the sample time the external pitch refers to, NaN when
    this step brings none; the last value received is kept and used while
    t_k - stamp <= the timeout (and not from the future). In the px4 profile the
    timeout is one publication period longer (``P_EXT_TIMEOUT`` packs it) and the
    pitch flown, the external one or the newest published sample, is carried
    forward by the estimate's change since its sample; roll and yaw likewise from
    their newest published samples.
    """
    dt = p[P_DT]
    t = k * dt
    px4 = p[P_PROFILE] != 0.0
    # --- hook: the companion's theta_AFTC (Eq. 25) ---
    if not math.isnan(ext_stamp_s):
        fw[FW_EXT_VALUE] = ext_value
        fw[FW_EXT_STAMP] = ext_stamp_s
        if px4:  # the estimate at the sample it refers to: this step's, or the newest published one's
            same_as_published = abs(ext_stamp_s - fw[FW_PUB_TIME]) <= 1e-9 and abs(ext_stamp_s - t) > 1e-9
            fw[FW_EXT_EST] = fw[FW_PUB_EST] if same_as_published else out[T_PITCH_EST]
    age = t - fw[FW_EXT_STAMP]
    use_ext = (not math.isnan(fw[FW_EXT_STAMP])) and age <= p[P_EXT_TIMEOUT] + 1e-9 and age >= -1e-9
    if px4:
        # between samples a sample is carried forward by the estimate's own change since it
        # (gyro-driven), as PX4's rate loop flies on the gyro between attitude samples
        if use_ext:
            y_pitch = fw[FW_EXT_VALUE] + (out[T_PITCH_EST] - fw[FW_EXT_EST])
        else:
            y_pitch = out[T_PITCH_MEAS] + (out[T_PITCH_EST] - fw[FW_PUB_EST])
        y_roll = out[T_ROLL_MEAS] + (out[T_ROLL_EST] - fw[FW_PUB_EST_ROLL])
        y_yaw = out[T_YAW_MEAS] + (out[T_YAW_EST] - fw[FW_PUB_EST_YAW])
    else:
        y_pitch = fw[FW_EXT_VALUE] if use_ext else out[T_PITCH_MEAS]
        y_roll = out[T_ROLL_MEAS]
        y_yaw = out[T_YAW_MEAS]
    r = out[T_REF]  # written by vehicle_sense
    td = fw[FW_TD : FW_TD + 2]
    z_p = fw[FW_LESO_PITCH : FW_LESO_PITCH + 3]
    b0_pitch = p[P_B0_PITCH]
    gust = schedule_sum(gusts, n_gusts, t)
    moment_pitch = gust
    moment_roll = 0.0
    if px4:  # the hover turbulence drawn by px4_sense
        moment_pitch = gust + fw[FW_TURB]
        moment_roll = fw[FW_TURB + 1]
    # the total disturbance the pitch LESO should see (Eq. 6-7): f = theta'' - b0 u
    out[T_DIST_TRUE] = pitch_accel(x, moment_pitch, p) - b0_pitch * fw[FW_U_PITCH]
    if px4:
        # --- PX4's attitude and rate controllers on all three axes; no TD: the step is the setpoint ---
        td[0] = r
        td[1] = 0.0
        u_roll, u_pitch, u_yaw = px4_firmware(k, fw, p, out, y_roll, y_pitch, y_yaw, dt)
    else:
        # --- pitch: TD (Eq. 9) + LESO (Eq. 8) + LADRC (Eq. 11) ---
        td_update(td, r, dt, p[P_TD_SPEED])
        leso3_update(z_p, y_pitch, fw[FW_U_PITCH], dt, p[P_PITCH_B1], p[P_PITCH_B2], p[P_PITCH_B3], b0_pitch)
        u_pitch = ladrc_control(td[0], td[1], z_p, p[P_PITCH_KP], p[P_PITCH_KD], b0_pitch)
        # --- roll and yaw held at zero by the same LADRC structure ---
        z_r = fw[FW_LESO_ROLL : FW_LESO_ROLL + 3]
        b0_roll = p[P_B0_ROLL]
        leso3_update(z_r, y_roll, fw[FW_U_ROLL], dt, p[P_ROLL_B1], p[P_ROLL_B2], p[P_ROLL_B3], b0_roll)
        u_roll = ladrc_control(0.0, 0.0, z_r, p[P_ROLL_KP], p[P_ROLL_KD], b0_roll)
        z_y = fw[FW_LESO_YAW : FW_LESO_YAW + 3]
        b0_yaw = p[P_B0_YAW]
        leso3_update(z_y, y_yaw, fw[FW_U_YAW], dt, p[P_YAW_B1], p[P_YAW_B2], p[P_YAW_B3], b0_yaw)
        u_yaw = ladrc_control(0.0, 0.0, z_y, p[P_YAW_KP], p[P_YAW_KD], b0_yaw)
    # --- altitude held at zero: u is the vertical force above hover, b0 = 1/m ---
    z_a = fw[FW_LESO_ALT : FW_LESO_ALT + 3]
    b0_alt = p[P_B0_ALT]
    leso3_update(z_a, out[T_ALT_MEAS], fw[FW_U_ALT], dt, p[P_ALT_B1], p[P_ALT_B2], p[P_ALT_B3], b0_alt)
    u_alt = ladrc_control(0.0, 0.0, z_a, p[P_ALT_KP], p[P_ALT_KD], b0_alt)
    tilt = math.cos(y_roll) * math.cos(y_pitch)
    tilt = max(tilt, 0.5)
    thrust_cmd = (p[P_MASS_N] * p[P_G] + u_alt) / tilt
    thrust = mixer(fw, p, thrust_cmd, u_roll, u_pitch, u_yaw)
    if px4:
        # the allocator's saturation, which holds the rate integrators (PX4's anti-windup); the
        # applied moments stay the realised ones
        fw[FW_MC_SAT] = _saturation(out[T_TORQUE_SP], u_roll, fw[FW_U_ROLL])
        fw[FW_MC_SAT + 1] = _saturation(out[T_TORQUE_SP + 1], u_pitch, fw[FW_U_PITCH])
        fw[FW_MC_SAT + 2] = _saturation(out[T_TORQUE_SP + 2], u_yaw, fw[FW_U_YAW])
    else:
        # what the LESOs take as the applied control next step: the realised
        # (clipped) commands, through the nominal rotor lag when enabled
        fw[FW_U_PITCH] = actuator_model(fw[FW_ACT : FW_ACT + 2], fw[FW_U_PITCH], p, dt)
        fw[FW_U_ROLL] = actuator_model(fw[FW_ACT + 2 : FW_ACT + 4], fw[FW_U_ROLL], p, dt)
        fw[FW_U_YAW] = actuator_model(fw[FW_ACT + 4 : FW_ACT + 6], fw[FW_U_YAW], p, dt)
    fw[FW_U_ALT] = actuator_model(fw[FW_ACT + 6 : FW_ACT + 8], thrust * tilt - p[P_MASS_N] * p[P_G], p, dt)
    # --- integrate the plant over dt ---
    rk4_step(x, fw[FW_WCMD : FW_WCMD + 4], moment_pitch, moment_roll, p, dt, work)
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
def run_one(x, fw, sens, p, faults, fault_state, refs, n_refs, gusts, n_gusts, noise, published, trace):  # pragma: no cover - compiled
    """Advance one scenario over all rows of ``trace`` with no external pitch.

    ``published`` flags the steps that publish a sample (px4 profile; the paper profile
    publishes every step and does not read it).
    """
    work = np.empty((5, x.shape[0]))
    px4 = p[P_PROFILE] != 0.0
    for k in range(trace.shape[0]):
        row = trace[k]
        if px4:
            px4_sense(k, x, fw, sens, faults, fault_state, p, refs, n_refs, noise[k], published[k] != 0, row)
        else:
            vehicle_sense(k, x, fw, sens, faults, fault_state, p, refs, n_refs, noise[k], row)
        vehicle_actuate(k, x, fw, p, refs, n_refs, gusts, n_gusts, 0.0, np.nan, row, work)


@njit(cache=True, parallel=True, error_model="numpy")
def run_batch_kernel(x, fw, sens, p, faults, fault_state, refs, n_refs, gusts, n_gusts, noise, published, trace):  # pragma: no cover - compiled
    """Advance N independent scenarios (leading axis) in parallel, each as :func:`run_one`."""
    for i in prange(x.shape[0]):
        run_one(x[i], fw[i], sens[i], p[i], faults[i], fault_state[i], refs[i], n_refs[i], gusts[i], n_gusts[i], noise[i], published[i], trace[i])
