"""The simulated vehicle: seeded set-up of the kernel arrays and a stepwise API.

:func:`build_vehicle_arrays` turns parameters, a seed and a scenario schedule
into the flat arrays of :mod:`sitl_shim.kernel`. :class:`Vehicle` advances one
step at a time in two phases, :meth:`Vehicle.sense` then
:meth:`Vehicle.actuate`, so that a companion can hand back its compensated
pitch for the very sample it just read (the external-pitch hook, used in
process and, later, over MAVLink in lockstep).

Seeding. A scenario seed feeds one :class:`numpy.random.SeedSequence`, spawned
into two streams: the first draws the model perturbation (Sec. 4: 10 %
uncertainty) and the gyro turn-on bias, the second the per-step sensor noise.
Noise is always drawn in blocks of :data:`NOISE_BLOCK_STEPS` steps, whatever
the caller, so the stepwise vehicle, a single scenario and a member of a batch
see the same numbers for the same seed, bit for bit. The px4 profile draws its
further turn-on values (accelerometer bias, the estimator's residual biases) after
those, a wider noise row (:data:`sitl_shim.kernel.N_NOISE_PX4`) and, from a third
stream, its publication schedule (:mod:`sitl_shim.publication`).

Profiles. In the paper profile every step publishes a sample; in the px4 profile
only the steps of the schedule do (:attr:`Vehicle.published`), and the trace has
the px4 columns appended (:func:`trace_names`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

from aftc_companion.core.control import leso_gains, pd_gains
from aftc_companion.core.samples import ImuSample
from sitl_shim import kernel as K
from aftc_companion.core.faults import SENSORS, FaultSpec, priority_parameter
from sitl_shim.params import SimulationParams
from sitl_shim.publication import PublicationSchedule
from sitl_shim.imu_selection import validator_reset
from sitl_shim.px4_control import N_LP, lowpass2p_coefficients

__all__ = [
    "NOISE_BLOCK_STEPS",
    "MAX_FAULTS",
    "VehicleArrays",
    "build_vehicle_arrays",
    "fault_table",
    "schedule_table",
    "reference_table",
    "draw_noise",
    "Vehicle",
    "sample_from_row",
    "trace_names",
    "noise_width",
    "sensor_width",
]

NOISE_BLOCK_STEPS = 1000
MAX_FAULTS = 16

_PERTURBED = (K.P_MASS, K.P_JX, K.P_JY, K.P_JZ, K.P_JR, K.P_KF, K.P_KM, K.P_DX, K.P_DY, K.P_DZ)


def pack_params(sim: SimulationParams, factors: np.ndarray) -> np.ndarray:
    """Parameter vector of the kernel: plant scaled by ``factors``, firmware nominal."""
    p = _nominal_params(sim).copy()
    p[list(_PERTURBED)] *= factors
    p[K.P_INV_MASS] = 1.0 / p[K.P_MASS]
    p[K.P_INV_JX] = 1.0 / p[K.P_JX]
    p[K.P_INV_JY] = 1.0 / p[K.P_JY]
    p[K.P_INV_JZ] = 1.0 / p[K.P_JZ]
    return p


@functools.lru_cache(maxsize=64)
def _nominal_params(sim: SimulationParams) -> np.ndarray:
    """Unperturbed parameter vector (cached per parameter set; read-only)."""
    pl, imu, fwp = sim.plant, sim.imu, sim.firmware
    p = np.zeros(K.N_PARAMS)
    arm_d = pl.arm_length_m / math.sqrt(2.0)  # X configuration moment arm
    p[K.P_MASS] = pl.mass_kg
    p[K.P_JX] = pl.inertia_x_kgm2
    p[K.P_JY] = pl.inertia_y_kgm2
    p[K.P_JZ] = pl.inertia_z_kgm2
    p[K.P_JR] = pl.rotor_inertia_kgm2
    p[K.P_KF] = pl.thrust_coeff_n_s2
    p[K.P_KM] = pl.torque_coeff_nm_s2
    p[K.P_ARM] = arm_d
    p[K.P_DX] = pl.drag_x_n_s2_m2
    p[K.P_DY] = pl.drag_y_n_s2_m2
    p[K.P_DZ] = pl.drag_z_n_s2_m2
    p[K.P_WN] = pl.rotor_natural_freq_rad_s
    p[K.P_ZETA] = pl.rotor_damping
    p[K.P_WMIN] = pl.rotor_speed_min_rad_s
    p[K.P_WMAX] = pl.rotor_speed_max_rad_s
    p[K.P_G] = pl.gravity_m_s2
    p[K.P_MASS_N] = pl.mass_kg
    p[K.P_JX_N] = pl.inertia_x_kgm2
    p[K.P_JY_N] = pl.inertia_y_kgm2
    p[K.P_JZ_N] = pl.inertia_z_kgm2
    p[K.P_KF_N] = pl.thrust_coeff_n_s2
    p[K.P_KM_N] = pl.torque_coeff_nm_s2
    p[K.P_ARM_N] = arm_d
    p[K.P_B0_PITCH] = 1.0 / p[K.P_JY_N]  # Eq. 10: b = 1/J_y for u = pitch moment
    p[K.P_B0_ROLL] = 1.0 / p[K.P_JX_N]
    p[K.P_B0_YAW] = 1.0 / p[K.P_JZ_N]
    p[K.P_B0_ALT] = 1.0 / p[K.P_MASS_N]
    p[K.P_PITCH_KP], p[K.P_PITCH_KD] = pd_gains(fwp.pitch_omega_c_rad_s)
    p[K.P_PITCH_B1], p[K.P_PITCH_B2], p[K.P_PITCH_B3] = leso_gains(fwp.pitch_omega_o_rad_s)
    p[K.P_TD_SPEED] = fwp.pitch_td_speed_rad_s
    p[K.P_ROLL_KP], p[K.P_ROLL_KD] = pd_gains(fwp.roll_omega_c_rad_s)
    p[K.P_ROLL_B1], p[K.P_ROLL_B2], p[K.P_ROLL_B3] = leso_gains(fwp.roll_omega_o_rad_s)
    p[K.P_YAW_KP], p[K.P_YAW_KD] = pd_gains(fwp.yaw_omega_c_rad_s)
    p[K.P_YAW_B1], p[K.P_YAW_B2], p[K.P_YAW_B3] = leso_gains(fwp.yaw_omega_o_rad_s)
    p[K.P_ALT_KP], p[K.P_ALT_KD] = pd_gains(fwp.altitude_omega_c_rad_s)
    p[K.P_ALT_B1], p[K.P_ALT_B2], p[K.P_ALT_B3] = leso_gains(fwp.altitude_omega_o_rad_s)
    p[K.P_EXT_TIMEOUT] = fwp.external_pitch_timeout_s
    p[K.P_DT] = fwp.dt_s
    p[K.P_ACT_WN] = pl.rotor_natural_freq_rad_s  # nominal: the firmware knows the rotor model
    p[K.P_ACT_ZETA] = pl.rotor_damping
    p[K.P_ACT_ON] = 1.0 if fwp.leso_actuator_model else 0.0
    p[K.P_N_PITCH] = imu.pitch_noise_rad
    p[K.P_N_RY] = imu.roll_yaw_noise_rad
    p[K.P_N_GYRO] = imu.gyro_noise_rad_s
    p[K.P_N_GYRO_WALK] = imu.gyro_bias_walk_rad_s_sqrt_s * math.sqrt(fwp.dt_s)
    p[K.P_N_ACC] = imu.accel_noise_m_s2
    p[K.P_N_ALT] = imu.altitude_noise_m
    if sim.profile == "px4":
        _pack_px4(p, sim)
    p.flags.writeable = False
    return p


def _pack_px4(p: np.ndarray, sim: SimulationParams) -> None:
    """The px4 profile's entries of the parameter vector (discretised at the firmware step)."""
    x = sim.px4
    dt = sim.firmware.dt_s
    p[K.P_PROFILE] = 1.0
    nyquist_hz = 0.5 / dt
    p[K.P_X_GYRO_WN] = x.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(nyquist_hz)  # sd of a raw sample
    p[K.P_X_ACC_WN] = x.accel_noise_density_m_s2_sqrt_hz * math.sqrt(nyquist_hz)
    p[K.P_N_GYRO_WALK] = x.gyro_bias_walk_rad_s_sqrt_s * math.sqrt(dt)
    a1, a2, unit_sd = _resonance_coefficients(x.vibration_freq_hz, x.vibration_damping, dt)
    p[K.P_X_VIB_A1], p[K.P_X_VIB_A2] = a1, a2
    p[K.P_X_GYRO_VIB] = x.gyro_vibration_rad_s / unit_sd
    p[K.P_X_ACC_VIB_XY] = x.accel_vibration_xy_m_s2 / unit_sd
    p[K.P_X_ACC_VIB_Z] = x.accel_vibration_z_m_s2 / unit_sd
    p[K.P_X_TURB_PHI], p[K.P_X_TURB_G] = _first_order_coefficients(x.turbulence_moment_nm, x.turbulence_time_constant_s, dt)
    p[K.P_X_AID_PHI], p[K.P_X_AID_G] = _first_order_coefficients(x.aiding_accel_noise_m_s2, x.aiding_time_constant_s, dt)
    p[K.P_X_W_ACC] = x.accel_weight
    p[K.P_X_W_MAG] = x.heading_weight
    p[K.P_X_W_BIAS] = x.gyro_bias_weight
    p[K.P_X_BIAS_MAX] = x.gyro_bias_max_rad_s
    p[K.P_X_SPIN_MAX] = x.bias_spin_rate_max_rad_s
    p[K.P_X_HEAD_NOISE] = x.heading_noise_rad
    p[K.P_X_LATENCY] = x.attitude_latency_s
    p[K.P_N_ALT] = x.altitude_noise_m
    # samples are a period apart: a correction stays fresh one period longer than in the paper profile
    p[K.P_EXT_TIMEOUT] = sim.firmware.external_pitch_timeout_s + 1.0 / sim.stream_rate_hz
    _pack_px4_control(p, sim)
    p[K.P_N_IMUS] = sim.imu_count
    p[K.P_DV_TIMEOUT] = x.validator_timeout_s
    p[K.P_DV_EQUAL] = x.validator_equal_max
    p[K.P_SEL_RAT] = math.radians(x.selector_rate_deg_s)
    p[K.P_SEL_ANG] = math.radians(x.selector_angle_deg)
    p[K.P_SEL_ACC] = x.selector_accel_m_s2
    p[K.P_SEL_VEL] = x.selector_velocity_m_s
    p[K.P_IMU_PRIO : K.P_IMU_PRIO + 3] = x.imu_priorities


def _pack_px4_control(p: np.ndarray, sim: SimulationParams) -> None:
    """The px4 profile's firmware: PX4's gains, rate limits, gyro filters and the moment of a unit torque."""
    c = sim.px4_control
    pl = sim.plant
    p[K.P_MC_ATT_P : K.P_MC_ATT_P + 3] = (c.roll_p, c.pitch_p, c.yaw_p)
    p[K.P_MC_RATE_MAX : K.P_MC_RATE_MAX + 3] = np.radians((c.roll_rate_max_deg_s, c.pitch_rate_max_deg_s, c.yaw_rate_max_deg_s))
    p[K.P_MC_YAW_W] = c.yaw_weight
    p[K.P_MC_RATE_P : K.P_MC_RATE_P + 3] = (c.roll_rate_k * c.roll_rate_p, c.pitch_rate_k * c.pitch_rate_p, c.yaw_rate_k * c.yaw_rate_p)
    p[K.P_MC_RATE_I : K.P_MC_RATE_I + 3] = (c.roll_rate_k * c.roll_rate_i, c.pitch_rate_k * c.pitch_rate_i, c.yaw_rate_k * c.yaw_rate_i)
    p[K.P_MC_RATE_D : K.P_MC_RATE_D + 3] = (c.roll_rate_k * c.roll_rate_d, c.pitch_rate_k * c.pitch_rate_d, c.yaw_rate_k * c.yaw_rate_d)
    p[K.P_MC_INT_LIM : K.P_MC_INT_LIM + 3] = (c.roll_int_lim, c.pitch_int_lim, c.yaw_int_lim)
    # the nominal inertia: the firmware's allocation is configured for the nominal airframe
    p[K.P_MC_TORQUE_NM : K.P_MC_TORQUE_NM + 3] = (
        c.roll_pitch_authority_rad_s2 * pl.inertia_x_kgm2,
        c.roll_pitch_authority_rad_s2 * pl.inertia_y_kgm2,
        c.yaw_authority_rad_s2 * pl.inertia_z_kgm2,
    )
    step_hz = 1.0 / sim.firmware.dt_s
    p[K.P_MC_LP_GYRO : K.P_MC_LP_GYRO + N_LP] = lowpass2p_coefficients(step_hz, c.gyro_cutoff_hz)
    p[K.P_MC_LP_DGYRO : K.P_MC_LP_DGYRO + N_LP] = lowpass2p_coefficients(step_hz, c.dgyro_cutoff_hz)


def _first_order_coefficients(sd: float, tau_s: float, dt_s: float) -> tuple[float, float]:
    """(phi, input gain) of x_k = phi x_{k-1} + gain n_k with stationary sd ``sd`` and correlation time ``tau_s``."""
    phi = math.exp(-dt_s / tau_s)
    return phi, sd * math.sqrt(1.0 - phi * phi)


def _resonance_coefficients(freq_hz: float, damping: float, dt_s: float) -> tuple[float, float, float]:
    """(a1, a2, sd per unit input) of the AR(2) resonance x_k = a1 x_{k-1} + a2 x_{k-2} + n_k.

    The poles are those of a second-order resonance at ``freq_hz`` with ``damping``, sampled
    at ``dt_s``; the stationary variance of an AR(2) driven by unit white noise is
    (1 - a2) / ((1 + a2) ((1 - a2)^2 - a1^2)).
    """
    w = 2.0 * math.pi * freq_hz
    r = math.exp(-damping * w * dt_s)
    a1 = 2.0 * r * math.cos(w * math.sqrt(1.0 - damping * damping) * dt_s)
    a2 = -r * r
    var = (1.0 - a2) / ((1.0 + a2) * ((1.0 - a2) ** 2 - a1 * a1))
    return a1, a2, math.sqrt(var)


def trace_names(sim: SimulationParams) -> tuple[str, ...]:
    """Channel names of a trace of ``sim``'s profile (the px4 profile appends its columns)."""
    return K.TRACE_NAMES_PX4 if sim.profile == "px4" else K.TRACE_NAMES


def noise_width(sim: SimulationParams) -> int:
    """Standard-normal draws per step of ``sim``'s profile (the px4 profile's grow with its IMUs)."""
    return K.N_NOISE_PX4 + K.NZ_PER_IMU * (sim.imu_count - 1) if sim.profile == "px4" else K.N_NOISE


def sensor_width(sim: SimulationParams) -> int:
    """Length of the kernel's sensor state of ``sim``'s profile."""
    return K.N_S_PX4 if sim.profile == "px4" else K.N_S


def fault_table(faults: Sequence[FaultSpec], dt_s: float, rows: int | None = None, imus: int = 1) -> np.ndarray:
    """Kernel fault table (kind, SI size, onset step, sensor code, IMU), sorted by onset, padded to ``rows``.

    A fault of an IMU the vehicle does not have (``imus``) is refused.
    """
    rows = len(faults) if rows is None else rows
    if len(faults) > rows:
        raise ValueError(f"at most {rows} faults are supported, got {len(faults)}")
    table = np.zeros((max(rows, 1), K.N_F))
    ordered = sorted(faults, key=lambda f: f.t_s)  # stable: equal onsets keep their order
    for i, f in enumerate(ordered):
        if f.imu is not None and f.imu >= imus:
            raise ValueError(f"{f.text()}: IMU {f.imu} needs a vehicle with {f.imu + 1} IMUs; this one has {imus}")
        table[i, K.F_KIND] = int(f.kind)
        table[i, K.F_SIZE] = np.nan if f.value is None else f.value
        table[i, K.F_ONSET_STEP] = onset_step(f.t_s, dt_s)
        table[i, K.F_SENSOR] = SENSORS.index(f.sensor)
        table[i, K.F_IMU] = f.imu or 0
    return table


def onset_step(t_s: float, dt_s: float) -> int:
    """First step index k whose time k dt is at or after ``t_s``."""
    return int(math.ceil(t_s / dt_s - 1e-9))


def schedule_table(steps: Sequence[tuple[float, ...]], rows: int | None = None, width: int = 2) -> np.ndarray:
    """Rows of (t_s, values...) sorted by time, padded with +inf times to ``rows``.

    ``width`` columns in all: a row shorter than that has zeros for the values it lacks
    (a reference given as (t_s, pitch_rad) has roll 0 in a table of width 3).
    """
    rows = len(steps) if rows is None else rows
    table = np.full((max(rows, 1), width), np.inf)
    table[:, 1:] = 0.0
    for i, row in enumerate(sorted(steps, key=lambda s: s[0])):
        if len(row) > width:
            raise ValueError(f"a schedule row has at most {width} values, got {row!r}")
        table[i, : len(row)] = row
    return table


def reference_table(sim: SimulationParams, reference: Sequence[tuple[float, ...]], rows: int | None = None) -> np.ndarray:
    """The kernel's reference schedule: rows of (t_s, pitch_rad, roll_rad), roll 0 where not given.

    Roll steps are flown by the px4 profile's firmware only: the paper's LADRC holds roll at 0.
    """
    if sim.profile != "px4" and any(len(r) > 2 and r[2] != 0.0 for r in reference):
        raise ValueError("roll reference steps need profile='px4': the paper profile's LADRC holds roll at 0")
    return schedule_table(reference, rows=rows, width=3)


def draw_noise(rng: np.random.Generator, n_steps: int, out: np.ndarray | None = None, width: int = K.N_NOISE) -> np.ndarray:
    """Standard-normal sensor noise, (n_steps, width) float32, drawn in whole blocks.

    float32 halves the cost of the draw; the kernel scales each draw by its
    float64 standard deviation. With ``out`` (float32, C-contiguous, shape
    (n_steps, width)) the draw lands there directly when ``n_steps`` is a
    whole number of blocks. ``width`` is :func:`noise_width` of the profile.
    """
    blocks = -(-n_steps // NOISE_BLOCK_STEPS)
    if out is not None and blocks * NOISE_BLOCK_STEPS == n_steps:
        rng.standard_normal(out=out, dtype=np.float32)
        return out
    noise = rng.standard_normal((blocks * NOISE_BLOCK_STEPS, width), dtype=np.float32)[:n_steps]
    if out is not None:
        out[:] = noise
        return out
    return noise


@dataclass
class VehicleArrays:
    """Initial kernel arrays of one vehicle (see :mod:`sitl_shim.kernel`)."""

    x: np.ndarray
    fw: np.ndarray
    sens: np.ndarray
    p: np.ndarray
    factors: np.ndarray
    noise_rng: np.random.Generator
    schedule: PublicationSchedule | None = None  # px4 profile: the steps that publish


def build_vehicle_arrays(sim: SimulationParams, seed: int) -> VehicleArrays:
    """Seeded initial state: perturbed plant, hover rotor speeds, firmware at rest.

    In the px4 profile also the estimator at the true (level) attitude with its residual
    biases, the sensor biases, and the publication schedule.
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    px4 = sim.profile == "px4"
    param_ss, noise_ss, *schedule_ss = np.random.SeedSequence(seed).spawn(3 if px4 else 2)
    prng = np.random.default_rng(param_ss)
    u = sim.uncertainty
    factors = prng.uniform(1.0 - u, 1.0 + u, size=len(_PERTURBED))
    gyro_bias = prng.normal(0.0, 1.0, size=3) * (sim.px4.gyro_bias_rad_s if px4 else sim.imu.gyro_bias_rad_s)
    p = pack_params(sim, factors)
    x = np.zeros(K.N_X)
    w_hover = math.sqrt(p[K.P_MASS_N] * p[K.P_G] / (4.0 * p[K.P_KF_N]))  # nominal hover, as the mixer commands
    x[K.X_W : K.X_W + 4] = w_hover
    fw = np.zeros(K.N_FW)
    fw[K.FW_WCMD : K.FW_WCMD + 4] = w_hover
    fw[K.FW_EXT_STAMP] = np.nan
    sens = np.zeros(sensor_width(sim))
    sens[K.S_GYRO_BIAS : K.S_GYRO_BIAS + 3] = gyro_bias
    schedule = None
    if px4:
        x4 = sim.px4
        accel_bias = prng.normal(0.0, 1.0, size=3) * x4.accel_bias_m_s2
        gyro_residual = prng.normal(0.0, 1.0, size=3) * x4.gyro_bias_residual_rad_s
        accel_residual = prng.normal(0.0, 1.0, size=3) * x4.accel_bias_residual_m_s2
        imus = [(gyro_bias, accel_bias, gyro_residual, accel_residual)]
        for _ in range(1, sim.imu_count):  # the further IMUs draw theirs after IMU 0's, which stay as with one IMU
            imus.append((
                prng.normal(0.0, 1.0, size=3) * x4.gyro_bias_rad_s,
                prng.normal(0.0, 1.0, size=3) * x4.accel_bias_m_s2,
                prng.normal(0.0, 1.0, size=3) * x4.gyro_bias_residual_rad_s,
                prng.normal(0.0, 1.0, size=3) * x4.accel_bias_residual_m_s2,
            ))
        for i, (gb, ab, gr, ar) in enumerate(imus):
            b = K.S_IMU + i * K.N_SI
            sens[b + K.SI_GBIAS : b + K.SI_GBIAS + 3] = gb
            sens[b + K.SI_ABIAS : b + K.SI_ABIAS + 3] = ab
            sens[b + K.SI_GBIAS_LEARNT : b + K.SI_GBIAS_LEARNT + 3] = gb + gr  # learnt on the ground, up to a residual
            sens[b + K.SI_ABIAS_LEARNT : b + K.SI_ABIAS_LEARNT + 3] = ab + ar
            validator_reset(sens, b + K.SI_VG, float(x4.imu_priorities[i]))
            validator_reset(sens, b + K.SI_VA, float(x4.imu_priorities[i]))
        sens[K.S_SEL_GFAULTY] = sens[K.S_SEL_AFAULTY] = -1.0  # the selector has found nothing
        sens[K.S_EST] = 1.0  # the true initial attitude: level, yaw 0
        sens[K.S_EST + 4 : K.S_EST + 7] = -(gyro_bias + gyro_residual)  # learnt on the ground; PX4 keeps the correction
        sens[K.S_ACC_BIAS_EST : K.S_ACC_BIAS_EST + 3] = accel_bias + accel_residual
        sens[K.S_VPREV : K.S_VPREV + 3] = x[K.X_VEL : K.X_VEL + 3]
        sens[K.S_PUB + K.PUB_ACC + 2] = -p[K.P_G]  # before the first sample: at rest
        fw[K.FW_PUB_TIME] = np.nan
        schedule = PublicationSchedule(sim.stream_rate_hz, sim.firmware.dt_s, x4, np.random.default_rng(schedule_ss[0]))
    return VehicleArrays(x=x, fw=fw, sens=sens, p=p, factors=factors, noise_rng=np.random.default_rng(noise_ss), schedule=schedule)


def sample_from_row(row: np.ndarray) -> ImuSample:
    """:class:`ImuSample` of a trace row (after the sense phase of its step).

    A px4 row (its width tells) gives the published sample it holds, with ``u_pitch_nm``
    NaN (PX4 1.14 and later stream no applied control) and its roll setpoint; a paper row's
    roll setpoint is 0.
    """
    values = row[_SAMPLE_COLUMNS].tolist()  # one NumPy call for the eleven floats (every step)
    if row.shape[0] == K.N_TRACE_PX4:
        values += (math.nan, float(row[K.T_REF_ROLL]))
    else:
        values += (float(row[K.T_U_APPLIED]), 0.0)  # the paper's LADRC holds roll at 0
    return ImuSample(*values)


#: The trace columns of ImuSample's fields in their order, up to the applied moment.
_SAMPLE_COLUMNS = np.array([K.T_TIME, K.T_PITCH_MEAS, K.T_ROLL_MEAS, K.T_YAW_MEAS, K.T_GYRO_X, K.T_GYRO_Y, K.T_GYRO_Z, K.T_ACC_X, K.T_ACC_Y, K.T_ACC_Z, K.T_REF])


class Vehicle:
    """A simulated vehicle advanced one firmware step at a time.

    Each step is ``row = vehicle.sense()`` (the IMU and attitude outputs of
    step k) followed by ``vehicle.actuate(external_pitch_rad)`` (hook,
    firmware, integration to step k+1). :meth:`step` does both. Faults can be
    injected and cleared while running. In the px4 profile only some steps
    publish a sample (:attr:`published`, then :meth:`sample`); the plant and
    the firmware still step at 1 kHz.

    Parameters
    ----------
    sim : vehicle, IMU and firmware parameters.
    seed : scenario seed (model perturbation and noise).
    reference : attitude reference steps, (t_s, pitch_rad) or (t_s, pitch_rad, roll_rad); roll
        only in the px4 profile (the paper's LADRC holds roll at 0).
    faults : faults to inject at their onset times.
    gusts : pitch-moment steps, (t_s, moment_nm) pairs.
    """

    def __init__(
        self,
        sim: SimulationParams | None = None,
        seed: int = 0,
        reference: Sequence[tuple[float, ...]] = (),
        faults: Sequence[FaultSpec] = (),
        gusts: Sequence[tuple[float, float]] = (),
    ) -> None:
        self.sim = SimulationParams() if sim is None else sim
        self.seed = seed
        arrays = build_vehicle_arrays(self.sim, seed)
        self._x, self._fw, self._sens, self._p = arrays.x, arrays.fw, arrays.sens, arrays.p
        self.factors = arrays.factors
        self._noise_rng = arrays.noise_rng
        self._noise_width = noise_width(self.sim)
        self._noise = np.empty((0, self._noise_width), dtype=np.float32)
        self._noise_base = 0
        self._px4 = self.sim.profile == "px4"
        self._schedule = arrays.schedule
        self._pub_flags = np.empty(0, dtype=np.uint8)  # px4: publication flags of the current noise block
        self._refs = reference_table(self.sim, reference)
        self._n_refs = len(reference)
        self._gusts = schedule_table(gusts)
        self._n_gusts = len(gusts)
        self._faults: list[FaultSpec] = []
        self._ordered: list[FaultSpec] = []
        self._fault_table = np.zeros((MAX_FAULTS, K.N_F))
        self._fault_state = np.full(MAX_FAULTS, np.nan)
        self._work = np.empty((5, K.N_X))
        self._row = np.zeros(len(trace_names(self.sim)))
        self._k = 0
        self._sensed = False
        # the IMUs' priority parameters (set_imu_priority): due changes, values applied, IMUs they stopped
        self._priorities: list[tuple[float, int, str, int]] = []
        self._prio: dict[tuple[int, str], int] = {}
        self._prio_stopped: set[int] = set()
        self._injected_off: set[tuple[int, str]] = set()  # set_imu_off's (MAV_CMD_INJECT_FAILURE's)
        for f in faults:
            self.inject_fault(f)

    @property
    def dt_s(self) -> float:
        """Firmware step (s)."""
        return float(self._p[K.P_DT])

    @property
    def profile(self) -> str:
        """The sensing profile, ``paper`` or ``px4``."""
        return self.sim.profile

    @property
    def rate_hz(self) -> float:
        """Nominal rate of the published samples (Hz): every step in the paper profile."""
        return self.sim.stream_rate_hz

    @property
    def trace_names(self) -> tuple[str, ...]:
        """Channel names of the rows :meth:`sense` and :meth:`actuate` return."""
        return trace_names(self.sim)

    @property
    def published(self) -> bool:
        """True when the step just sensed publishes a sample (always in the paper profile)."""
        if not self._sensed:
            raise RuntimeError("published needs sense() first")
        return not self._px4 or self._row[K.T_PUBLISHED] != 0.0

    @property
    def step_index(self) -> int:
        """Index k of the step that :meth:`sense` samples next (or has sampled)."""
        return self._k

    @property
    def time_s(self) -> float:
        """Time of step k (s)."""
        return self._k * self.dt_s

    @property
    def faults(self) -> tuple[FaultSpec, ...]:
        """Faults injected so far, in onset order."""
        return tuple(sorted(self._faults, key=lambda f: f.t_s))

    def inject_fault(self, fault: FaultSpec) -> None:
        """Add a fault; its onset may be now or later (a past onset acts from now)."""
        if len(self._faults) >= MAX_FAULTS:
            raise ValueError(f"at most {MAX_FAULTS} faults per vehicle")
        fault_table([fault], self.dt_s, imus=self.sim.imu_count)  # refused here, before it is held, if the vehicle cannot have it
        self._faults.append(fault)
        self._rebuild_fault_table()

    def clear_faults(self, sensors: Collection[tuple[str, int | None]] | None = None) -> list[FaultSpec]:
        """Remove the faults of ``sensors`` ((sensor, imu) pairs; None: every fault): healthy again from the next sample.

        Returns the faults removed.
        """
        gone = [f for f in self._faults if sensors is None or (f.sensor, f.imu) in sensors]
        self._faults = [f for f in self._faults if f not in gone]
        self._rebuild_fault_table()
        return gone

    def _rebuild_fault_table(self) -> None:
        held = {id(f): s for f, s in zip(self._ordered, self._fault_state)}
        self._ordered = sorted(self._faults, key=lambda f: f.t_s)
        self._fault_table[:] = fault_table(self._ordered, self.dt_s, rows=MAX_FAULTS, imus=self.sim.imu_count)
        self._fault_state[:] = np.nan
        for i, f in enumerate(self._ordered):
            self._fault_state[i] = held.get(id(f), np.nan)

    def set_imu_off(self, imu: int, gyro: bool = True, accel: bool = True, off: bool = True) -> None:
        """Turn IMU ``imu``'s gyro and/or accelerometer off (no new data: PX4's validator times it out) or on again.

        The px4 profile only (its IMUs are PX4's); MAV_CMD_INJECT_FAILURE's FAILURE_TYPE_OFF. An
        IMU stopped by its priority (:meth:`set_imu_priority`) stays stopped when turned on.
        """
        if not self._px4:
            raise ValueError("IMUs are turned off in the px4 profile only")
        if not 0 <= imu < self.sim.imu_count:
            raise ValueError(f"IMU {imu}: this vehicle has {self.sim.imu_count}")
        for sensor, on_it in (("gyro", gyro), ("accel", accel)):
            if on_it:
                (self._injected_off.add if off else self._injected_off.discard)((imu, sensor))
        self._apply_off(imu)

    def _apply_off(self, imu: int) -> None:
        """IMU ``imu``'s sensors off where injected off, or all while its priority stops it."""
        b = K.S_IMU + imu * K.N_SI
        stopped = imu in self._prio_stopped
        self._sens[b + K.SI_GOFF] = 1.0 if stopped or (imu, "gyro") in self._injected_off else 0.0
        self._sens[b + K.SI_AOFF] = 1.0 if stopped or (imu, "accel") in self._injected_off else 0.0

    def set_imu_priority(self, imu: int, sensor: str, value: int) -> None:
        """IMU ``imu``'s CAL_GYROn_PRIO (``sensor`` "gyro") or CAL_ACCn_PRIO ("accel") set to
        ``value`` now, as PX4's VehicleIMU takes it, armed or not: applied by
        :meth:`apply_imu_priorities` from the first whole second of the flight after now (it reads
        its parameters through a one-second SubscriptionInterval). A disabled gyro or
        accelerometer (a priority of 0, or below other than -1, unset) stops the IMU altogether:
        neither sensor gives data; enabled again, it runs again. The px4 profile only."""
        if not self._px4:
            raise ValueError("IMU priorities are the px4 profile's")
        if not 0 <= imu < self.sim.imu_count or sensor not in ("gyro", "accel"):
            raise ValueError(f"IMU {imu} {sensor}: this vehicle has {self.sim.imu_count} IMUs of a gyro and an accel")
        self._priorities.append((math.floor(self.time_s + 1e-9) + 1.0, imu, sensor, int(value)))

    @staticmethod
    def priority_enabled(value: int) -> bool:
        """PX4's reading of a priority: -1 unset (the driver's default, 50 or 75), enabled above 0."""
        return value == -1 or value > 0

    def apply_imu_priorities(self) -> list[tuple[int, bool, str]]:
        """The priorities due by now applied (call before the step senses): for each IMU that
        stopped or ran again, (imu, stopped, cause), the cause e.g. ``CAL_GYRO0_PRIO 0``."""
        changed = []
        t_s = self.time_s
        while self._priorities and self._priorities[0][0] <= t_s + 1e-9:
            _, imu, sensor, value = self._priorities.pop(0)
            self._prio[(imu, sensor)] = value
            off = [s for s in ("gyro", "accel") if not self.priority_enabled(self._prio.get((imu, s), -1))]
            if off and imu not in self._prio_stopped:
                self._prio_stopped.add(imu)
                changed.append((imu, True, " ".join(f"{priority_parameter(imu, s)} {self._prio[(imu, s)]}" for s in off)))
            elif not off and imu in self._prio_stopped:
                self._prio_stopped.discard(imu)
                changed.append((imu, False, ""))
            self._apply_off(imu)
        return changed

    def imu_off(self, imu: int) -> tuple[bool, bool]:
        """(gyro off, accelerometer off) of IMU ``imu``."""
        b = K.S_IMU + imu * K.N_SI
        return bool(self._sens[b + K.SI_GOFF]), bool(self._sens[b + K.SI_AOFF])

    def set_reference(self, reference: Sequence[tuple[float, ...]]) -> None:
        """Replace the reference schedule, (t_s, pitch_rad) or (t_s, pitch_rad, roll_rad) rows."""
        self._refs = reference_table(self.sim, reference)
        self._n_refs = len(reference)

    def _noise_index(self, k: int) -> int:
        i = k - self._noise_base
        if i >= self._noise.shape[0]:
            self._noise_base += self._noise.shape[0]
            self._noise = draw_noise(self._noise_rng, NOISE_BLOCK_STEPS, width=self._noise_width)
            if self._schedule is not None:
                self._pub_flags = self._schedule.flags(self._noise_base, self._noise_base + NOISE_BLOCK_STEPS)
            i = k - self._noise_base
        return i

    def sense(self) -> np.ndarray:
        """Sample step k's sensors; returns the trace row (read-only view, see :attr:`trace_names`)."""
        if self._sensed:
            raise RuntimeError("sense() called twice without actuate()")
        i = self._noise_index(self._k)
        args = (self._k, self._x, self._fw, self._sens, self._fault_table, self._fault_state, self._p, self._refs, self._n_refs, self._noise[i])
        if self._px4:
            K.px4_sense(*args, self._pub_flags[i] != 0, self._row)
        else:
            K.vehicle_sense(*args, self._row)
        self._sensed = True
        view = self._row.view()
        view.flags.writeable = False
        return view

    def actuate(self, external_pitch_rad: float | None = None, external_stamp_s: float | None = None) -> np.ndarray:
        """Run the firmware for step k and integrate to k+1.

        ``external_pitch_rad`` is the companion's pitch for the sample stamped
        ``external_stamp_s`` (default: this step's time); the firmware keeps
        the last one and uses it while the freshness rule holds (in the px4
        profile one publication period longer: docs/firmware.md).
        """
        if not self._sensed:
            raise RuntimeError("actuate() called before sense()")
        if external_pitch_rad is None:
            value, stamp = 0.0, math.nan
        else:
            value = float(external_pitch_rad)
            stamp = self.time_s if external_stamp_s is None else float(external_stamp_s)
            if not (math.isfinite(value) and math.isfinite(stamp)):
                raise ValueError("external pitch and its stamp must be finite")
        K.vehicle_actuate(self._k, self._x, self._fw, self._p, self._refs, self._n_refs, self._gusts, self._n_gusts, value, stamp, self._row, self._work)
        self._k += 1
        self._sensed = False
        view = self._row.view()
        view.flags.writeable = False
        return view

    def sample(self) -> ImuSample:
        """The sample the step just sensed publishes, as the companion sees it (after :meth:`sense`).

        Paper profile: every step's. px4 profile: only on a step that publishes
        (:attr:`published`); ``time_s`` is the IMU sample time, the angles the estimate's,
        gyro and accelerometer the IMU sample integrated since the previous one, and
        ``u_pitch_nm`` NaN (not streamed).
        """
        if not self._sensed:
            raise RuntimeError("sample() needs sense() first")
        if not self.published:
            raise RuntimeError(f"step {self._k} publishes no sample (px4 profile at {self.rate_hz:g} Hz); check Vehicle.published")
        return sample_from_row(self._row)

    def step(self, external_pitch_rad: float | None = None) -> np.ndarray:
        """``sense()`` then ``actuate()``; returns the completed trace row of step k."""
        self.sense()
        return self.actuate(external_pitch_rad)

    @property
    def b0_pitch(self) -> float:
        """Nominal pitch input gain 1/J_y used by the firmware (1/(kg m^2))."""
        return float(self._p[K.P_B0_PITCH])

