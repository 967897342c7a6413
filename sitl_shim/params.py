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
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, computed_field

from aftc_companion.core import nominal as N

__all__ = ["PlantParams", "ImuParams", "FirmwareParams", "SimulationParams"]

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
