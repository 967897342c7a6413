"""Parameters of the simulated vehicle, IMU and firmware: one place, units in names.

Paper Sec. 2 and 4, Table 1. Table 1 survives only in part (mass, J_x = J_y,
j_r); every other value is assumed for a 450 mm quadrotor with T-Motor MN2214
(920 KV) motors, 10x4.5 (1045) propellers and a 4S (16.8 V) battery, and says
"assumed" in its description. How the assumed values were reached:

- Rotor thrust coefficient: a 1045 propeller has C_T ~ 0.11 (UIUC propeller
  data); k_f = C_T rho D^4 / (4 pi^2) = 0.11 * 1.225 * 0.254^4 / 39.48
  ~ 1.42e-5 N/(rad/s)^2, so hover (1.44 kg / 4 rotors = 3.53 N) needs about
  500 rad/s (4.8 k rpm), comfortably inside an MN2214's range on 4S.
- Torque coefficient: C_Q ~ 0.0055 gives k_m = C_Q rho D^5 / (4 pi^2)
  ~ 1.8e-7 N m/(rad/s)^2 (k_m / k_f ~ 0.013 m, typical of 10" props).
- Arm: 450 mm motor-to-motor diagonal, so 0.225 m from rotor to centre, in an
  X configuration (moment arm 0.225 / sqrt 2 per axis).
- J_z: about 1.8 J_x for a flat X frame.
- Drag D_x, D_y, D_z (Eq. 1): quadratic, chosen so that 10 m/s gives ~5 N of
  horizontal drag.
- Rotor speed limits: 100 rad/s (idle) to 1100 rad/s (about 10.5 k rpm
  loaded on 4S).
- IMU noise: the paper gives only the pitch-angle noise 0.0045 rad (read as a
  standard deviation). Gyro and accelerometer figures are those of an
  MPU-6000/ICM-20602 class MEMS IMU sampled at 1 kHz.

Two sensing profiles (:attr:`SimulationParams.profile`): ``paper``, the reproduction's
1 kHz noisy pitch sensor (the default), and ``px4``, an attitude estimate in the manner of
PX4 streamed at ``rate_hz`` (:class:`Px4SensingParams`, whose figures were measured on the
real PX4 logs in ``../shared/data/real-flight/``; docs/firmware.md, "The PX4-like sensing
profile").
"""

from __future__ import annotations

import math

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, computed_field, model_validator

from aftc_companion.core import nominal as N

__all__ = ["PlantParams", "ImuParams", "FirmwareParams", "Px4SensingParams", "Px4ControlParams", "SimulationParams", "Profile", "PAPER_RATE_HZ", "PX4_DEFAULT_IMUS", "PX4_DEFAULT_RATE_HZ", "PX4_RATE_RANGE_HZ"]

#: The sensing profiles: the paper's 1 kHz pitch sensor, or a PX4-like attitude estimate.
Profile = Literal["paper", "px4"]
#: The paper profile streams every firmware step.
PAPER_RATE_HZ = 1000.0
#: The px4 profile's attitude and IMU rate when none is given: vehicle_attitude and
#: sensor_combined run at 200-255 Hz in the real logs (CubeOrange 204.6 Hz, RflyMAD 222-227 Hz
#: on average, 253 Hz between dropped samples).
PX4_DEFAULT_RATE_HZ = 250.0
#: The px4 profile's IMUs when none is given: two, as on Pixhawk-class boards.
PX4_DEFAULT_IMUS = 2
#: Rates the px4 profile serves (Hz): the 50 Hz default of PX4's HIGHRES_IMU stream up to the step rate.
PX4_RATE_RANGE_HZ = (50.0, 1000.0)

_FROZEN = ConfigDict(frozen=True, extra="forbid")


class PlantParams(BaseModel):
    """Nominal 6-DOF quadrotor (Eq. 1-3). The simulation model perturbs these."""

    model_config = _FROZEN

    mass_kg: float = Field(N.MASS_KG, gt=0, le=50, description="Total mass m (kg). Paper Table 1.")
    inertia_x_kgm2: float = Field(N.INERTIA_XY_KGM2, gt=0, le=10, description="J_x (kg m^2). Paper Table 1.")
    inertia_y_kgm2: float = Field(N.INERTIA_XY_KGM2, gt=0, le=10, description="J_y (kg m^2). Paper Table 1.")
    inertia_z_kgm2: float = Field(0.0175, gt=0, le=10, description="J_z (kg m^2). Assumed: ~1.8 J_x for a flat X frame.")
    rotor_inertia_kgm2: float = Field(N.ROTOR_INERTIA_KGM2, ge=0, le=1, description="Propeller moment of inertia j_r (kg m^2). Paper Table 1.")
    arm_length_m: float = Field(0.225, gt=0, le=2, description="Rotor-to-centre distance l (m). Assumed: 450 mm frame, X configuration.")
    thrust_coeff_n_s2: float = Field(1.42e-5, gt=0, le=1e-2, description="Rotor thrust F = k_f w^2, k_f in N/(rad/s)^2. Assumed: 1045 propeller, C_T ~ 0.11.")
    torque_coeff_nm_s2: float = Field(1.8e-7, gt=0, le=1e-3, description="Rotor drag torque Q = k_m w^2, k_m in N m/(rad/s)^2. Assumed: C_Q ~ 0.0055.")
    drag_x_n_s2_m2: float = Field(0.05, ge=0, le=10, description="Translational drag D_x of Eq. 1 (N s^2/m^2). Assumed.")
    drag_y_n_s2_m2: float = Field(0.05, ge=0, le=10, description="Translational drag D_y of Eq. 1 (N s^2/m^2). Assumed.")
    drag_z_n_s2_m2: float = Field(0.10, ge=0, le=10, description="Translational drag D_z of Eq. 1 (N s^2/m^2). Assumed.")
    rotor_damping: float = Field(N.ROTOR_DAMPING, gt=0, le=5, description="Rotor model damping ratio xi of Eq. 3. Paper Sec. 4.")
    rotor_natural_freq_rad_s: float = Field(N.ROTOR_NATURAL_FREQ_RAD_S, gt=0, le=1000, description="Rotor model natural frequency w_n of Eq. 3 (rad/s). Paper Sec. 4. Bounded so that the 1 kHz RK4 step stays accurate (w_n dt <= 1).")
    rotor_speed_min_rad_s: float = Field(100.0, ge=0, le=5000, description="Lowest commanded rotor speed (rad/s). Assumed idle.")
    rotor_speed_max_rad_s: float = Field(1100.0, gt=0, le=10000, description="Highest commanded rotor speed (rad/s). Assumed, MN2214 on 4S under load.")
    gravity_m_s2: float = Field(9.81, gt=0, le=30, description="Gravitational acceleration g (m/s^2).")

    @computed_field  # type: ignore[prop-decorator]
    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Rotor speed at which four rotors carry the weight (rad/s)."""
        return math.sqrt(self.mass_kg * self.gravity_m_s2 / (4.0 * self.thrust_coeff_n_s2))


class ImuParams(BaseModel):
    """IMU and attitude-output model, sampled at the firmware rate."""

    model_config = _FROZEN

    pitch_noise_rad: float = Field(N.PITCH_NOISE_RAD, ge=0, le=0.5, description="Pitch-angle measurement noise, standard deviation (rad). Paper Sec. 4.")
    roll_yaw_noise_rad: float = Field(N.PITCH_NOISE_RAD, ge=0, le=0.5, description="Roll- and yaw-angle measurement noise, standard deviation (rad). Assumed equal to pitch.")
    gyro_noise_rad_s: float = Field(0.003, ge=0, le=1, description="Gyro white noise per sample, standard deviation (rad/s). Assumed: MEMS IMU at 1 kHz.")
    gyro_bias_rad_s: float = Field(0.001, ge=0, le=1, description="Gyro turn-on bias, standard deviation per axis, drawn from the seed (rad/s). Assumed.")
    gyro_bias_walk_rad_s_sqrt_s: float = Field(1e-4, ge=0, le=1, description="Gyro bias random walk (rad/s/sqrt(s)). Assumed.")
    accel_noise_m_s2: float = Field(0.05, ge=0, le=10, description="Accelerometer white noise per sample, standard deviation (m/s^2). Assumed.")
    altitude_noise_m: float = Field(0.01, ge=0, le=10, description="Altitude estimate noise seen by the firmware, standard deviation (m). Assumed.")


class FirmwareParams(BaseModel):
    """LADRC attitude firmware (Sec. 2.2.1) and the loops that hold the other axes."""

    model_config = _FROZEN

    dt_s: float = Field(N.DT_S, gt=0, le=0.02, description="Firmware and IMU period (s). Paper: 1 kHz IMU.")
    pitch_omega_c_rad_s: float = Field(N.OMEGA_C_RAD_S, gt=0, le=500, description="Pitch controller bandwidth omega_c (rad/s). Paper Sec. 4.")
    pitch_omega_o_rad_s: float = Field(N.OMEGA_O_RAD_S, gt=0, le=600, description="Pitch LESO bandwidth omega_o (rad/s). Paper Sec. 4.")
    pitch_td_speed_rad_s: float = Field(
        N.TD_SPEED_RAD_S,
        gt=0,
        le=500,
        description=(
            "Pitch tracking-differentiator speed factor r' of Eq. 9 (rad/s). Assumed: not given; "
            "12 rad/s gives the paper's ~0.49 s settling (Fig. 5a), the TD being a critically "
            "damped filter whose 2 % settling is 5.83 / r'."
        ),
    )
    roll_omega_c_rad_s: float = Field(N.OMEGA_C_RAD_S, gt=0, le=500, description="Roll controller bandwidth (rad/s). Assumed equal to pitch.")
    roll_omega_o_rad_s: float = Field(N.OMEGA_O_RAD_S, gt=0, le=600, description="Roll LESO bandwidth (rad/s). Assumed equal to pitch.")
    yaw_omega_c_rad_s: float = Field(
        4.0,
        gt=0,
        le=500,
        description=(
            "Yaw controller bandwidth (rad/s). Assumed: yaw authority comes from rotor drag torque "
            "(k_m/k_f ~ 0.013 m), so a pitch-like 20 rad/s yaw loop turns the 0.0045 rad angle noise "
            "into rotor commands that saturate; multirotor firmware runs yaw several times slower."
        ),
    )
    yaw_omega_o_rad_s: float = Field(20.0, gt=0, le=600, description="Yaw LESO bandwidth (rad/s). Assumed, 5 x the yaw controller bandwidth.")
    altitude_omega_c_rad_s: float = Field(4.0, gt=0, le=100, description="Altitude controller bandwidth (rad/s). Assumed.")
    altitude_omega_o_rad_s: float = Field(20.0, gt=0, le=300, description="Altitude LESO bandwidth (rad/s). Assumed.")
    leso_actuator_model: bool = Field(
        True,
        description=(
            "Feed each LESO the applied control filtered through the nominal rotor model of Eq. 3 "
            "instead of the raw command. Not in the paper: without it the paper's omega_o = 100 rad/s "
            "observer and 98 rad/s rotors oscillate (measured: 78 % overshoot, see docs/firmware.md)."
        ),
    )
    external_pitch_timeout_s: float = Field(
        0.005,
        ge=0,
        le=1,
        description=(
            "Freshness rule of the external pitch hook: an external (compensated) pitch is used "
            "while its sample time is at most this old; otherwise the firmware falls back to its "
            "own measurement (s)."
        ),
    )


_LOGS = "../shared/data/real-flight/"
_RFLY = "RflyMAD HIL logs a and b, hover 11-18.5 s"
_CUBE = "CubeOrange log, airborne 2.45-3.15 s"


class Px4SensingParams(BaseModel):
    """The ``px4`` sensing profile: IMU, vibration, hover turbulence, attitude estimator, stream timing.

    Measured figures come from the PX4 ULog files in ``../shared/data/real-flight/`` (hover:
    RflyMAD a and b from 11 to 18.5 s of the log clock, the CubeOrange log while airborne,
    2.45-3.15 s); each description says which. The noise figures of the simulated IMU are
    those of the 1 kHz raw samples; the published (integrated) IMU sample averages them over
    its interval, as PX4's sensor_combined does, so its noise falls with the stream rate as
    the real one does (docs/firmware.md gives the side-by-side table).
    """

    model_config = _FROZEN

    # --- stream timing ------------------------------------------------------------
    setpoint_rate_hz: float = Field(100.0, gt=0, le=1000, description=f"Rate of the attitude setpoint (ATTITUDE_TARGET) in simulated time (Hz). Measured: vehicle_attitude_setpoint at 100.1-100.3 Hz in the {_RFLY} logs (the CubeOrange log keeps it at 10 Hz, a logging rate).")
    attitude_latency_s: float = Field(300e-6, ge=0, le=0.01, description="Time from the IMU sample to the publication of the attitude estimate (vehicle_attitude.timestamp - timestamp_sample) (s); ATTITUDE.time_boot_ms carries the publication time. Measured: median 296-315 us on the RflyMAD logs (p99 0.43 ms on b).")
    jitter_std_s: float = Field(0.0, ge=0, le=0.01, description="Standard deviation of a seeded jitter of each sample's time (s), clipped to 0.45 periods; it moves the sample from its step by the jitter rounded to whole 1 kHz steps. Measured, and off by default: the real board (CubeOrange) publishes every 4.888 ms to 0.011 ms (std); the RflyMAD HIL logs show 0.12-0.14 ms (robust std), below the 1 ms step.")
    drop_probability: float = Field(0.0, ge=0, lt=1, description="Seeded probability that a sample is not published (the next one integrates over both intervals). Measured, and off by default as on the real board (CubeOrange: no dropped sample); RflyMAD HIL: 10-12 % of the periods are doubled.")
    gap_rate_hz: float = Field(0.0, ge=0, le=10, description="Seeded rate of stream gaps (per second of simulated time). Measured, and off by default: the only gap of 100 ms or more in these logs is the CubeOrange's 161 ms at the start of its log; RflyMAD's longest period is 41 ms.")
    gap_duration_s: float = Field(0.1, gt=0, le=5, description="Length of a stream gap (s): no sample is published while it lasts (the firmware holds its last estimate). Assumed, the ~100 ms gaps reported for PX4 logs.")
    # --- IMU --------------------------------------------------------------------------
    gyro_noise_density_rad_s_sqrt_hz: float = Field(2.6e-4, ge=0, le=0.1, description=f"Gyro white noise density (rad/s/sqrt(Hz)); a 1 kHz raw sample has sd = density * sqrt(500 Hz). Fitted so that the published gyro's first-difference noise (sd of the difference / sqrt 2) in the simulated hover is the measured 0.0029-0.0033 rad/s at 221-227 Hz on the {_RFLY} (CubeOrange: 0.0022-0.0025 rad/s at 204 Hz).")
    accel_noise_density_m_s2_sqrt_hz: float = Field(1.5e-3, ge=0, le=1, description=f"Accelerometer white noise density (m/s^2/sqrt(Hz)), per axis. Fitted with the vibration so that the published accelerometer's first-difference noise in the simulated hover is the measured 0.029 (x, y) and 0.057-0.059 (z) m/s^2 at 221-227 Hz on the {_RFLY}.")
    vibration_freq_hz: float = Field(45.0, gt=0, le=400, description="Centre of the vibration band seen by gyro and accelerometer (Hz). Fitted: 70-75 % of the published accelerometer's variance lies in 10-70 Hz on the RflyMAD logs (the rotor vibration as sampling and integration alias it); a 45 Hz band gives their ratio of first-difference noise to sd (0.7) at 221-227 Hz and the fall of the sd when the log is integrated to 111 and 55 Hz.")
    vibration_damping: float = Field(0.5, gt=0, lt=1, description="Damping ratio of the vibration band's second-order resonance: a broad band. Fitted to the measured 10-70 Hz band (see vibration_freq_hz).")
    gyro_vibration_rad_s: float = Field(0.0015, ge=0, le=1, description="Gyro vibration, sd of the 1 kHz raw samples (rad/s). Fitted: the published gyro's variance above 20 Hz is about twice its white floor on the RflyMAD logs.")
    accel_vibration_xy_m_s2: float = Field(0.04, ge=0, le=10, description=f"Accelerometer vibration on x and y, sd of the 1 kHz raw samples (m/s^2). Fitted so that the published accelerometer's x/y sd in the simulated hover is the measured 0.041-0.043 m/s^2 at 221-227 Hz on the {_RFLY} (CubeOrange: 0.022-0.032).")
    accel_vibration_z_m_s2: float = Field(0.10, ge=0, le=10, description=f"Accelerometer vibration on z, sd of the 1 kHz raw samples (m/s^2). Fitted so that the published accelerometer's z sd in the simulated hover is the measured 0.093-0.098 m/s^2 on the {_RFLY} (CubeOrange: 0.040).")
    gyro_bias_rad_s: float = Field(3e-4, ge=0, le=0.1, description="Gyro bias left in the published gyro after calibration, sd per axis drawn from the seed (rad/s). Measured: EKF2's estimator_sensor_bias in the RflyMAD hover, 1e-5 to 4.4e-4 rad/s (y: 2.2e-4 and 3.2e-4); the companion's witness must learn it, which sets much of its innovation. (The CubeOrange shows 0.0045 rad/s on x.)")
    gyro_bias_walk_rad_s_sqrt_s: float = Field(1e-4, ge=0, le=0.1, description="Gyro bias random walk (rad/s/sqrt(s)). Assumed, as the paper profile; EKF2's bias estimates move by 1e-4 to 4e-4 rad/s over 6-18 s in these logs.")
    gyro_bias_residual_rad_s: float = Field(1e-4, ge=0, le=0.1, description="Error of the estimator's gyro bias at take-off, sd per axis from the seed (rad/s): the estimator has learnt the bias on the ground. Measured: EKF2's gyro_bias_variance gives 7-8e-5 rad/s (x, y) in the RflyMAD hover.")
    accel_bias_m_s2: float = Field(0.02, ge=0, le=2, description="Accelerometer bias, sd per axis drawn from the seed (m/s^2). Measured: EKF2's accel_bias on the RflyMAD logs, x 0.012-0.015, y -0.023 to -0.028, z 0.006 m/s^2.")
    accel_bias_residual_m_s2: float = Field(0.005, ge=0, le=2, description="Error of the estimator's accelerometer bias, sd per axis from the seed (m/s^2); it tilts the estimate by about residual / g. Measured: EKF2's accel_bias_variance gives 0.005 m/s^2 (x, y) in the RflyMAD hover.")
    altitude_noise_m: float = Field(0.0005, ge=0, le=10, description="Noise of the altitude the firmware holds, per 1 kHz step, sd (m). Assumed: EKF2's altitude is smooth; the paper profile's 0.01 m shakes the vertical loop to 0.48 m/s^2 on the accelerometer's z, where the hover logs show 0.04 m/s^2 below 10 Hz (RflyMAD).")
    # --- the vehicle in hover -------------------------------------------------------------
    turbulence_moment_nm: float = Field(0.0040, ge=0, le=1, description=f"Hover turbulence, sd of a random pitch and roll moment (N m), first-order correlated. Fitted (with PX4's attitude and rate controllers flying; 0.0022 with the LADRC, which rejects less of it) so that the simulated hover moves as the real one: pitch change per sample 0.0021-0.0025 deg and gyro x/y sd 0.008-0.0095 rad/s at 221-227 Hz on the {_RFLY}, mostly 2-10 Hz motion (the CubeOrange hovered more quietly: 0.0007 deg, 0.0025 rad/s).")
    turbulence_time_constant_s: float = Field(0.02, gt=0, le=10, description="Correlation time of the hover turbulence (s). Assumed: the real gyro's motion lies at 2-10 Hz (peak 4-9 Hz on the RflyMAD logs).")
    # --- the attitude estimator (PX4's attitude_estimator_q) --------------------------------
    accel_weight: float = Field(0.2, ge=0, le=10, description="Weight of the accelerometer tilt correction (rad/s per rad of tilt error). PX4's ATT_W_ACC default.")
    heading_weight: float = Field(0.1, ge=0, le=10, description="Weight of the heading (magnetometer) correction (rad/s per rad). PX4's ATT_W_MAG default.")
    gyro_bias_weight: float = Field(0.1, ge=0, le=10, description="Gain of the gyro bias estimation on the correction (1/s). PX4's ATT_W_GYRO_BIAS default.")
    gyro_bias_max_rad_s: float = Field(0.05, ge=0, le=1, description="Clamp of the gyro bias estimate (rad/s). PX4's ATT_BIAS_MAX default.")
    bias_spin_rate_max_rad_s: float = Field(0.175, ge=0, le=10, description="The bias is learnt only while the body rate is below this (rad/s). PX4's attitude_estimator_q (10 deg/s).")
    heading_noise_rad: float = Field(0.01, ge=0, le=1, description="Noise of the heading reference per 1 kHz step, sd (rad). Assumed (a magnetometer heading after PX4's filtering).")
    aiding_accel_noise_m_s2: float = Field(0.015, ge=0, le=10, description=f"Error of the motion acceleration that the estimator removes from the accelerometer before using it as tilt reference (velocity aiding, as EKF2 fuses GNSS velocity and PX4's ATT_ACC_COMP does), sd per NED axis, first-order correlated (m/s^2). Fitted so that the witness innovation (the pitch minus a 0.5 rad/s complementary filter on the gyro, as core.tracker, started at the hover) in the simulated hover is the measured 0.010-0.012 deg on the {_RFLY}, at 55-227 Hz alike.")
    aiding_time_constant_s: float = Field(0.2, gt=0, le=10, description="Correlation time of the aiding error (s). Assumed: a 5 Hz GNSS velocity.")
    # --- the IMUs' selection (PX4's sensors module and EKF2 selector; docs/px4.md, "IMU selection") ---
    validator_timeout_s: float = Field(0.040, gt=0, le=1, description="DataValidator timeout: an IMU whose newest sample is older is bad (s). PX4's since v1.13 (v1.12: 0.020), DataValidator.hpp _timeout_interval.")
    validator_equal_max: int = Field(100, ge=1, le=100000, description="DataValidator: more axis values in a row equal to the previous sample's (within 1e-6) than this and the IMU is stale (34 samples of three frozen axes). PX4's VALUE_EQUAL_COUNT_DEFAULT.")
    selector_rate_deg_s: float = Field(7.0, gt=0, le=1000, description="EKF2_SEL_IMU_RAT: gyro inconsistency above which the selector accumulates error (deg/s). PX4's default, ekf2_params_selector.c.")
    selector_angle_deg: float = Field(15.0, gt=0, le=1000, description="EKF2_SEL_IMU_ANG: accumulated gyro error at which an IMU's gyro is faulty (deg). PX4's default.")
    selector_accel_m_s2: float = Field(1.0, gt=0, le=100, description="EKF2_SEL_IMU_ACC: accelerometer inconsistency above which the selector accumulates error (m/s^2). PX4's default.")
    selector_velocity_m_s: float = Field(2.0, gt=0, le=100, description="EKF2_SEL_IMU_VEL: accumulated accelerometer error at which an IMU's accelerometer is faulty (m/s). PX4's default.")
    imu_priorities: tuple[int, int, int] = Field((50, 50, 50), description="The voter's priority of IMU 0, 1, 2 (CAL_GYROn_PRIO / CAL_ACCn_PRIO; 0 disables, 1-100). PX4's default for an internal IMU: 50 (an uncalibrated -1 reads as 50); equal priorities leave IMU 0 primary.")

    @model_validator(mode="after")
    def _check_priorities(self) -> Px4SensingParams:
        if any(not 0 <= q <= 100 for q in self.imu_priorities):
            raise ValueError(f"imu_priorities: each is 0 (disabled) to 100, got {self.imu_priorities}")
        return self

    def scaled(self, factor: float) -> Px4SensingParams:
        """A copy with every noise, bias, vibration and turbulence figure multiplied by ``factor`` (0: noise-free)."""
        if not (factor >= 0 and math.isfinite(factor)):
            raise ValueError(f"factor must be a finite number >= 0, got {factor!r}")
        names = (
            "gyro_noise_density_rad_s_sqrt_hz", "accel_noise_density_m_s2_sqrt_hz", "gyro_vibration_rad_s",
            "accel_vibration_xy_m_s2", "accel_vibration_z_m_s2", "gyro_bias_rad_s", "gyro_bias_walk_rad_s_sqrt_s",
            "gyro_bias_residual_rad_s", "accel_bias_m_s2", "accel_bias_residual_m_s2", "turbulence_moment_nm",
            "heading_noise_rad", "aiding_accel_noise_m_s2", "altitude_noise_m",
        )
        return self.model_copy(update={n: getattr(self, n) * factor for n in names})

    def with_vibration(self, factor: float) -> Px4SensingParams:
        """A copy with the gyro's and the accelerometer's vibration multiplied by ``factor`` (the
        envelope of the endurance and held-out IMU suites: the real logs' levels x0.5-2)."""
        return self.model_copy(update={n: getattr(self, n) * factor for n in ("gyro_vibration_rad_s", "accel_vibration_xy_m_s2", "accel_vibration_z_m_s2")})


_ATT = "PX4 v1.12-v1.13 default, src/modules/mc_att_control/mc_att_control_params.c"
_RATE = "PX4 default, src/modules/mc_rate_control/mc_rate_control_params.c (unchanged from v1.12 to main)"
_GYRO = "PX4 default at the v1.12.3 and v1.14.3 tags, src/modules/sensors/vehicle_angular_velocity/imu_gyro_parameters.c"
#: PX4's x500 SITL airframe (Gazebo model x500_base: 2.0 kg, I_xx = I_yy = 0.02167 and
#: I_zz = 0.04 kg m^2, rotors at +-0.174 m, motorConstant 8.54858e-6 N/(rad/s)^2 up to
#: 1000 rad/s, momentConstant 0.016 m; PX4's gz bridge maps a motor output u in [0, 1] to
#: u * 1000 rad/s). Near hover (u = 0.757) one output unit is dT/du = 12.94 N per rotor; the
#: control allocator's normalisation (ControlAllocationPseudoInverse: roll and pitch columns
#: scaled to +-0.707 per rotor on a quad X, yaw to +-1) makes a unit roll or pitch torque
#: 4 * 0.174 * 0.707 * 12.94 N = 6.37 N m, 294 rad/s^2, and a unit yaw torque
#: 4 * 0.016 * 12.94 = 0.83 N m, 20.7 rad/s^2.
_X500 = "PX4's x500 SITL airframe near hover (see the module's notes)"


class Px4ControlParams(BaseModel):
    """The px4 profile's firmware: PX4's multicopter attitude and rate controllers, PX4's defaults.

    The cascade of :mod:`sitl_shim.px4_control` with PX4's default gains for a generic
    quadrotor. PX4's gains act on a normalised torque in [-1, 1] that the control allocator
    maps to motors, so what a gain means depends on the airframe: the simulated vehicle
    (450 mm, 1.44 kg, thrust to weight about 4.9) is given the authority per unit torque of
    PX4's own simulated quadrotor (x500) near hover, so that the defaults fly it as they fly
    the x500 in PX4's SITL. (The vehicle's own allocation, normalised as PX4 does, would give
    about 800 rad/s^2 per unit roll: PX4's defaults then oscillate, as on a real airframe
    that needs its gains lowered; docs/firmware.md.) PX4 main has since changed MC_ROLL_P
    and MC_PITCH_P to 4.0 and the gyro filters; these are the defaults of the PX4 1.12
    that flew the RflyMAD logs in ``../shared/data/real-flight/``.
    """

    model_config = _FROZEN

    roll_p: float = Field(6.5, ge=0, le=12, description=f"MC_ROLL_P: roll rate setpoint per rad of attitude error (1/s). {_ATT}.")
    pitch_p: float = Field(6.5, ge=0, le=12, description=f"MC_PITCH_P (1/s). {_ATT}.")
    yaw_p: float = Field(2.8, ge=0, le=5, description=f"MC_YAW_P (1/s). {_ATT}.")
    yaw_weight: float = Field(0.4, ge=0, le=1, description=f"MC_YAW_WEIGHT: share of the yaw error mixed into the attitude error. {_ATT}.")
    roll_rate_max_deg_s: float = Field(220.0, gt=0, le=1800, description=f"MC_ROLLRATE_MAX (deg/s). {_ATT}.")
    pitch_rate_max_deg_s: float = Field(220.0, gt=0, le=1800, description=f"MC_PITCHRATE_MAX (deg/s). {_ATT}.")
    yaw_rate_max_deg_s: float = Field(200.0, gt=0, le=1800, description=f"MC_YAWRATE_MAX (deg/s). {_ATT}.")
    roll_rate_p: float = Field(0.15, ge=0, le=0.5, description=f"MC_ROLLRATE_P (per rad/s). {_RATE}.")
    roll_rate_i: float = Field(0.2, ge=0, le=10, description=f"MC_ROLLRATE_I (per rad). {_RATE}.")
    roll_rate_d: float = Field(0.003, ge=0, le=0.01, description=f"MC_ROLLRATE_D (per rad/s^2). {_RATE}.")
    roll_rate_k: float = Field(1.0, ge=0.01, le=5, description=f"MC_ROLLRATE_K: gain on P, I and D. {_RATE}.")
    roll_int_lim: float = Field(0.30, ge=0, le=1, description=f"MC_RR_INT_LIM: integrator limit (normalised torque). {_RATE}.")
    pitch_rate_p: float = Field(0.15, ge=0, le=0.6, description=f"MC_PITCHRATE_P. {_RATE}.")
    pitch_rate_i: float = Field(0.2, ge=0, le=10, description=f"MC_PITCHRATE_I. {_RATE}.")
    pitch_rate_d: float = Field(0.003, ge=0, le=0.01, description=f"MC_PITCHRATE_D. {_RATE}.")
    pitch_rate_k: float = Field(1.0, ge=0.01, le=5, description=f"MC_PITCHRATE_K. {_RATE}.")
    pitch_int_lim: float = Field(0.30, ge=0, le=1, description=f"MC_PR_INT_LIM. {_RATE}.")
    yaw_rate_p: float = Field(0.2, ge=0, le=0.6, description=f"MC_YAWRATE_P. {_RATE}.")
    yaw_rate_i: float = Field(0.1, ge=0, le=10, description=f"MC_YAWRATE_I. {_RATE}.")
    yaw_rate_d: float = Field(0.0, ge=0, le=0.01, description=f"MC_YAWRATE_D. {_RATE}.")
    yaw_rate_k: float = Field(1.0, ge=0.01, le=5, description=f"MC_YAWRATE_K. {_RATE}.")
    yaw_int_lim: float = Field(0.30, ge=0, le=1, description=f"MC_YR_INT_LIM. {_RATE}.")
    gyro_cutoff_hz: float = Field(40.0, ge=0, le=1000, description=f"IMU_GYRO_CUTOFF: second-order Butterworth on the gyro the rate loop flies on (Hz; 0 off). {_GYRO}.")
    dgyro_cutoff_hz: float = Field(30.0, ge=0, le=1000, description=f"IMU_DGYRO_CUTOFF: second-order Butterworth on the angular acceleration of the D term (Hz; 0 off). {_GYRO}.")
    roll_pitch_authority_rad_s2: float = Field(294.0, gt=0, le=5000, description=f"Angular acceleration of a unit roll or pitch torque setpoint (rad/s^2). {_X500}.")
    yaw_authority_rad_s2: float = Field(20.7, gt=0, le=1000, description=f"Angular acceleration of a unit yaw torque setpoint (rad/s^2). {_X500}.")


class SimulationParams(BaseModel):
    """Everything that defines the simulated vehicle apart from the scenario."""

    model_config = _FROZEN

    plant: PlantParams = Field(default_factory=PlantParams, description="Nominal plant (Eq. 1-3, Table 1).")
    imu: ImuParams = Field(default_factory=ImuParams, description="IMU noise model.")
    firmware: FirmwareParams = Field(default_factory=FirmwareParams, description="LADRC firmware loop.")
    uncertainty: float = Field(
        0.10,
        ge=0,
        lt=0.5,
        description=(
            "Relative parameter uncertainty of the simulation model: each of m, J_x, J_y, J_z, j_r, "
            "k_f, k_m, D_x, D_y, D_z is scaled by a factor drawn uniformly from [1 - u, 1 + u] "
            "from the scenario seed. Paper Sec. 4: 10 %. The firmware always uses the nominal values."
        ),
    )
    profile: Profile = Field(
        "paper",
        description=(
            "Sensing profile. 'paper': the reproduction's pitch sensor, white noise at every 1 kHz "
            "firmware step (the default). 'px4': the pitch that leaves the vehicle is an attitude "
            "estimate in the manner of PX4's, fed by the simulated IMU and published at rate_hz "
            "(see px4)."
        ),
    )
    rate_hz: float | None = Field(
        None,
        description=(
            "Rate of the attitude and IMU streams (Hz of simulated time); None: the profile's "
            "default, 1000 (every step) for 'paper', 250 for 'px4'. The px4 profile serves 50 to "
            "1000 Hz, non-integer ratios to the 1 kHz step included; the paper profile only 1000."
        ),
    )
    imus: int | None = Field(
        None,
        ge=1,
        le=3,
        description=(
            "Number of IMUs (1 to 3); None: the profile's default, 2 for 'px4' (as on Pixhawk-class "
            "boards), 1 for 'paper', which has only one."
        ),
    )
    px4: Px4SensingParams = Field(default_factory=Px4SensingParams, description="The px4 profile's IMU, turbulence, estimator and timing (unused by 'paper').")
    px4_control: Px4ControlParams = Field(default_factory=Px4ControlParams, description="The px4 profile's firmware: PX4's attitude and rate controllers (unused by 'paper', which flies the LADRC).")

    @model_validator(mode="after")
    def _check_rate(self) -> SimulationParams:
        step_rate = 1.0 / self.firmware.dt_s
        if self.profile == "paper":
            if self.rate_hz is not None and abs(self.rate_hz - step_rate) > 1e-9 * step_rate:
                raise ValueError(
                    f"rate_hz: the paper profile streams every firmware step ({step_rate:g} Hz), got {self.rate_hz:g}; "
                    "use profile='px4' for another rate"
                )
            if self.imus is not None and self.imus != 1:
                raise ValueError(f"imus: the paper profile has one IMU, got {self.imus}; use profile='px4' for more")
        elif self.rate_hz is not None:
            lo, hi = PX4_RATE_RANGE_HZ
            if not (lo <= self.rate_hz <= min(hi, step_rate)) or not math.isfinite(self.rate_hz):
                raise ValueError(f"rate_hz: the px4 profile serves {lo:g} to {min(hi, step_rate):g} Hz, got {self.rate_hz:g}")
        return self

    @property
    def imu_count(self) -> int:
        """The IMUs in force: ``imus``, or the profile's default."""
        if self.imus is not None:
            return int(self.imus)
        return PX4_DEFAULT_IMUS if self.profile == "px4" else 1

    @property
    def stream_rate_hz(self) -> float:
        """The rate in force: ``rate_hz``, or the profile's default (Hz)."""
        if self.rate_hz is not None:
            return float(self.rate_hz)
        return 1.0 / self.firmware.dt_s if self.profile == "paper" else PX4_DEFAULT_RATE_HZ
