"""The paper's nominal values, in one place (paper Sec. 4, Table 1).

Both the simulated vehicle (:mod:`sitl_shim.params`) and the companion's
nominal model (:mod:`aftc_companion.core.tracker`) take their defaults from here, so
the firmware and the companion's picture of it cannot drift apart.
"""

DT_S = 1e-3  # 1 kHz IMU and firmware
MASS_KG = 1.44  # Table 1
INERTIA_XY_KGM2 = 0.0097  # Table 1, J_x = J_y
ROTOR_INERTIA_KGM2 = 1.04e-4  # Table 1, j_r
ROTOR_DAMPING = 0.9  # Sec. 4, Eq. 3
ROTOR_NATURAL_FREQ_RAD_S = 98.0  # Sec. 4, Eq. 3
OMEGA_C_RAD_S = 20.0  # Sec. 4, controller bandwidth
OMEGA_O_RAD_S = 100.0  # Sec. 4, observer bandwidth
TD_SPEED_RAD_S = 12.0  # assumed: r' of Eq. 9 (2 % settling 5.83 / r' ~ 0.49 s, Fig. 5a)
PITCH_NOISE_RAD = 0.0045  # Sec. 4, standard deviation
