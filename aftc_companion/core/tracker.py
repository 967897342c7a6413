"""Semi-model-dependent state tracker (paper Sec. 3.1, Eq. 15) and the gyro witness.

Two streaming estimators, one sample in per firmware step:

**Residual tracker (Eq. 15).** A LESO on the measured system (pitch
measurement, applied pitch control) gives the observer residual
e_s = z1 - y; a nominal closed-loop pitch model (the paper's nominal model:
the longitudinal double integrator of Eq. 4-5 with nominal J_y, the rotor lag
of Eq. 3, and the same TD + LESO + LADRC firmware) is driven by the same
reference and gives its own LESO residual e_n. The residual e_l = e_s - e_n
cancels the maneuver transients common to both, so a sensor fault shows in
e_s alone.

**Gyro witness (our addition, not in the paper).** The gyro in HIGHRES_IMU
is an independent witness of the pitch. A complementary filter integrates the
Euler pitch rate theta_dot = q cos(phi) - r sin(phi) and pulls slowly towards
the (compensated) pitch measurement, with an integral term that learns the
gyro bias. Its innovation nu = y - theta_predicted exposes a bias, a gain and
a stuck sensor for as long as they last (the filter forgets at ``cf_gain``,
about 2 s), where the LESO residual absorbs a constant offset within tens of
milliseconds. The filter can be frozen (gyro only), which is the stuck-sensor
estimate theta_est of Eq. 26.

Symbols of the kernel state vector are listed beside ``_S_*`` below.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aftc_companion.core import nominal as N
from aftc_companion.core.control import ladrc_control, leso3_update, leso_gains, pd_gains, second_order_lag_update, td_update
from aftc_companion.core.kernels import kernel

__all__ = ["TrackerConfig", "ResidualTracker", "TrackerOutput", "track_arrays", "tracker_step"]

# --- kernel state -------------------------------------------------------------
_S_ZS = 0  # LESO on the measured system: z1, z2, z3
_S_ZN = 3  # LESO on the nominal model: z1, z2, z3
_S_TD = 6  # nominal firmware TD: v1, v2
_S_TH = 8  # nominal plant: theta_n, theta_dot_n
_S_ACT = 10  # nominal rotor lag: value, rate
_S_UN = 12  # nominal control fed to the nominal LESO
_S_CF = 13  # complementary filter pitch
_S_BIAS = 14  # gyro bias estimate (rad/s)
_S_RATE = 15  # previous Euler pitch rate from the gyro (rad/s)
_S_FROZEN = 16  # 1.0: the witness integrates the gyro alone
_S_SUBST = 17  # 1.0: the witness pitch replaces the measurement (stuck compensation)
_S_GATE_RUN = 18  # consecutive samples rejected by the innovation gate
N_STATE = 19

# --- kernel parameters ----------------------------------------------------------
(_P_DT, _P_B1, _P_B2, _P_B3, _P_KP, _P_KD, _P_B0, _P_TD, _P_WN, _P_ZETA, _P_ACT, _P_CFK, _P_CFI, _P_GATE, _P_GATE_MAX) = range(15)
N_PARAMS = 15

# --- kernel outputs -------------------------------------------------------------
O_EL, O_ES, O_EN, O_NU, O_CF, O_USED, O_GATED = range(7)
N_OUT = 7


class TrackerConfig(BaseModel):
    """Residual tracker and gyro witness. Defaults: the paper's firmware, nominal model."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt_s: float = Field(N.DT_S, gt=0, le=0.02, description="Sample period (s). Paper: 1 kHz IMU.")
    omega_o_rad_s: float = Field(N.OMEGA_O_RAD_S, gt=0, le=600, description="LESO bandwidth of both observers (rad/s). Paper Sec. 4.")
    omega_c_rad_s: float = Field(N.OMEGA_C_RAD_S, gt=0, le=500, description="Nominal controller bandwidth (rad/s). Paper Sec. 4.")
    td_speed_rad_s: float = Field(N.TD_SPEED_RAD_S, gt=0, le=500, description="Nominal TD speed factor r' (rad/s); as the firmware (assumed).")
    inertia_y_kgm2: float = Field(N.INERTIA_XY_KGM2, gt=0, le=10, description="Nominal J_y (kg m^2); b0 = 1/J_y. Paper Table 1.")
    rotor_natural_freq_rad_s: float = Field(N.ROTOR_NATURAL_FREQ_RAD_S, gt=0, le=1000, description="Nominal rotor lag natural frequency (rad/s). Paper Sec. 4.")
    rotor_damping: float = Field(N.ROTOR_DAMPING, gt=0, le=5, description="Nominal rotor lag damping. Paper Sec. 4.")
    actuator_model: bool = Field(True, description="Nominal firmware feeds its LESO through the rotor model, as the shim's firmware does.")
    cf_gain_rad_s: float = Field(0.5, ge=0, le=50, description="Witness complementary-filter crossover (rad/s): how fast it trusts the measurement.")
    cf_bias_gain: float = Field(0.05, ge=0, le=10, description="Witness integral gain learning the gyro bias (1/s^2).")
    innovation_gate_rad: float = Field(
        0.0,
        ge=0,
        le=1,
        description=(
            "Innovation gate (rad; 0 = off): a sample whose witness innovation exceeds it is "
            "replaced by the witness pitch, as an EKF rejects a measurement beyond its gate. "
            "Not in the paper."
        ),
    )
    innovation_gate_max_samples: int = Field(60, ge=0, le=10000, description="Longest run of gated samples before the gate lets the measurement through again.")
    cf_warmup_gain_rad_s: float = Field(25.0, ge=0, le=1000, description="Witness crossover over the first cf_warmup_s (rad/s): the witness starts on one noisy sample and settles on the stream's average within a few tenths of a second, not the slow crossover's seconds.")
    cf_warmup_s: float = Field(0.2, ge=0, le=60, description="How long the start's fast witness crossover lasts (s of samples).")

    def kernel_params(self) -> np.ndarray:
        b1, b2, b3 = leso_gains(self.omega_o_rad_s)
        kp, kd = pd_gains(self.omega_c_rad_s)
        p = np.empty(N_PARAMS)
        p[[_P_DT, _P_B1, _P_B2, _P_B3, _P_KP, _P_KD]] = (self.dt_s, b1, b2, b3, kp, kd)
        p[_P_B0] = 1.0 / self.inertia_y_kgm2
        p[_P_TD] = self.td_speed_rad_s
        p[_P_WN] = self.rotor_natural_freq_rad_s
        p[_P_ZETA] = self.rotor_damping
        p[_P_ACT] = 1.0 if self.actuator_model else 0.0
        p[_P_CFK] = self.cf_gain_rad_s
        p[_P_CFI] = self.cf_bias_gain
        p[_P_GATE] = self.innovation_gate_rad
        p[_P_GATE_MAX] = self.innovation_gate_max_samples
        return p

    def warmup_kernel_params(self) -> np.ndarray:
        """The kernel parameters of the start (the witness's fast crossover)."""
        p = self.kernel_params()
        p[_P_CFK] = self.cf_warmup_gain_rad_s
        return p


@kernel("(f8[::1], f8[::1], f8, f8, f8, f8, f8, f8, f8[::1]) -> void")
def tracker_step(s, p, y, u_applied, r, roll, gyro_y, gyro_z, out):  # pragma: no cover - compiled
    """One sample of the witness and the residual tracker (Eq. 15), in place.

    Order: the witness predicts the pitch from the gyro and forms the
    innovation nu; the innovation gate (if on) or the stuck substitution
    decide the value ``y_used`` the firmware should trust; the two LESOs then
    run (the measured one on the input, or on the witness while substituting).
    """
    dt = p[_P_DT]
    b0 = p[_P_B0]
    # witness: complementary filter on the Euler pitch rate (trapezoidal)
    rate = gyro_y * math.cos(roll) - gyro_z * math.sin(roll)
    pred = s[_S_CF] + dt * (0.5 * (rate + s[_S_RATE]) - s[_S_BIAS])
    s[_S_RATE] = rate
    nu = y - pred
    gated = False
    if p[_P_GATE] > 0.0 and abs(nu) > p[_P_GATE] and s[_S_GATE_RUN] < p[_P_GATE_MAX]:
        gated = True
        s[_S_GATE_RUN] += 1.0
    else:
        s[_S_GATE_RUN] = 0.0
    # the LESO watches the input (what the forest was trained on); the gate only
    # changes what the firmware is told to trust
    y_leso = pred if s[_S_SUBST] != 0.0 else y
    y_used = pred if (s[_S_SUBST] != 0.0 or gated) else y
    if s[_S_FROZEN] == 0.0 and not gated:
        pred += dt * p[_P_CFK] * nu
        s[_S_BIAS] -= dt * p[_P_CFI] * nu
    s[_S_CF] = pred
    # measured system: LESO residual e_s (Eq. 8, 15)
    e_s = leso3_update(s[_S_ZS : _S_ZS + 3], y_leso, u_applied, dt, p[_P_B1], p[_P_B2], p[_P_B3], b0)
    # nominal closed loop driven by the same reference: residual e_n
    zn = s[_S_ZN : _S_ZN + 3]
    e_n = leso3_update(zn, s[_S_TH], s[_S_UN], dt, p[_P_B1], p[_P_B2], p[_P_B3], b0)
    td = s[_S_TD : _S_TD + 2]
    td_update(td, r, dt, p[_P_TD])
    u_n = ladrc_control(td[0], td[1], zn, p[_P_KP], p[_P_KD], b0)
    if p[_P_ACT] != 0.0:
        a = second_order_lag_update(s[_S_ACT : _S_ACT + 2], u_n, p[_P_WN], p[_P_ZETA], dt)
    else:
        a = u_n
    s[_S_UN] = a
    s[_S_TH + 1] += dt * b0 * a  # Eq. 4: theta'' = U3 / J_y
    s[_S_TH] += dt * s[_S_TH + 1]
    out[O_EL] = e_s - e_n  # Eq. 15
    out[O_ES] = e_s
    out[O_EN] = e_n
    out[O_NU] = nu
    out[O_CF] = pred
    out[O_USED] = y_used
    out[O_GATED] = 1.0 if gated else 0.0


@kernel()
def _track_loop(s, p, y, u, r, roll, gy, gz, out):  # pragma: no cover - compiled
    for k in range(y.shape[0]):
        tracker_step(s, p, y[k], u[k], r[k], roll[k], gy[k], gz[k], out[k])


def track_arrays(config: TrackerConfig, pitch_rad, u_applied_nm, reference_rad, roll_rad, gyro_y_rad_s, gyro_z_rad_s) -> np.ndarray:
    """Run a fresh tracker over whole arrays (offline, e.g. training); returns (n, N_OUT).

    Same arithmetic, sample by sample, as :class:`ResidualTracker` started on the first
    sample (its default start, :meth:`ResidualTracker.start`).
    """
    arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in (pitch_rad, u_applied_nm, reference_rad, roll_rad, gyro_y_rad_s, gyro_z_rad_s)]
    n = arrays[0].shape[0]
    if any(a.shape != (n,) for a in arrays):
        raise ValueError("track_arrays: all inputs must be 1-D arrays of one length")
    tr = ResidualTracker(config)
    out = np.empty((n, N_OUT))
    if n == 0:
        return out
    tr.start(arrays[0][0], arrays[4][0] * math.cos(arrays[3][0]) - arrays[5][0] * math.sin(arrays[3][0]))
    m = min(n, tr._warm_n)
    _track_loop(tr.state, tr._p_warm, *(a[:m] for a in arrays), out[:m])
    if m < n:
        _track_loop(tr.state, tr._p, *(a[m:] for a in arrays), out[m:])
    return out


class TrackerOutput:
    """Index names of :meth:`ResidualTracker.update`'s output vector."""

    EL, ES, EN, NU, CF, USED, GATED = O_EL, O_ES, O_EN, O_NU, O_CF, O_USED, O_GATED


class ResidualTracker:
    """Streaming Eq. 15 tracker plus gyro witness; one sample in, residuals out.

    Attributes after each :meth:`update`: ``out[TrackerOutput.EL]`` is the
    residual e_l, ``ES``/``EN`` its two parts, ``NU`` the witness innovation,
    ``CF`` the witness pitch estimate, ``USED`` the pitch the tracker trusted
    (the input, or the witness when gated or substituting), ``GATED`` 1 when
    the innovation gate rejected the sample.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = TrackerConfig() if config is None else config
        self._p = self.config.kernel_params()
        self._p_warm = self.config.warmup_kernel_params()
        self._warm_n = round(self.config.cf_warmup_s / self.config.dt_s)
        self._n = 0  # samples since the start
        self.state = np.zeros(N_STATE)
        self.out = np.zeros(N_OUT)
        self._started = False

    def reset(self, pitch_rad: float = 0.0) -> None:
        """Both models at rest on ``pitch_rad``; the witness starts there too."""
        self.state[:] = 0.0
        self.state[_S_ZS] = pitch_rad
        self.state[_S_ZN] = pitch_rad
        self.state[_S_TD] = pitch_rad
        self.state[_S_TH] = pitch_rad
        self.state[_S_CF] = pitch_rad
        self._started = True
        self._n = self._warm_n  # a reset is no start: the witness keeps its slow crossover

    def resettle(self) -> None:
        """The witness on its fast crossover again for ``cf_warmup_s`` (after a hole in the
        stream, over which it could only carry the last gyro rate on)."""
        self._n = 0

    @property
    def settle_samples(self) -> int:
        """Samples the fast crossover of :meth:`start` and :meth:`resettle` lasts."""
        return self._warm_n

    def start(self, pitch_rad: float, rate_rad_s: float) -> None:
        """Start on a vehicle in flight: both models at rest on the measured pitch, moving at the
        measured Euler pitch rate, and the witness on its fast crossover for ``cf_warmup_s``
        (no transient to settle, whatever the attitude when the tracker starts)."""
        self.reset(pitch_rad)
        for i in (_S_ZS + 1, _S_ZN + 1, _S_TD + 1, _S_TH + 1):
            self.state[i] = rate_rad_s
        self.state[_S_RATE] = rate_rad_s
        self._n = 0

    def update(self, pitch_rad: float, u_applied_nm: float, reference_rad: float, roll_rad: float, gyro_y_rad_s: float, gyro_z_rad_s: float) -> np.ndarray:
        """Feed one sample; returns the output vector (a view, overwritten next call)."""
        p = self.next_params(pitch_rad, roll_rad, gyro_y_rad_s, gyro_z_rad_s)
        tracker_step(self.state, p, pitch_rad, u_applied_nm, reference_rad, roll_rad, gyro_y_rad_s, gyro_z_rad_s, self.out)
        return self.out

    def next_params(self, pitch_rad: float, roll_rad: float, gyro_y_rad_s: float, gyro_z_rad_s: float) -> np.ndarray:
        """The kernel parameters of the next sample (the start's on the first ones), starting
        the tracker on it if it has not started; for a caller that runs :func:`tracker_step`
        itself (inside a larger kernel), then on ``state`` and ``out``, as :meth:`update` does."""
        if not self._started:
            self.start(pitch_rad, gyro_y_rad_s * math.cos(roll_rad) - gyro_z_rad_s * math.sin(roll_rad))
        if self._n < self._warm_n:
            self._n += 1
            return self._p_warm
        return self._p

    # --- witness control ---------------------------------------------------
    @property
    def frozen(self) -> bool:
        """True while the witness integrates the gyro alone."""
        return self.state[_S_FROZEN] != 0.0

    def freeze(self, pitch_rad: float | None = None) -> None:
        """Gyro only from now on, optionally re-anchored on ``pitch_rad``."""
        self.state[_S_FROZEN] = 1.0
        if pitch_rad is not None:
            self.state[_S_CF] = pitch_rad

    def substitute(self, on: bool) -> None:
        """While on, the witness pitch replaces the measurement (stuck-sensor compensation)."""
        self.state[_S_SUBST] = 1.0 if on else 0.0

    @property
    def substituting(self) -> bool:
        return self.state[_S_SUBST] != 0.0

    def thaw(self, pitch_rad: float | None = None) -> None:
        """Trust the (compensated) measurement again, optionally re-anchored."""
        self.state[_S_FROZEN] = 0.0
        if pitch_rad is not None:
            self.state[_S_CF] = pitch_rad

    @property
    def witness_pitch_rad(self) -> float:
        return float(self.state[_S_CF])

    @property
    def gyro_bias_rad_s(self) -> float:
        return float(self.state[_S_BIAS])

    def set_witness(self, pitch_rad: float, rate_rad_s: float | None = None) -> None:
        """Put the witness on ``pitch_rad`` (e.g. after rolling back to a fault's onset)."""
        self.state[_S_CF] = pitch_rad
        if rate_rad_s is not None:
            self.state[_S_RATE] = rate_rad_s

    def shift_measured_observer(self, delta_rad: float) -> None:
        """Move the measured-system LESO by ``delta_rad`` when the measurement is re-based.

        Used when compensation starts: the tracker then watches the compensated
        signal, and its observer is put where that signal is, without a transient.
        """
        self.state[_S_ZS] += delta_rad
