"""Model-free, rate-independent diagnosis on an autopilot's attitude estimate and gyro (ours).

What a PX4 streams to a companion: ATTITUDE (the EKF2 estimate, smooth, propagated with the
very gyro that HIGHRES_IMU reports) and HIGHRES_IMU, at 50-250 Hz with jittery time stamps,
and no applied control (PX4 1.14 and later). The paper's residual of Eq. 15 needs the applied
moment and a nominal model of the autopilot's own controller; neither exists here. What does:

**The gyro witness at the samples' own periods.** A complementary filter integrates the Euler
pitch rate theta_dot = q cos(phi) - r sin(phi) over each sample's own period dt_k (from the
time stamps) and pulls slowly towards the measurement (``cf_gain_rad_s``), learning the gyro
bias (``cf_bias_gain``). PX4 propagates its attitude with the IMU's delta angles, so each gyro
sample is the mean rate over the period ending at it (``gyro_integration = "newest"``).
Measured on the real logs in ``../shared/data/real-flight/`` (hover): the witness innovation
nu = y - theta_predicted then changes by 0.0001 deg per sample (RflyMAD; 0.00001 deg on the
CubeOrange), five times less than with the trapezoid rule, whose residual correlates 0.99
with |d rate| dt. The innovation's slow wander (0.02 deg) is the EKF's accelerometer
correction, spread over many samples by its output predictor.

**Detection: a step of the innovation.** A sensor fault changes the attitude output from one
sample to the next; the estimator never does. The statistic is d_k = nu_k - nu_{k-1},
against a robust scale s (1.4826 x the median |d| of the last ``baseline_s``, floored at
``scale_floor_rad``): a candidate when

    |d_k| > step_z * s + motion_factor * |rate_k - rate_{k-1}| dt_k

(the second term bounds the witness's own error when the samples are far apart and the rate
changes: a dropped attitude sample). Healthy hover on the real logs reaches 28 s at most,
so ``step_z`` is 60; the smallest fault of the acceptance tests, a 0.92 gain at -0.08 deg of
pitch, is a step of 213 s.

**Isolation, one sample later** (a delay of one period: 4 ms at 250 Hz, 20 ms at 50 Hz):

- the innovation comes back (d_{k+1} about -d_k): an **outlier** of size d_k;
- it stays (|d_{k+1}| < ``step_hold`` |d_k|): a **bias or a gain**, identified as ours does
  (onset, gyro roll-back, sizes from every sample since the onset, the class by the size
  ranges of the paper's Sec. 4, or by regression once the pitch has moved) and compensated
  (Eq. 26);
- anything else, or the IMU itself moving out of its recent range at the same time (a rate
  above ``anomaly_rate_factor`` x its recent peak and ``anomaly_rate_floor_rad_s``, or the
  specific force off its recent median by ``anomaly_accel_m_s2``: a motor failure shakes the
  vehicle first and the estimate follows), is **unknown**: reported, not compensated. A rate
  that a pitch setpoint step commanded before the onset explains (within ``manoeuvre_s``, up
  to ``manoeuvre_rate_gain`` x the steps' size: PX4's attitude loop turns an error of S rad
  into a rate of 6.5 S) is the manoeuvre, not an anomaly.

A step right after a **hole** in the stream (a period over ``hole_step_periods`` times the
median) is no evidence of a fault: across the hole the witness integrates the newest gyro
sample, the mean over its own period only, and its error is the stream's (counted in
``hole_steps``); a fault whose onset falls in a hole is missed.

A **stuck** estimate repeats its value exactly (``stuck_repeats`` times in a row): an
estimator's output never does, a frozen one always. The witness then stands in for it, and
the sensor is back when it varies again and agrees with the witness.

Every window is in seconds, every threshold in units of the innovation's own scale or in
physical units, so nothing depends on the sample rate; the minimum rate served is the
configuration's ``min_rate_hz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from aftc_companion.core.diagnosis.compensation import CompensationChain, Correction
from aftc_companion.core.diagnosis.config import DiagnoserConfig, ModelFreeConfig
from aftc_companion.core.diagnosis.identification import consistent_kind, estimate, gyro_rollback_timed, reading, regression_kind
from aftc_companion.core.diagnosis.status import Detection, DiagnosisEvent, Observation, Revision
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.history import History
from aftc_companion.core.kernels import kernel
from aftc_companion.core.samples import ImuSample

__all__ = ["ModelFreeDiagnosis", "MODEL_FREE_CAPACITY"]

#: Samples each history keeps: the baseline and the identification at up to 1 kHz.
MODEL_FREE_CAPACITY = 4096
_STANDARD_MAD = 1.4826  # MAD to standard deviation for Gaussian noise


@kernel()
def _median_abs(d):  # pragma: no cover - compiled
    """``np.median(np.abs(d))``, compiled (every sample: 40 us in NumPy at 250 samples, its
    call overhead mostly): the middle value, or the mean of the two middle ones as
    ``(a + b) / 2``, as NumPy forms it; NaN when any value is NaN, as NumPy gives."""
    a = np.abs(d)
    for v in a:
        if v != v:
            return np.nan
    return np.median(a)


@kernel("(f8[:, ::1], i8, f8, f8, f8, f8, f8, f8, f8, f8, f8) -> void")
def _push_sample(bank, k, t, dt, raw, y, nu, d, cf, rate, acc):  # pragma: no cover - compiled
    """Sample ``k`` into the nine history rows of ``bank`` (as :meth:`History.push` each)."""
    cap = bank.shape[1] // 2
    i = k % cap
    j = i + cap
    bank[0, i] = bank[0, j] = t
    bank[1, i] = bank[1, j] = dt
    bank[2, i] = bank[2, j] = raw
    bank[3, i] = bank[3, j] = y
    bank[4, i] = bank[4, j] = nu
    bank[5, i] = bank[5, j] = d
    bank[6, i] = bank[6, j] = cf
    bank[7, i] = bank[7, j] = rate
    bank[8, i] = bank[8, j] = acc


@kernel("(f8[:, ::1], i8, i8, f8, f8) -> f8")
def _step_scale(bank, count, since_gap, seconds, floor):  # pragma: no cover - compiled
    """The step's robust scale over the newest ``seconds`` of ``count`` samples, of those since
    the last gap (:meth:`ModelFreeDiagnosis.scale_rad`): ``_window`` and ``_median_abs`` in one
    call, at least ``floor``; inf while fewer than 8 samples lie in the window."""
    cap = bank.shape[1] // 2
    avail = min(since_gap, count, cap)
    if avail <= 0:
        return np.inf
    end = (count - 1) % cap + cap + 1
    times = bank[0, end - avail : end]
    n = avail - np.searchsorted(times, times[-1] - seconds)
    if n < 8:
        return np.inf
    v = _STANDARD_MAD * _median_abs(bank[5, end - n : end])
    return floor if floor > v else v  # Python's max(v, floor): NaN stays NaN


#: The engine's per-sample state (:func:`_free_step` reads and writes it): the witness's pitch and
#: gyro bias, the newest sample's time, rate and raw pitch, the raw pitch's exact repeats in a
#: row, samples and the time since the last gap, the gaps.
(_S_CF, _S_BIAS, _S_T_LAST, _S_RATE_LAST, _S_RAW_LAST, _S_REPEATS, _S_SINCE_GAP, _S_T_SINCE_GAP, _S_GAPS) = range(9)
_N_STATE = 9
#: Its parameters (the configuration's, once): gap_s, step_z, motion_factor, cf_gain_rad_s,
#: cf_bias_gain, baseline_s, scale_floor_rad, gyro_integration == "newest".
(_P_GAP, _P_STEP_Z, _P_MOTION, _P_CF_GAIN, _P_CF_BIAS, _P_BASELINE, _P_FLOOR, _P_NEWEST) = range(8)


@kernel("(f8[:, ::1], f8[::1], f8[::1], i8, f8, f8, f8, f8, f8, f8, f8, f8, f8, b1, b1, b1) -> (f8, f8, f8, f8, b1, b1)")
def _free_step(bank, st, p, k, t, y_raw, y_in, roll, gy, gz, ax, ay, az, frozen, stuck, candidate):  # pragma: no cover - compiled
    """One sample of the model-free engine's witness, step statistic and histories, in place
    (:meth:`ModelFreeDiagnosis.update`'s arithmetic, line for line): the Euler pitch rate, the
    witness's prediction and innovation nu, the step d_k, the robust threshold over the
    histories before this sample, the gate, the witness's update, the push into the nine rows
    of ``bank`` and the repeats of the raw pitch. Returns (the prediction, nu, d_k, the
    threshold, gated, whether this sample (re)started the witness: the first one, or one after
    a gap)."""
    cap = bank.shape[1] // 2
    rate = gy * math.cos(roll) - gz * math.sin(roll)
    acc = math.sqrt(ax**2 + ay**2 + az**2) if (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)) else np.nan
    dt = t - st[_S_T_LAST] if k else 0.0
    gap = k > 0 and dt > p[_P_GAP]
    restart = k == 0 or gap
    if restart:  # start, or a gap the witness cannot bridge: re-anchor on the measurement
        if gap:
            st[_S_GAPS] += 1.0
        if not stuck:
            st[_S_CF] = y_in
        pred = st[_S_CF]
        nu = 0.0
        st[_S_SINCE_GAP] = 0.0
        st[_S_T_SINCE_GAP] = t
    else:
        r_int = rate if p[_P_NEWEST] != 0.0 else 0.5 * (rate + st[_S_RATE_LAST])
        pred = st[_S_CF] + dt * (r_int - st[_S_BIAS])
        nu = y_in - pred
    d = nu - (bank[4, (k - 1) % cap] if not restart else 0.0)
    # the robust scale of the step over the last baseline_s, of the samples before this one
    scale = _step_scale(bank, k, int(st[_S_SINCE_GAP]), p[_P_BASELINE], p[_P_FLOOR])
    threshold = scale * p[_P_STEP_Z] + p[_P_MOTION] * abs(rate - (st[_S_RATE_LAST] if k else rate)) * dt
    gated = abs(d) > threshold or (candidate and not restart and abs(nu) > threshold)
    if not restart:
        if frozen or stuck or gated:
            st[_S_CF] = pred
        else:
            st[_S_CF] = pred + dt * p[_P_CF_GAIN] * nu
            st[_S_BIAS] -= dt * p[_P_CF_BIAS] * nu
    _push_sample(bank, k, t, dt, y_raw, y_in, nu, d, st[_S_CF], rate, acc)
    st[_S_T_LAST] = t
    st[_S_RATE_LAST] = rate
    # exact repeats of the raw pitch in a row: the stuck test's "the newest stuck_repeats + 1
    # are equal", without reading them back
    st[_S_REPEATS] = st[_S_REPEATS] + 1.0 if (k and y_raw == st[_S_RAW_LAST]) else 0.0
    st[_S_RAW_LAST] = y_raw
    st[_S_SINCE_GAP] += 1.0
    return pred, nu, d, threshold, gated, restart


@dataclass
class _Candidate:
    k: int  # sample of the step
    step: float  # d_k (rad)
    t_s: float
    scale: float  # the step statistic's robust scale there (rad): threshold / step_z


@dataclass
class _Identification:
    correction: int
    record: int
    reported: Detection
    onset: int
    base: float
    t_onset_s: float
    y_before: list
    witness: list


class ModelFreeDiagnosis:
    """The model-free engine: one sample in, the pitch to fly on and the events out.

    The orchestrator (:class:`~aftc_companion.core.diagnosis.Diagnoser`) owns flight phase,
    rate checks and reporting; this class holds the witness, the histories, the compensation
    chain and the record.
    """

    def __init__(self, config: DiagnoserConfig) -> None:
        self.config = config
        self.cfg: ModelFreeConfig = config.model_free
        self.reset()

    def reset(self) -> None:
        cap = MODEL_FREE_CAPACITY
        # the nine histories' buffers as the rows of one array: one compiled call pushes a
        # sample into all of them (_push_sample), one reads the robust scale (_step_scale)
        self._bank = np.zeros((9, 2 * cap))
        rows = iter(self._bank)
        self.t = History(cap, buffer=next(rows))
        self.dt = History(cap, buffer=next(rows))
        self.raw = History(cap, buffer=next(rows))  # measured pitch
        self.y = History(cap, buffer=next(rows))  # compensated pitch as the witness saw it
        self.nu = History(cap, buffer=next(rows))
        self.d = History(cap, buffer=next(rows))  # nu_k - nu_{k-1}
        self.cf = History(cap, buffer=next(rows))  # witness pitch after the update
        self.rate = History(cap, buffer=next(rows))
        self.acc = History(cap, buffer=next(rows))  # specific-force magnitude (NaN when not streamed)
        self._histories = (self.t, self.dt, self.raw, self.y, self.nu, self.d, self.cf, self.rate, self.acc)
        self.chain = CompensationChain()
        self.detections: list[Detection] = []
        self.k = 0
        # the per-sample state, which _free_step reads and writes (the properties below name it):
        # the witness's pitch and bias, the newest sample's time, rate and raw pitch, the raw
        # pitch's repeats in a row, samples and time since the start or the last gap, the gaps
        self._st = np.zeros(_N_STATE)
        self._st[[_S_T_LAST, _S_RATE_LAST, _S_RAW_LAST, _S_T_SINCE_GAP]] = math.nan
        cfg = self.cfg
        self._p = np.array([cfg.gap_s, cfg.step_z, cfg.motion_factor, cfg.cf_gain_rad_s, cfg.cf_bias_gain, cfg.baseline_s, cfg.scale_floor_rad, 1.0 if cfg.gyro_integration == "newest" else 0.0])
        self._frozen = False
        self._stuck = False
        self._holdoff_until_s = -math.inf
        self._candidate: _Candidate | None = None
        self._ident: _Identification | None = None
        self.hole_steps = 0  # steps of the innovation beyond the threshold right after a hole in the stream, not taken as candidates
        self._setpoint_last = math.nan  # the newest sample's pitch setpoint (rad; NaN: none streamed)
        self._setpoint_steps: list[tuple[float, float]] = []  # (t_s, change in rad) of the recent commanded steps

    def _state_slot(i: int, kind: type = float, doc: str = ""):  # noqa: N805 - a property factory
        def get(self):
            return kind(self._st[i])

        def set_(self, value):
            self._st[i] = value

        return property(get, set_, doc=doc)

    _cf = _state_slot(_S_CF, doc="the witness's pitch after the newest sample (rad)")
    _bias = _state_slot(_S_BIAS, doc="the witness's gyro bias (rad/s)")
    _t_last = _state_slot(_S_T_LAST, doc="the newest sample's time (s)")
    _rate_last = _state_slot(_S_RATE_LAST, doc="the newest sample's Euler pitch rate (rad/s)")
    _raw_last = _state_slot(_S_RAW_LAST, doc="the newest sample's raw pitch (rad)")
    _raw_repeats = _state_slot(_S_REPEATS, int, "the newest raw pitch equals the one before it this many times in a row")
    _since_gap = _state_slot(_S_SINCE_GAP, int, "samples since the start or the last gap")
    _t_since_gap = _state_slot(_S_T_SINCE_GAP, doc="the time of the start or of the first sample after the last gap (s)")
    gaps = _state_slot(_S_GAPS, int, "gaps in the stream the witness could not bridge (it re-anchored)")
    del _state_slot

    # --- status ---------------------------------------------------------------------
    @property
    def stuck(self) -> bool:
        return self._stuck

    @property
    def witness_pitch_rad(self) -> float:
        return self._cf

    def scale_rad(self) -> float:
        """The innovation step's robust scale over the last ``baseline_s`` (rad); inf until
        the baseline holds a few samples."""
        return _step_scale(self._bank, self.k, self._since_gap, self.cfg.baseline_s, self.cfg.scale_floor_rad)

    def _window(self, seconds: float) -> int:
        """How many of the newest samples lie within ``seconds`` of the newest, since the last gap."""
        avail = min(self._since_gap, self.k, MODEL_FREE_CAPACITY)
        if avail <= 0:
            return 0
        times = self.t.view_last(avail)
        return int(times.size - np.searchsorted(times, times[-1] - seconds, side="left"))

    def _baseline_ready(self, t_s: float) -> bool:
        return self._since_gap > 2 and t_s - self._t_since_gap >= self.cfg.baseline_s

    # --- one sample ---------------------------------------------------------------------
    def update(self, s: ImuSample, decide: bool) -> tuple[float, list[DiagnosisEvent], bool]:
        """Process one sample: (pitch to fly on, events, gated)."""
        self._note_setpoint(s.time_s, s.reference_pitch_rad)
        k = self.k
        y_raw = s.pitch_rad
        y_in = self.chain.apply(y_raw)
        # the witness, the step statistic, the gate, the histories: one compiled call
        pred, nu, d, threshold, gated, restarted = _free_step(
            self._bank, self._st, self._p, k, s.time_s, y_raw, y_in, s.roll_rad, s.gyro_y_rad_s, s.gyro_z_rad_s,
            s.accel_x_m_s2, s.accel_y_m_s2, s.accel_z_m_s2, self._frozen, self._stuck, self._candidate is not None,
        )
        if restarted:
            self._candidate = None
        for h in self._histories:
            h.count += 1
        self.k += 1
        events: list[DiagnosisEvent] = []
        if self._ident is not None:
            events += self._refine(y_raw, s.time_s)
        if decide and self._baseline_ready(s.time_s) and s.time_s >= self._holdoff_until_s:
            events += self._decide(k, s.time_s, d, threshold)
        elif not decide:
            self._candidate = None
        if self._stuck:
            theta = self._cf
        elif gated and self._ident is None:
            theta = pred  # a step not yet isolated: the witness is the better pitch for one sample
        else:
            theta = y_in
        return theta, events, gated

    def _note_setpoint(self, t_s: float, setpoint_rad: float) -> None:
        """Keep the pitch setpoint's steps of the last ``manoeuvre_s`` (a commanded manoeuvre explains the IMU's motion)."""
        cfg = self.cfg
        if math.isfinite(setpoint_rad):
            if math.isfinite(self._setpoint_last) and abs(setpoint_rad - self._setpoint_last) >= cfg.manoeuvre_step_rad:
                self._setpoint_steps.append((t_s, setpoint_rad - self._setpoint_last))
            self._setpoint_last = setpoint_rad
        while self._setpoint_steps and self._setpoint_steps[0][0] < t_s - cfg.manoeuvre_s - cfg.anomaly_window_s - 1.0:
            self._setpoint_steps.pop(0)

    # --- decisions ----------------------------------------------------------------------
    def _decide(self, k: int, t_s: float, d: float, threshold: float) -> list[DiagnosisEvent]:
        cfg = self.cfg
        if self._stuck:
            return self._check_recovery(k, t_s)
        n = cfg.stuck_repeats + 1
        if self.k >= n and self._since_gap >= n:
            if self._raw_repeats >= cfg.stuck_repeats:  # the newest n raw pitches are equal
                return self._confirm_stuck(k - cfg.stuck_repeats, t_s)
        cand = self._candidate
        if cand is not None:
            self._candidate = None
            s = cand.step
            if abs(d + s) < cfg.outlier_return * abs(s):
                return self._confirm_outlier(cand, t_s)
            if abs(d) < cfg.step_hold * abs(s) and not self._imu_anomaly(cand.k):
                return self._confirm_step(cand, k, t_s)
            return self._confirm_unknown(cand, t_s)
        if abs(d) > threshold:
            if self._after_hole(k):
                self.hole_steps += 1  # a hole in the stream is a hole: no evidence of a step fault
                return []
            self._candidate = _Candidate(k, d, t_s, threshold / cfg.step_z)
        return []

    def _after_hole(self, k: int) -> bool:
        """Sample ``k`` came more than ``hole_step_periods`` median periods after the one before it."""
        n = self._window(self.cfg.baseline_s)
        if n < 3:
            return False
        return float(self.dt[k]) > self.cfg.hole_step_periods * float(np.median(self.dt.view_last(n)))

    def _imu_anomaly(self, onset: int) -> bool:
        """The IMU itself left its recent range around the onset: the vehicle, not the sensor."""
        cfg = self.cfg
        n = min(self._window(cfg.baseline_s + cfg.anomaly_window_s), self.k)
        if n < 8:
            return False
        times = self.t.view_last(n)
        rates = self.rate.view_last(times.size)
        accs = self.acc.view_last(times.size)
        t_on = self.t[onset]
        before = times < t_on - cfg.anomaly_window_s
        near = ~before
        if not before.any():
            return False
        peak = float(np.max(np.abs(rates[before])))
        commanded = cfg.manoeuvre_rate_gain * sum(abs(step) for t, step in self._setpoint_steps if t_on - cfg.manoeuvre_s <= t <= t_on)
        if float(np.max(np.abs(rates[near]))) > max(cfg.anomaly_rate_factor * peak, cfg.anomaly_rate_floor_rad_s, commanded):
            return True
        a_before = accs[before][np.isfinite(accs[before])]
        a_near = accs[near][np.isfinite(accs[near])]
        if a_before.size and a_near.size:
            return float(np.max(np.abs(a_near - np.median(a_before)))) > cfg.anomaly_accel_m_s2
        return False

    def _hold_off(self, t_s: float, seconds: float) -> None:
        self._holdoff_until_s = t_s + seconds

    def _confirm_outlier(self, cand: _Candidate, t_s: float) -> list[DiagnosisEvent]:
        # the spike must not bias the witness or later statistics: it was gated, and its step
        # and the step back are replaced by the neighbours' level
        k = cand.k  # the spike; the decision is on the sample after it
        self.d.assign(k, [0.0, 0.0])
        self.nu.assign(k, [self.nu[k - 1]])
        self._hold_off(t_s, self.cfg.holdoff_s)
        size = math.degrees(cand.step)
        if self.config.min_report.below(FaultKind.OUTLIER, size, 0.0):  # too small to matter: observed
            return [Observation(t_s, FaultKind.OUTLIER, size, cand.t_s, size, 0.0)]
        det = Detection(t_s, FaultKind.OUTLIER, size, cand.t_s)
        self.detections.append(det)
        return [det]

    def _confirm_unknown(self, cand: _Candidate, t_s: float) -> list[DiagnosisEvent]:
        self._hold_off(t_s, self.cfg.unknown_holdoff_s)
        det = Detection(t_s, FaultKind.UNKNOWN, None, cand.t_s)
        self.detections.append(det)
        return [det]

    def _rollback(self, onset: int) -> tuple[np.ndarray, float]:
        """The gyro-only witness from ``onset`` to the newest sample, and the innovation's
        level just before the onset."""
        cfg = self.cfg
        k = self.k - 1
        rates = self.rate.range(onset - 1, k + 1)
        dts = self.dt.range(onset, k + 1)
        w = gyro_rollback_timed(self.cf[onset - 1], rates, dts, self._bias, newest=cfg.gyro_integration == "newest")
        n_base = max(1, min(cfg.base_samples, onset - 1))
        base = float(np.median(self.nu.range(onset - n_base, onset)))
        return w, base

    def _confirm_stuck(self, onset: int, t_s: float) -> list[DiagnosisEvent]:
        events = self._supersede(t_s)
        w, _ = self._rollback(onset)
        self._cf = float(w[-1])
        self._stuck = True
        self._hold_off(t_s, self.cfg.holdoff_s)
        det = Detection(t_s, FaultKind.STUCK, math.degrees(self.raw[onset]), self.t[onset])
        self.detections.append(det)
        return [*events, det]

    def _check_recovery(self, k: int, t_s: float) -> list[DiagnosisEvent]:
        """A stuck sensor is back when its output varies again and agrees with the witness."""
        cfg = self.cfg
        n = cfg.stuck_repeats + 1
        raw = self.raw.view_last(n)
        if np.any(np.diff(raw) == 0.0):
            return []
        if abs(float(raw[-1]) - self._cf) > cfg.recovery_agreement_rad:
            return []
        self._stuck = False
        self.chain.clear()
        self._hold_off(t_s, cfg.holdoff_s)
        det = Detection(t_s, FaultKind.NORMAL, None, None)
        self.detections.append(det)
        return [det]

    def _confirm_step(self, cand: _Candidate, k: int, t_s: float) -> list[DiagnosisEvent]:
        onset = cand.k
        w, base = self._rollback(onset)
        y_before = self.y.range(onset, k + 1)
        kind = self._read_kind(FaultKind.HARD_OVER, y_before, w, base)
        kind, value, deviation, se = reading(kind, y_before, w, base, cand.scale)
        corr = Correction(kind, value)
        if self.config.min_report.below(kind, deviation, se):  # too small to matter: observed, held off
            self._hold_off(t_s, self.cfg.holdoff_s)
            return [Observation(t_s, kind, corr.display(), cand.t_s, deviation, se)]
        det = Detection(t_s, kind, corr.display(), cand.t_s)
        events = self._supersede(t_s)
        index = self.chain.append(corr)
        self._frozen = True
        self._cf = float(w[-1])
        self.detections.append(det)
        self._ident = _Identification(index, len(self.detections) - 1, det, onset, base, cand.t_s, list(y_before), list(w))
        # the histories since the onset become what the compensated sensor says
        y_new = corr.apply(np.asarray(y_before))
        shift = y_new - y_before
        self.y.assign(onset, y_new)
        self.nu.assign(onset, self.nu.range(onset, k + 1) + shift)
        self.d.assign(onset, [self.d[onset] + shift[0]])
        self._hold_off(t_s, self.cfg.holdoff_s)
        return [*events, det]

    def _read_kind(self, kind: FaultKind, y_before: np.ndarray, w: np.ndarray, base: float) -> FaultKind:
        cfg = self.config
        moved = regression_kind(y_before, w, base, self.cfg.observable_span_rad)
        if moved is not None:
            return moved
        return consistent_kind(kind, y_before, w, base, gain_low_range=cfg.gain_low_range, gain_high_range=cfg.gain_high_range, min_bias_deg=cfg.min_bias_deg)

    def _supersede(self, t_s: float) -> list[DiagnosisEvent]:
        ident, self._ident = self._ident, None
        if ident is None:
            return []
        self._frozen = False
        return [Revision(t_s, ident.reported, self.detections[ident.record], "superseded")]

    def _refine(self, y_raw: float, t_s: float) -> list[DiagnosisEvent]:
        r = self._ident
        assert r is not None
        y_b = self.chain.apply_before(r.correction, y_raw)
        r.y_before.append(y_b)
        r.witness.append(self._cf)
        yb, wt = np.asarray(r.y_before), np.asarray(r.witness)
        corr = self.chain[r.correction]
        corr = Correction(corr.kind, estimate(corr.kind, yb, wt, r.base))
        self.chain.replace(r.correction, corr)
        self.detections[r.record] = replace(self.detections[r.record], size_final=corr.display())
        if t_s - r.t_onset_s < self.cfg.refine_s:
            return []
        kind = self._read_kind(corr.kind, yb, wt, r.base)
        if kind is not corr.kind:
            corr = Correction(kind, estimate(kind, yb, wt, r.base))
            self.chain.replace(r.correction, corr)
            self.detections[r.record] = replace(self.detections[r.record], kind=kind, size_final=corr.display())
        # the witness follows the compensated measurement again
        self._frozen = False
        self._ident = None
        return [Revision(t_s, r.reported, self.detections[r.record], "identified")]

    @property
    def compensating(self) -> bool:
        return bool(self.chain) or self._stuck

    @property
    def active(self) -> Correction | None:
        return self.chain.active
