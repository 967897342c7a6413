"""The paper's method and ours, as two strategies behind one interface.

The orchestrator (:class:`~aftc_companion.core.diagnosis.Diagnoser`) tracks, records and
classifies; a :class:`DiagnosisMethod` decides what a confirmed fault means and what the
firmware is told:

=========================  ==========================================  ==================================================
step                       paper (and contrast)                        ours
=========================  ==========================================  ==================================================
after every sample         nothing                                     refine the identification (``refine_s``)
extra decision points      none                                        the witness change test (GLR z >= 5.4)
decision while stuck       classify as usual                           watch only for the sensor coming back
on confirmation            RF identifiers at t_d (Eq. 25), stuck       onset, gyro roll-back, size from every sample
                           replaced by the witness frozen at t_d       since the onset, class re-read, compensation
theta_AFTC                 the compensated measurement (Eq. 26)        the tracker's trusted pitch (gated, or the
                                                                        witness until identification holds 10 samples)
=========================  ==========================================  ==================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from aftc_companion.core.diagnosis.compensation import Correction
from aftc_companion.core.diagnosis.config import DiagnoserConfig, Method
from aftc_companion.core.diagnosis.identification import (
    change_onset,
    consistent_kind,
    estimate,
    gyro_rollback,
    is_noise,
    reading,
    spike_onset,
    stuck_onset,
)
from aftc_companion.core.diagnosis.state import DiagnosisState
from aftc_companion.core.diagnosis.status import Detection, DiagnosisEvent, Observation, Revision
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.feature_sets import HISTORY_SAMPLES
from aftc_companion.core.forest import ForestRegressorRuntime
from aftc_companion.core.tracker import TrackerOutput
from aftc_companion.core.witness import NOISE_FLOOR_RAD, witness_glr

__all__ = ["WINDOW", "DiagnosisMethod", "PaperMethod", "OursMethod", "method_for"]

#: Samples of the e_l window (0.2 s at 1 kHz); also the hold-off after a confirmation.
WINDOW = 200
_DEG = math.pi / 180.0
#: Pre-onset samples that set an outlier's baseline.
_OUTLIER_BASELINE_SAMPLES = 20


#: A fault that began during the start's hold-off: the innovation's level is taken over this
#: many samples after the witness settled (0.1 s at 1 kHz), the onset looked for after them.
_EARLY_BASELINE_SAMPLES = 100
#: ... and the baseline counts as moved when its two ends differ by more than this many
#: standard errors.
_SHIFT_Z = 6.0
_ANY_SAMPLE = -(1 << 62)  # no floor on the samples an onset's baseline may use
#: A step the witness took in is forgotten after this many of its time constants (5 % left).
_FORGET_TIME_CONSTANTS = 3.0
#: A step in the hold-off is looked for at least this many samples from its ends.
_EDGE_SAMPLES = 20


def _early_level(nu, lo: int, m: int) -> tuple[float, float, bool]:
    """The innovation's level over the ``m`` samples after the start's witness settled (sample
    ``lo``), its noise there, and whether the level moved (``_SHIFT_Z`` standard errors) as the
    witness settled: within those samples, or before them (the witness settles on the
    measurement, so the innovation's level starts at 0: a level away from it is a step the
    witness has begun to take in)."""
    early = nu.range(lo, lo + m)
    level = float(np.mean(early))
    noise = max(float(np.std(early)), NOISE_FLOOR_RAD)
    h = m // 2
    moved = abs(float(np.mean(early[h:])) - float(np.mean(early[:h]))) > _SHIFT_Z * noise * math.sqrt(2.0 / h)
    return level, noise, moved or abs(level) > _SHIFT_Z * noise / math.sqrt(m)


def _mean_shift(x: np.ndarray, edge: int) -> tuple[int, float]:
    """The most likely split of ``x`` into two levels (the index of the second's first sample,
    at least ``edge`` from either end) and its two-sample z: the difference of the two means
    over its standard error from the pooled standard deviation."""
    n = x.size
    c, c2 = np.cumsum(x), np.cumsum(x * x)
    j = np.arange(edge, n - edge + 1)
    n1, n2 = j.astype(float), (n - j).astype(float)
    m1, m2 = c[j - 1] / n1, (c[-1] - c[j - 1]) / n2
    sd = np.sqrt(np.maximum(c2[-1] - n1 * m1 * m1 - n2 * m2 * m2, 0.0) / (n - 2))
    z = np.abs(m2 - m1) / np.maximum(sd * np.sqrt(1.0 / n1 + 1.0 / n2), NOISE_FLOOR_RAD * 1e-3)
    i = int(np.argmax(z))
    return int(j[i]), float(z[i])


class DiagnosisMethod(Protocol):
    """What differs between the paper's method and ours (see the module docstring)."""

    def reset(self) -> None: ...

    def after_sample(self, st: DiagnosisState, pitch_rad: float, witness_rad: float, t_s: float) -> list[DiagnosisEvent]: ...

    def hold_off_ended(self, st: DiagnosisState) -> None:
        """The start's hold-off has just ended (before its first decision)."""
        ...

    def change_statistic(self, st: DiagnosisState, z: float | None = None) -> tuple[float | None, bool]:
        """(statistic for the decider, whether it has just crossed its threshold); ``z`` the
        statistic when the sample's kernel computed it (:meth:`change_in_step`)."""
        ...

    def change_in_step(self, st: DiagnosisState) -> bool:
        """Before a sample: its statistic can come from the sample's kernel (nothing between
        the push and :meth:`change_statistic` will touch the histories)."""
        ...

    @property
    def watches_samples(self) -> bool:
        """:meth:`after_sample` has something to do."""
        ...

    def decide_while_stuck(self, st: DiagnosisState, k: int, t_s: float) -> list[DiagnosisEvent] | None:
        """The events of a decision point while stuck, or None to classify as usual."""
        ...

    def confirm(self, st: DiagnosisState, kind: FaultKind, k: int, t_s: float, features: np.ndarray) -> list[DiagnosisEvent]: ...

    def theta(self, st: DiagnosisState, out: np.ndarray, y_in: float, k: int) -> float: ...


class PaperMethod:
    """The paper's Sec. 3: sizes from the RF identifiers at the decision, then fixed (Eq. 25-26)."""

    def __init__(self, config: DiagnoserConfig, hard_over: ForestRegressorRuntime, slow_varying: ForestRegressorRuntime) -> None:
        self.config = config
        self.hard_over = hard_over
        self.slow_varying = slow_varying

    def reset(self) -> None:
        pass

    watches_samples = False

    def after_sample(self, st, pitch_rad, witness_rad, t_s):
        return []

    def hold_off_ended(self, st):
        pass

    def change_statistic(self, st, z=None):
        return None, False

    def change_in_step(self, st):
        return False

    def decide_while_stuck(self, st, k, t_s):
        return None

    def confirm(self, st, kind, k, t_s, features):
        size = None
        if kind is FaultKind.HARD_OVER:
            size = float(self.hard_over.predict(features)[0])  # Delta_est(t_d), Eq. 25
            st.chain.append(Correction(kind, size * _DEG))
        elif kind is FaultKind.SLOW_VARYING:
            size = float(self.slow_varying.predict(features)[0])  # K_est(t_d), Eq. 25
            if size > 0:
                st.chain.append(Correction(kind, size))
        elif kind is FaultKind.STUCK:
            st.tracker.freeze()  # theta_est of Eq. 26: the witness from t_d on
            st.tracker.substitute(True)
            st.stuck = True
            size = math.degrees(st.signals.y[st.k - 1])
        elif kind is FaultKind.OUTLIER:
            size = math.degrees(float(np.max(np.abs(st.signals.nu.last(self.config.hop_samples)))))
        det = Detection(t_s, kind, size)
        st.record(det)
        return [det]

    def theta(self, st, out, y_in, k):
        return y_in


@dataclass
class _Identification:
    """A bias or gain being identified, from its onset until ``refine_s`` after it."""

    correction: int  # index in the compensation chain
    record: int  # index of its detection in the record
    reported: Detection  # the detection as confirmed
    onset: int
    base: float  # pre-onset mean of nu (rad)
    noise: float  # pre-onset std of nu (rad)
    y_before: list  # chain output without this correction, from the onset on
    witness: list  # gyro-only witness pitch, from the onset on


class OursMethod:
    """Ours: the witness change test, onset-traced identification, withdrawal, recovery."""

    def __init__(self, config: DiagnoserConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._z_prev = -math.inf
        self._ident: _Identification | None = None
        # (the first sample of a step the innovation made during the start's hold-off, the
        # sample by which the witness will have forgotten it): see hold_off_ended
        self._taken_in: tuple[int, int] | None = None

    # --- every sample -------------------------------------------------------------------
    @property
    def watches_samples(self) -> bool:
        return self._ident is not None

    def after_sample(self, st, pitch_rad, witness_rad, t_s):
        if self._ident is None:
            return []
        return self._refine(st, pitch_rad, witness_rad, t_s)

    def hold_off_ended(self, st):
        """Did the innovation move during the start's hold-off (a fault began while no decision
        could be taken)? Then the slow witness has been taking it in since, and goes on doing so
        for about three of its time constants (1 / ``cf_gain_rad_s``): a gain sized in that time
        against the witness is a ratio to an anchor on the faulty measurement, and reads near 1
        or even the wrong way (0.97 for a 1.08 gain, 1.02 for a 0.91 one, stacked three to six
        times: up to 1.6 x the error without a companion in a sweep of late starts). Until then
        a gain is observed, not compensated, unless its onset comes within ``WINDOW`` samples
        of the step's start (the step itself, caught as the hold-off ended, or placed back in
        the hold-off by ``_onset``). The step is the level moving as the witness settled, or the
        most likely split of the innovation since then into two levels, ``_SHIFT_Z`` standard
        errors apart (healthy starts: at most 4.8 in 160, 8 seeds)."""
        lo, m = st.tracker.settle_samples, _EARLY_BASELINE_SAMPLES
        end = st.k
        if lo + 2 * m > end:
            return
        nu = st.signals.nu
        _, _, as_settled = _early_level(nu, lo, m)
        if as_settled:
            start = lo
        else:
            j, z = _mean_shift(nu.range(lo, end), _EDGE_SAMPLES)
            if z <= _SHIFT_Z:
                return
            start = lo + j
        gain = self.config.tracker.cf_gain_rad_s
        self._taken_in = (start, end + (math.ceil(_FORGET_TIME_CONSTANTS / (gain * st.dt_s)) if gain > 0 else 1 << 62))

    def change_in_step(self, st):
        # the identification (after_sample) may rewrite nu, or withdraw, before the statistic
        return self._ident is None and self.config.sequential.change_threshold is not None and not st.stuck and st.k + 1 >= HISTORY_SAMPLES

    def change_statistic(self, st, z=None):
        """The witness GLR z-score of the newest sample (once the 1 s baseline holds real
        samples), and whether it has just reached the change threshold. Cheap (~2 us):
        it runs every sample, the forest only on the grid and on these crossings."""
        threshold = self.config.sequential.change_threshold
        if threshold is None or st.stuck or st.k < HISTORY_SAMPLES:
            self._z_prev = -math.inf
            return None, False
        z = float(witness_glr(st.signals.nu.view_last(HISTORY_SAMPLES))) if z is None else float(z)
        rising = z >= threshold > self._z_prev
        self._z_prev = z
        return z, rising

    def theta(self, st, out, y_in, k):
        theta = float(out[TrackerOutput.USED])
        if self._ident is not None and k - self._ident.onset < self.config.identify_min_samples:
            # confirmed within a few samples of the onset (the change test can fire on the first
            # one): the size is known to a sample's noise only, so fly on the gyro witness, as
            # the innovation gate would, until the identification holds enough samples
            theta = float(out[TrackerOutput.CF])
        return theta

    # --- decisions ----------------------------------------------------------------------
    def decide_while_stuck(self, st, k, t_s):
        """A dead sensor tells nothing new; a stuck one is back when its raw output varies
        again and agrees with the witness."""
        cfg = self.config
        sig = st.signals
        raw = sig.raw.last(cfg.hop_samples + 1)
        if np.any(np.diff(raw) == 0.0):
            return []
        err = float(np.mean(raw[1:] - sig.cf.last(cfg.hop_samples)))
        gate = cfg.tracker.innovation_gate_rad
        if abs(err) > gate or gate == 0.0:
            return []
        st.stuck = False
        st.tracker.substitute(False)
        st.tracker.thaw()
        st.tracker.shift_measured_observer(float(raw[-1] - sig.y[k]))
        st.chain.clear()
        st.decider.reset()
        st.holdoff_until = k + WINDOW
        det = Detection(t_s, FaultKind.NORMAL, None, None)
        st.record(det)
        return [det]

    def confirm(self, st, kind, k, t_s, features):
        cfg = self.config
        sig = st.signals
        onset, baseline_from = self._onset(st, kind, k)
        onset_t = t_s - (k - onset) * st.dt_s  # on the vehicle's clock: sample k is at t_s
        st.decider.reset()
        st.holdoff_until = k + WINDOW
        if kind is FaultKind.OUTLIER:
            nu = sig.nu[onset]
            base = float(np.median(sig.nu.range(onset - _OUTLIER_BASELINE_SAMPLES, onset)))
            size = math.degrees(nu - base)
            if cfg.min_report.below(kind, size, 0.0):  # within the noise's tail: observed, the window held off
                return [Observation(t_s, kind, size, onset_t, size, 0.0)]
            # the spike must not bias later baselines: replace it by its neighbours
            nb = [sig.y[onset - 1], sig.y[onset + 1] if onset + 1 <= k else sig.y[onset - 1]]
            sig.y.assign(onset, [0.5 * (nb[0] + nb[1])])
            sig.nu.assign(onset, [base])
            st.holdoff_until = onset + WINDOW
            det = Detection(t_s, kind, math.degrees(nu - base), onset_t)
            st.record(det)
            return [det]
        before_onset = sig.nu.range(max(onset - cfg.baseline_samples, baseline_from), onset)
        base = float(np.mean(before_onset))
        # roll the witness back to the onset and integrate the gyro alone since
        w = gyro_rollback(sig.cf[onset - 1], sig.rate.range(onset - 1, k + 1), st.dt_s, st.tracker.gyro_bias_rad_s)
        y_before = sig.y.range(onset, k + 1)
        if kind is not FaultKind.STUCK:
            kind = self._consistent(kind, y_before, w, base)
            if kind is FaultKind.SLOW_VARYING and self._taking_in(k, onset):
                # a gain after a step of the hold-off, while the witness takes it in
                # (hold_off_ended): its size is a ratio of the measurement to a witness that
                # took part of it in, off even in sign (harm runs 149, 163): observed, not
                # compensated (a bias's estimate is off in size only, and kept)
                return []
            noise = max(float(np.std(before_onset)), NOISE_FLOOR_RAD)
            kind, value, deviation, se = reading(kind, y_before, w, base, noise)
            corr = Correction(kind, value)
            if cfg.min_report.below(kind, deviation, se):  # too small to matter
                return [Observation(t_s, kind, corr.display(), onset_t, deviation, se)]
        st.tracker.freeze(float(w[-1]))
        events = self._supersede(st, t_s)
        if kind is FaultKind.STUCK:
            st.stuck = True
            st.tracker.substitute(True)
            st.tracker.shift_measured_observer(float(w[-1] - y_before[-1]))
            sig.y.assign(onset, w)
            sig.nu.assign(onset, np.full(w.size, base))
            det = Detection(t_s, kind, math.degrees(float(np.mean(y_before))), onset_t)
            st.record(det)
            return [*events, det]
        det = Detection(t_s, kind, corr.display(), onset_t)
        index = st.chain.append(corr)
        self._ident = _Identification(index, st.record(det), det, onset, base, noise, list(y_before), list(w))
        st.rewrite_since(onset, corr.apply(np.asarray(y_before)))
        return [*events, det]

    # --- internals ----------------------------------------------------------------------
    def _onset(self, st: DiagnosisState, kind: FaultKind, k: int) -> tuple[int, int]:
        """(the onset's sample index, the oldest sample its baseline may use: ``_ANY_SAMPLE``
        unless it was placed from where the start's witness had settled)."""
        sig = st.signals
        n = min(self.config.onset_search_samples, k)
        if kind is FaultKind.STUCK:
            j = stuck_onset(sig.y.range(k - n, k + 1))
            if j is not None:
                return k - n + j, _ANY_SAMPLE
        nu = sig.nu.range(k - n, k + 1)
        if kind is FaultKind.OUTLIER:
            return k - n + spike_onset(nu), _ANY_SAMPLE
        base = float(np.mean(sig.nu.range(k - n - self.config.baseline_samples, k - n)))
        j = change_onset(nu, base)
        lo = st.tracker.settle_samples
        m = _EARLY_BASELINE_SAMPLES
        if k - n - self.config.baseline_samples < st.start_holdoff and lo + 2 * m <= k - n:
            # soon after the start the baseline reaches back into the hold-off: if the innovation
            # moved within it (its newest tenth of a second against its first after the witness
            # settled), the fault began during the hold-off, before the window, and the witness
            # has been taking it in since; a rollback from the window sized it from a witness
            # already on the faulty measurement (gains off in sign: harm run 149). Then the onset
            # is looked for from where the witness had settled, on the level found there; not
            # where the level itself moved as the witness settled (the fault began then, and no
            # stretch of the stream tells the witness's truth from it).
            level, noise, as_settled = _early_level(sig.nu, lo, m)
            late = sig.nu.range(k - n - m, k - n)
            if not as_settled and abs(float(np.mean(late)) - level) > _SHIFT_Z * noise * math.sqrt(2.0 / m):
                return lo + m + change_onset(sig.nu.range(lo + m, k + 1), level), lo
        return k - n + j, _ANY_SAMPLE

    def _taking_in(self, k: int, onset: int) -> bool:
        """Sample ``k`` is in the time the witness takes in a step of the start's hold-off, and
        ``onset`` is after that step's start (not the step itself)."""
        t = self._taken_in
        return t is not None and k < t[1] and onset > t[0] + WINDOW

    def _consistent(self, kind: FaultKind, y_before: np.ndarray, witness: np.ndarray, base: float) -> FaultKind:
        cfg = self.config
        return consistent_kind(kind, y_before, witness, base, gain_low_range=cfg.gain_low_range, gain_high_range=cfg.gain_high_range, min_bias_deg=cfg.min_bias_deg)

    def _supersede(self, st: DiagnosisState, t_s: float) -> list[DiagnosisEvent]:
        """A new bias, gain or stuck sensor confirmed while one is still being identified: that
        identification ends where it stands."""
        ident, self._ident = self._ident, None
        if ident is None:
            return []
        return [Revision(t_s, ident.reported, st.detections[ident.record], "superseded")]

    def _refine(self, st: DiagnosisState, pitch_rad: float, witness_rad: float, t_s: float) -> list[DiagnosisEvent]:
        r = self._ident
        assert r is not None
        cfg = self.config
        y_b = st.chain.apply_before(r.correction, pitch_rad)
        r.y_before.append(y_b)
        r.witness.append(witness_rad)
        k = st.k - 1
        corr = st.chain[r.correction]
        if (k - r.onset) % cfg.hop_samples == 0:
            old = corr.value
            corr = Correction(corr.kind, estimate(corr.kind, np.asarray(r.y_before), np.asarray(r.witness), r.base))
            st.chain.replace(r.correction, corr)
            delta = corr.apply(y_b) - (y_b - old if corr.kind is FaultKind.HARD_OVER else y_b / old)
            st.tracker.shift_measured_observer(float(delta))
            st.detections[r.record] = replace(st.detections[r.record], size_final=corr.display())
        if (k - r.onset) * st.dt_s < cfg.refine_s:
            return []
        yb, wt = np.asarray(r.y_before), np.asarray(r.witness)
        step = estimate(FaultKind.HARD_OVER, yb, wt, r.base)  # the step, whatever its class
        if is_noise(step, r.noise, yb.size, cfg.withdraw_below_z):
            return self._withdraw(st, r, t_s)
        kind = self._consistent(corr.kind, yb, wt, r.base)
        if kind is not corr.kind:
            # same step, other reading: switch the correction without a jump now
            before = corr.apply(y_b)
            corr = Correction(kind, estimate(kind, yb, wt, r.base))
            st.chain.replace(r.correction, corr)
            st.tracker.shift_measured_observer(float(corr.apply(y_b) - before))
            st.detections[r.record] = replace(st.detections[r.record], kind=kind, size_final=corr.display())
        st.tracker.thaw()
        self._ident = None
        return [Revision(t_s, r.reported, st.detections[r.record], "identified")]

    def _withdraw(self, st: DiagnosisState, r: _Identification, t_s: float) -> list[DiagnosisEvent]:
        """Undo a correction that identification found to be noise: histories, observer, chain."""
        st.rewrite_since(r.onset, np.asarray(r.y_before))
        st.chain.remove(r.correction)
        st.tracker.thaw()
        st.decider.reset()
        self._ident = None
        det = Detection(t_s, FaultKind.NORMAL, None, None, withdrawn=r.reported.kind)
        st.record(det)
        return [Revision(t_s, r.reported, st.detections[r.record], "withdrawn"), det]


def method_for(config: DiagnoserConfig, models) -> DiagnosisMethod:
    """The strategy of ``config.method``; the paper's needs the two RF identifiers."""
    if config.method is Method.OURS:
        return OursMethod(config)
    if models.hard_over is None or models.slow_varying is None:
        raise ValueError("the paper method needs the hard_over and slow_varying identifiers")
    return PaperMethod(config, models.hard_over, models.slow_varying)
