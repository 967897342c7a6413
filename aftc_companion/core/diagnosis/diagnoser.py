"""The streaming diagnoser and compensator (paper Sec. 3, Fig. 3, Eq. 25-26).

One :class:`ImuSample` in per firmware step, one compensated pitch
theta_AFTC out. Inside, in this order:

1. the current compensation chain maps the measured pitch to y_in
   (bias subtracted, gain divided; a stuck sensor is replaced by the gyro
   witness, Eq. 26);
2. the :class:`~aftc_companion.core.tracker.ResidualTracker` updates the residual
   e_l (Eq. 15) and the witness innovation nu;
3. every hop (20 ms) on the online window grid, the feature vector of the
   last window goes through the compiled random forest (Eq. 22) and the
   sequential decider (Eq. 23-24, Algorithm 1) or the sliding-window
   contrast;
4. a confirmed fault is identified and added to the compensation chain.

Two methods, selected by :attr:`DiagnoserConfig.method`:

``paper``
    The paper's: features of e_l only (Eq. 16), decider in the paper's mode,
    sizes from the RF identifiers at the decision (Delta_est(t_d),
    K_est(t_d)), compensation fixed from then on (Eq. 26), stuck replaced by
    the gyro witness frozen at the decision.
``witness`` (ours; each change documented in ``docs/diagnosis.md``)
    Features of e_l plus the gyro-witness features; a confirmed fault is
    traced back to its onset (change point of nu); the witness is rolled
    back to the onset and integrates the gyro alone, which identifies the
    size from every sample since the onset and refines it for
    :attr:`DiagnoserConfig.refine_s`; the chain then holds the correction and
    the decider restarts on the compensated signal, so a second fault
    (Table 8) is a new change; an innovation gate replaces a wildly
    implausible sample by the witness pitch until the decision.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.feature_sets import HISTORY_SAMPLES, FeatureSet, compute_features_one, feature_names
from aftc_companion.core.diagnosis.config import DiagnoserConfig, Method
from aftc_companion.core.forest import ForestRegressorRuntime, ForestRuntime
from aftc_companion.core.history import History
from aftc_companion.core.samples import ImuSample
from aftc_companion.core.decision import Decider, SequentialConfig, SequentialDecider, SlidingWindowConfig, SlidingWindowDecider
from aftc_companion.core.tracker import ResidualTracker, TrackerConfig, TrackerOutput
from aftc_companion.core.witness import NOISE_FLOOR_RAD, witness_glr

__all__ = [
    "DiagnoserModels",
    "Diagnoser",
    "DiagnoserOutput",
    "Detection",
    "FaultStatus",
]

WINDOW = 200
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class DiagnoserModels:
    """The forests a diagnoser runs; feature names must match the method's set."""

    classifier: ForestRuntime
    feature_names: tuple[str, ...]
    hard_over: ForestRegressorRuntime | None = None
    slow_varying: ForestRegressorRuntime | None = None
    manifests: dict = field(default_factory=dict)


@dataclass
class Detection:
    """A confirmed diagnosis change: ``{t_s, kind, size_est}`` in the simulate JSON.

    ``size_est`` is the size identified at the decision (the paper's
    Delta_est(t_d)); ``size_final`` the size once identification has finished
    refining (ours; equal to ``size_est`` for the paper's method). ``kind`` is
    the class once identification has finished: at a constant pitch a bias and
    a gain are the same step, and ours re-examines the two with the refined
    size (``kind_at_decision`` keeps the class confirmed at ``t_s``).
    """

    t_s: float
    kind: FaultKind
    size_est: float | None  # display units: deg (hard_over, stuck, outlier) or gain
    onset_t_s: float | None = None
    size_final: float | None = None
    kind_at_decision: FaultKind | None = None
    withdrawn: FaultKind | None = None  # kind NORMAL: the confirmed class identification found to be noise

    def __post_init__(self) -> None:
        if self.size_final is None:
            self.size_final = self.size_est
        if self.kind_at_decision is None:
            self.kind_at_decision = self.kind

    def to_json(self) -> dict:
        return {
            "t_s": self.t_s,
            "kind": self.kind.label,
            "size_est": self.size_est,
            "size_final": self.size_final,
            "kind_at_decision": self.kind_at_decision.label,
            "onset_t_s": self.onset_t_s,
            "withdrawn": None if self.withdrawn is None else self.withdrawn.label,
        }


@dataclass(frozen=True)
class FaultStatus:
    """Snapshot of the diagnoser for reporting (STATUSTEXT, NAMED_VALUE_*)."""

    t_s: float
    kind: FaultKind  # the fault being compensated, NORMAL when none
    size_est: float | None
    confidence: float
    probabilities: np.ndarray | None
    gated: bool
    compensating: bool


@dataclass(frozen=True)
class DiagnoserOutput:
    """What one sample produced. ``theta_aftc_rad`` is None when the input was unusable."""

    theta_aftc_rad: float | None
    status: FaultStatus
    detection: Detection | None = None


@dataclass
class _Correction:
    kind: FaultKind
    value: float  # bias (rad) or gain

    def apply(self, y):
        if self.kind is FaultKind.HARD_OVER:
            return y - self.value  # Eq. 26
        if self.kind is FaultKind.SLOW_VARYING:
            return y / self.value  # Eq. 26
        return y

    def display(self) -> float:
        return math.degrees(self.value) if self.kind is FaultKind.HARD_OVER else self.value


@dataclass
class _Refinement:
    correction: _Correction
    detection: Detection
    onset: int
    base: float
    noise: float  # std of nu before the onset (rad)
    y_before: list  # chain output without this correction, from the onset on
    witness: list  # gyro-only witness pitch, from the onset on


class Diagnoser:
    """Streaming fault diagnosis and compensation for one vehicle.

    Parameters
    ----------
    models : the forests (see :func:`load_models`).
    config : method and tuning; defaults to ours.
    """

    def __init__(self, models: DiagnoserModels, config: DiagnoserConfig | None = None) -> None:
        self.config = DiagnoserConfig() if config is None else config
        expected = feature_names(self.config.feature_set)
        if tuple(models.feature_names) != expected:
            raise ValueError(f"models were trained on another feature set than the '{self.config.method}' method uses")
        if self.config.method is not Method.OURS and (models.hard_over is None or models.slow_varying is None):
            raise ValueError("the paper method needs the hard_over and slow_varying identifiers")
        self.models = models
        self._change_test = self.config.method is Method.OURS and self.config.decision == "sequential" and self.config.sequential.change_threshold is not None
        self.reset()

    def reset(self) -> None:
        cfg = self.config
        self.tracker = ResidualTracker(cfg.tracker)
        self.decider: Decider = SequentialDecider(cfg.sequential) if cfg.decision == "sequential" else SlidingWindowDecider(cfg.sliding)
        self._el = History(4096)
        self._y = History(4096)
        self._nu = History(4096)
        self._cf = History(4096)
        self._rate = History(4096)
        self._k = 0
        self._z_prev = -math.inf
        self._dt = cfg.tracker.dt_s
        self._chain: list[_Correction] = []
        self._stuck = False
        self._refine: _Refinement | None = None
        self._holdoff_until = 0
        self._last_t = -math.inf
        self.detections: list[Detection] = []
        self.invalid_samples = 0
        self._raw = History(4096)
        self._status = FaultStatus(0.0, FaultKind.NORMAL, None, 1.0, None, False, False)

    # --- public ----------------------------------------------------------------
    @property
    def status(self) -> FaultStatus:
        return self._status

    def update(self, sample: ImuSample) -> DiagnoserOutput:
        """Process one sample; never raises on bad data (it is counted and refused)."""
        if not sample.is_finite() or sample.time_s <= self._last_t:
            self.invalid_samples += 1
            return DiagnoserOutput(None, self._status)
        self._last_t = sample.time_s
        k = self._k
        if k == 0:
            self._y.reset(sample.pitch_rad)
        y_in = self._apply_chain(sample.pitch_rad)
        out = self.tracker.update(y_in, sample.u_pitch_nm, sample.reference_pitch_rad, sample.roll_rad, sample.gyro_y_rad_s, sample.gyro_z_rad_s)
        if self._stuck:
            y_in = float(out[TrackerOutput.USED])
        self._el.push(out[TrackerOutput.EL])
        self._y.push(y_in)
        self._nu.push(out[TrackerOutput.NU])
        self._cf.push(out[TrackerOutput.CF])
        self._rate.push(sample.gyro_y_rad_s * math.cos(sample.roll_rad) - sample.gyro_z_rad_s * math.sin(sample.roll_rad))
        self._raw.push(sample.pitch_rad)
        self._k += 1
        detection = None
        if self.config.method is Method.OURS and self._refine is not None:
            detection = self._refine_step(sample.pitch_rad, float(out[TrackerOutput.CF]), sample.time_s)
        probs = None
        change, rising = self._change_step()
        on_grid = k >= WINDOW - 1 and (k - (WINDOW - 1)) % self.config.hop_samples == 0
        # the hop grid, plus the sample where the witness change statistic crosses its threshold
        decide = (on_grid or rising) and k >= self._holdoff_until
        if decide and self._stuck and self.config.method is Method.OURS:
            # a dead sensor tells nothing new; watch only for it coming back
            detection = self._check_recovery(k, sample.time_s)
        elif decide:
            probs = self._classify()
            st = self.decider.update(probs, sample.time_s, change_statistic=change, sprt=on_grid)
            if st.changed and st.kind is not FaultKind.NORMAL:
                detection = self._confirm(st.kind, k, sample.time_s)
        theta = float(out[TrackerOutput.USED]) if self.config.method is Method.OURS else y_in
        if self._refine is not None and k - self._refine.onset < self.config.identify_min_samples:
            # confirmed within a few samples of the onset (the change test can fire on the first
            # one): the size is known to a sample's noise only, so fly on the gyro witness, as
            # the innovation gate would, until the identification holds enough samples
            theta = float(out[TrackerOutput.CF])
        self._status = self._snapshot(sample.time_s, probs, bool(out[TrackerOutput.GATED]))
        return DiagnoserOutput(theta, self._status, detection)

    # --- internals -------------------------------------------------------------
    def _apply_chain(self, y: float) -> float:
        for c in self._chain:
            y = c.apply(y)
        return y

    def _classify(self) -> np.ndarray:
        fs = self.config.feature_set
        el = self._el.last(WINDOW)
        if fs is FeatureSet.PAPER:
            x = compute_features_one(fs, el)
        else:
            x = compute_features_one(fs, el, self._y.last(HISTORY_SAMPLES), self._nu.last(HISTORY_SAMPLES))
        self._x = x
        p = self.models.classifier.predict_proba(x)[0]
        full = np.zeros(len(FaultKind))
        full[self.models.classifier.classes] = p
        return full

    def _change_step(self) -> tuple[float | None, bool]:
        """The witness GLR z-score of the newest sample (once the 1 s baseline holds real
        samples), and whether it has just reached the change threshold. Cheap (~2 us):
        it runs every sample, the forest only on the grid and on these crossings."""
        threshold = self.config.sequential.change_threshold
        if not self._change_test or self._stuck or self._k < HISTORY_SAMPLES:
            self._z_prev = -math.inf
            return None, False
        z = float(witness_glr(self._nu.view_last(HISTORY_SAMPLES)))
        rising = z >= threshold > self._z_prev
        self._z_prev = z
        return z, rising

    def _snapshot(self, t: float, probs, gated: bool) -> FaultStatus:
        active = [c for c in self._chain if c.kind in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING)]
        if self._stuck:
            kind, size = FaultKind.STUCK, None
        elif active:
            kind, size = active[-1].kind, active[-1].display()
        else:
            kind, size = FaultKind.NORMAL, None
        conf = float(probs[int(kind)]) if probs is not None else self._status.confidence
        return FaultStatus(t, kind, size, conf, probs, gated, bool(self._chain) or self._stuck)

    def _confirm(self, kind: FaultKind, k: int, t: float) -> Detection:
        if self.config.method is not Method.OURS:
            det = self._confirm_paper(kind, t)
        else:
            det = self._confirm_witness(kind, k, t)
        self.detections.append(det)
        return det

    # paper: Eq. 25-26 with the RF identifiers at t_d
    def _confirm_paper(self, kind: FaultKind, t: float) -> Detection:
        size = None
        if kind is FaultKind.HARD_OVER:
            size = float(self.models.hard_over.predict(self._x)[0])
            self._chain.append(_Correction(kind, size * _DEG))
        elif kind is FaultKind.SLOW_VARYING:
            size = float(self.models.slow_varying.predict(self._x)[0])
            if size > 0:
                self._chain.append(_Correction(kind, size))
        elif kind is FaultKind.STUCK:
            self.tracker.freeze()
            self.tracker.substitute(True)
            self._stuck = True
            size = math.degrees(self._y[self._k - 1])
        elif kind is FaultKind.OUTLIER:
            size = math.degrees(float(np.max(np.abs(self._nu.last(self.config.hop_samples)))))
        return Detection(t, kind, size)

    # ours: onset, roll-back, identification from every sample since the onset
    def _onset(self, kind: FaultKind, k: int) -> int:
        n = min(self.config.onset_search_samples, k)
        y = self._y.range(k - n, k + 1)
        if kind is FaultKind.STUCK:
            d = np.diff(y)
            run = 0
            for v in d[::-1]:
                if v != 0.0:
                    break
                run += 1
            if run >= 3:
                return k - run
        nu = self._nu.range(k - n, k + 1)
        if kind is FaultKind.OUTLIER:
            return k - n + int(np.argmax(np.abs(nu - np.median(nu))))
        base = float(np.mean(self._nu.range(k - n - self.config.baseline_samples, k - n)))
        c = np.cumsum((nu - base)[::-1])[::-1]  # sum from j to k
        lengths = np.arange(n + 1, 0, -1)
        return k - n + int(np.argmax(np.abs(c) / np.sqrt(lengths)))

    def _confirm_witness(self, kind: FaultKind, k: int, t: float) -> Detection:
        cfg = self.config
        onset = self._onset(kind, k)
        onset_t = onset * self._dt
        self.decider.reset()
        self._holdoff_until = k + WINDOW
        if kind is FaultKind.OUTLIER:
            nu = self._nu[onset]
            base = float(np.median(self._nu.range(onset - 20, onset)))
            size = math.degrees(nu - base)
            # the spike must not bias later baselines: replace it by its neighbours
            nb = [self._y[onset - 1], self._y[onset + 1] if onset + 1 <= k else self._y[onset - 1]]
            self._y.assign(onset, [0.5 * (nb[0] + nb[1])])
            self._nu.assign(onset, [base])
            self._holdoff_until = onset + WINDOW
            return Detection(t, kind, size, onset_t)
        before_onset = self._nu.range(onset - cfg.baseline_samples, onset)
        base = float(np.mean(before_onset))
        # roll the witness back to the onset and integrate the gyro alone since
        rates = self._rate.range(onset - 1, k + 1)
        bias = self.tracker.gyro_bias_rad_s
        w = np.empty(k - onset + 1)
        prev = self._cf[onset - 1]
        for i in range(w.size):
            prev = prev + self._dt * (0.5 * (rates[i] + rates[i + 1]) - bias)
            w[i] = prev
        self.tracker.freeze(float(w[-1]))
        y_before = self._y.range(onset, k + 1)
        if kind is FaultKind.STUCK:
            self._stuck = True
            self.tracker.substitute(True)
            self.tracker.shift_measured_observer(float(w[-1] - y_before[-1]))
            self._y.assign(onset, w)
            self._nu.assign(onset, np.full(w.size, base))
            self._refine = None
            return Detection(t, kind, math.degrees(float(np.mean(y_before))), onset_t)
        kind = self._consistent_kind(kind, y_before, w, base)
        corr = _Correction(kind, self._estimate(kind, y_before, w, base))
        det = Detection(t, kind, corr.display(), onset_t)
        self._chain.append(corr)
        noise = max(float(np.std(before_onset)), NOISE_FLOOR_RAD)
        self._refine = _Refinement(corr, det, onset, base, noise, list(y_before), list(w))
        self._rewrite_since(onset, corr.apply(np.asarray(y_before)))
        return det

    def _check_recovery(self, k: int, t: float) -> Detection | None:
        """A stuck sensor is back when its raw output varies again and agrees with the witness."""
        raw = self._raw.last(self.config.hop_samples + 1)
        if np.any(np.diff(raw) == 0.0):
            return None
        err = float(np.mean(raw[1:] - self._cf.last(self.config.hop_samples)))
        if abs(err) > self.config.tracker.innovation_gate_rad or self.config.tracker.innovation_gate_rad == 0.0:
            return None
        self._stuck = False
        self.tracker.substitute(False)
        self.tracker.thaw()
        self.tracker.shift_measured_observer(float(raw[-1] - self._y[k]))
        self._chain.clear()
        self.decider.reset()
        self._holdoff_until = k + WINDOW
        det = Detection(t, FaultKind.NORMAL, None, None)
        self.detections.append(det)
        return det

    def _consistent_kind(self, kind: FaultKind, y_before: np.ndarray, witness: np.ndarray, base: float) -> FaultKind:
        """At a constant pitch a bias and a gain are the same step: when the identified size fits
        only one of the two classes' ranges (paper Sec. 4), that class it is."""
        if kind not in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING):
            return kind
        cfg = self.config
        bias_deg = abs(math.degrees(self._estimate(FaultKind.HARD_OVER, y_before, witness, base)))
        gain = self._estimate(FaultKind.SLOW_VARYING, y_before, witness, base)
        gain_ok = cfg.gain_low_range[0] <= gain <= cfg.gain_low_range[1] or cfg.gain_high_range[0] <= gain <= cfg.gain_high_range[1]
        bias_ok = bias_deg >= cfg.min_bias_deg
        if gain_ok and not bias_ok:
            return FaultKind.SLOW_VARYING
        if bias_ok and not gain_ok:
            return FaultKind.HARD_OVER
        return kind

    @staticmethod
    def _estimate(kind: FaultKind, y_before: np.ndarray, witness: np.ndarray, base: float) -> float:
        if kind is FaultKind.HARD_OVER:
            return float(np.mean(y_before - witness) - base)
        truth = witness + base
        den = float(np.mean(truth))
        if abs(den) < 1e-3:  # level flight: a gain is not observable, treat as no gain
            return 1.0
        return float(np.mean(y_before) / den)

    def _rewrite_since(self, onset: int, y_new: np.ndarray) -> None:
        """Rewrite the measurement history since ``onset`` (to compensated values, or back), and
        move nu and the observer with it."""
        k = self._k - 1
        shift = np.asarray(y_new) - self._y.range(onset, k + 1)
        self._y.assign(onset, y_new)
        self._nu.assign(onset, self._nu.range(onset, k + 1) + shift)
        self.tracker.shift_measured_observer(float(shift[-1]))

    def _withdraw(self, r: _Refinement, t: float) -> Detection:
        """Undo a correction that identification found to be noise: histories, observer, chain."""
        self._rewrite_since(r.onset, np.asarray(r.y_before))
        self._chain.remove(r.correction)
        self.tracker.thaw()
        self.decider.reset()
        self._refine = None
        det = Detection(t, FaultKind.NORMAL, None, None, withdrawn=r.detection.kind)
        self.detections.append(det)
        return det

    def _refine_step(self, y_raw: float, witness_now: float, t: float) -> Detection | None:
        r = self._refine
        chain_before = self._chain[: self._chain.index(r.correction)]
        y_b = y_raw
        for c in chain_before:
            y_b = c.apply(y_b)
        r.y_before.append(y_b)
        r.witness.append(witness_now)
        k = self._k - 1
        if (k - r.onset) % self.config.hop_samples == 0:
            old = r.correction.value
            r.correction.value = self._estimate(r.correction.kind, np.asarray(r.y_before), np.asarray(r.witness), r.base)
            delta = r.correction.apply(y_b) - (y_b - old if r.correction.kind is FaultKind.HARD_OVER else y_b / old)
            self.tracker.shift_measured_observer(float(delta))
            r.detection.size_final = r.correction.display()
        if (k - r.onset) * self._dt >= self.config.refine_s:
            yb, wt = np.asarray(r.y_before), np.asarray(r.witness)
            step = self._estimate(FaultKind.HARD_OVER, yb, wt, r.base)  # the step, whatever its class
            if abs(step) < self.config.withdraw_below_z * r.noise / math.sqrt(yb.size):
                return self._withdraw(r, t)
            kind = self._consistent_kind(r.correction.kind, yb, wt, r.base)
            if kind is not r.correction.kind:
                # same step, other reading: switch the correction without a jump now
                value = self._estimate(kind, yb, wt, r.base)
                before = r.correction.apply(y_b)
                r.correction.kind, r.correction.value = kind, value
                self.tracker.shift_measured_observer(float(r.correction.apply(y_b) - before))
                r.detection.kind = kind
                r.detection.size_final = r.correction.display()
            self.tracker.thaw()
            self._refine = None
