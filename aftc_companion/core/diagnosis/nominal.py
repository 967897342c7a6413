"""The nominal-model diagnosis of the paper (Sec. 3, Fig. 3, Eq. 15, 22-26), at the models' rate.

One :class:`ImuSample` in per firmware step, one compensated pitch theta_AFTC out. Inside,
in this order:

1. the current compensation chain maps the measured pitch to y_in (bias subtracted, gain
   divided; a stuck sensor is replaced by the gyro witness, Eq. 26);
2. the :class:`~aftc_companion.core.tracker.ResidualTracker` updates the residual e_l
   (Eq. 15) and the witness innovation nu;
3. every hop on the online window grid, the feature vector of the last window goes through
   the compiled random forest (Eq. 22) and the sequential decider (Eq. 23-24, Algorithm 1)
   or the sliding-window contrast;
4. a confirmed fault is identified and added to the compensation chain by the method
   (:mod:`.methods`: the paper's, or ours).

Steps 3 and 4 come after the sample's answer: :meth:`NominalDiagnosis.update` returns
theta_AFTC of the sample with the compensation known so far and leaves the decision of that
sample pending; :meth:`NominalDiagnosis.run_pending` takes it (the daemon calls it once the
answer has left, so that no sample waits behind features and forest), and the next
``update`` takes it first if nobody did. Either way the decision of sample k sees exactly
the samples up to k and acts from sample k + 1 on: the same numbers offline and online.

It needs the applied pitch control and the setpoint of every sample, at the rate the nominal
model and the forests were built for (1 kHz); :class:`~aftc_companion.core.diagnosis.Diagnoser`
picks it, or the model-free diagnosis, per stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aftc_companion.core.diagnosis.compensation import compensated_fault
from aftc_companion.core.diagnosis.config import DiagnoserConfig, Method
from aftc_companion.core.diagnosis.methods import WINDOW, method_for
from aftc_companion.core.diagnosis.state import DiagnosisState
from aftc_companion.core.diagnosis.status import Detection, DiagnoserOutput, DiagnosisEvent, FaultStatus, status_at
from aftc_companion.core.fault_kind import CLASSES, FaultKind
from aftc_companion.core.feature_sets import HISTORY_SAMPLES, FeatureSet, compute_features_one, feature_names
from aftc_companion.core.forest import ForestRegressorRuntime, ForestRuntime
from aftc_companion.core.kernels import kernel
from aftc_companion.core.samples import ImuSample
from aftc_companion.core.tracker import O_CF, O_EL, O_NU, O_USED, TrackerOutput, tracker_step
from aftc_companion.core.witness import witness_glr

__all__ = ["WINDOW", "DiagnoserModels", "NominalDiagnosis"]


@kernel("(f8[::1], f8[::1], f8, f8, f8, f8, f8, f8, f8, b1, f8[:, ::1], i8, i8, f8[::1]) -> (f8, f8)")
def _sample_step(s, p, y_in, u, r, roll, gy, gz, raw, stuck, bank, k, glr_n, out):  # pragma: no cover - compiled
    """One sample's per-sample work in one call: :func:`tracker_step` into ``out``, the
    sample pushed as index ``k`` into the six rows of ``bank`` (:class:`~.state.Signals`:
    e_l, the pitch the tracker saw, nu, the witness, the Euler pitch rate, the raw pitch),
    and with ``glr_n`` > 0 the witness GLR of the newest ``glr_n`` nu (the change statistic,
    :func:`~aftc_companion.core.witness.witness_glr`). Returns (the pitch the tracker saw: the
    input, or the witness while ``stuck``; the statistic, NaN when not asked)."""
    tracker_step(s, p, y_in, u, r, roll, gy, gz, out)
    y = out[O_USED] if stuck else y_in
    rate = gy * math.cos(roll) - gz * math.sin(roll)
    cap = bank.shape[1] // 2
    i = k % cap
    j = i + cap
    bank[0, i] = bank[0, j] = out[O_EL]
    bank[1, i] = bank[1, j] = y
    bank[2, i] = bank[2, j] = out[O_NU]
    bank[3, i] = bank[3, j] = out[O_CF]
    bank[4, i] = bank[4, j] = rate
    bank[5, i] = bank[5, j] = raw
    z = np.nan
    if glr_n > 0:
        z = witness_glr(bank[2, j + 1 - glr_n : j + 1])
    return y, z


@dataclass(frozen=True)
class DiagnoserModels:
    """The forests a diagnoser runs; feature names must match the method's set."""

    classifier: ForestRuntime
    feature_names: tuple[str, ...]
    hard_over: ForestRegressorRuntime | None = None
    slow_varying: ForestRegressorRuntime | None = None
    manifests: dict = field(default_factory=dict)


class NominalDiagnosis:
    """The nominal-model engine for one vehicle (see the module docstring).

    Parameters
    ----------
    models : the forests (:func:`aftc_companion.io.models.load_models`).
    config : method and tuning; defaults to ours.
    """

    def __init__(self, models: DiagnoserModels | None, config: DiagnoserConfig | None = None) -> None:
        self.config = DiagnoserConfig() if config is None else config
        if models is None and self.config.method is not Method.OURS:
            raise ValueError(f"the {self.config.method} method needs its models from the start")
        self.models: DiagnoserModels | None = None
        if models is not None:
            self.attach_models(models)
        self._method = method_for(self.config, models)
        #: decision points passed while the models were not there yet (none taken on them)
        self.decisions_without_models = 0
        self.reset()

    def attach_models(self, models: DiagnoserModels) -> None:
        """The forests of an engine started without them (ours only: its per-sample work needs
        none; its decisions do, and are skipped until they come, :attr:`decisions_without_models`)."""
        if tuple(models.feature_names) != feature_names(self.config.feature_set):
            raise ValueError(f"models were trained on another feature set than the '{self.config.method}' method uses")
        self.models = models

    def reset(self) -> None:
        """Start afresh: no history, no compensation, an empty record."""
        self._state = DiagnosisState(self.config)
        self._method.reset()
        self._features: np.ndarray | None = None
        self._pending: tuple[int, float, float | None, bool, bool] | None = None
        self._status = FaultStatus(0.0, FaultKind.NORMAL, None, 1.0, None, False, False)
        # the forest's probability of the class it confirmed, when it did: the confidence of a
        # compensation (1 for one restored after a restart). Once compensated, the forest sees
        # the corrected stream and calls it normal, so its current probability of the fault
        # says how well the compensation works, not how sure the diagnosis was.
        self._confirmed_p = 1.0
        self._snap_key: tuple[bool, object] = (False, None)  # (stuck, newest correction) of the last snapshot built
        self._prev: tuple[ImuSample, float] | None = None  # the last sample and the pitch the tracker took from it
        self.gaps = 0  # holes in the stream (one or more samples missing)
        self.samples_missing = 0  # samples bridged over them
        self._restore_stuck: float | None = None  # a stuck compensation to start on (restore_stuck)

    # --- public ----------------------------------------------------------------
    @property
    def status(self) -> FaultStatus:
        return self._status

    @property
    def detections(self) -> tuple[Detection, ...]:
        """Every detection since the start or the last reset, with its revisions applied."""
        return tuple(self._state.detections)

    @property
    def witness_pitch_rad(self) -> float:
        """The gyro witness's pitch after the newest sample (rad)."""
        return self._state.tracker.witness_pitch_rad

    @property
    def chain(self):
        """The compensation chain in force (:class:`~.compensation.CompensationChain`)."""
        return self._state.chain

    @property
    def stuck_pitch_rad(self) -> float | None:
        """While a stuck sensor is compensated: the pitch the newest sample was replaced by (the
        gyro witness, rad); else None."""
        if not self._state.stuck or self._prev is None:
            return None
        return float(self._prev[1])

    def restore_stuck(self, pitch_rad: float) -> None:
        """Start compensating a stuck sensor from the first sample on, the witness on
        ``pitch_rad`` (what :attr:`stuck_pitch_rad` said when the state was saved) and the gyro
        alone from there: a daemon restarted in flight takes back a stuck compensation (a frozen
        measurement has no onset left to see, and tells nothing of where the vehicle is)."""
        if self._state.k != 0:
            raise RuntimeError("a stuck compensation is restored before the first sample only")
        if not (math.isfinite(pitch_rad) and abs(pitch_rad) <= 0.5 * math.pi):
            raise ValueError(f"stuck pitch out of range: {pitch_rad!r} rad")
        self._restore_stuck = float(pitch_rad)

    @property
    def decision_pending(self) -> bool:
        """The newest sample is a decision point whose decision has not run yet."""
        return self._pending is not None

    def update(self, sample: ImuSample, decide: bool = True) -> DiagnoserOutput:
        """Process one valid sample (finite, with control and setpoint, later than the last:
        the caller checks); ``decide`` False runs the tracker but takes no decision. A pending
        decision of the previous sample runs first; its events come with this output."""
        return DiagnoserOutput(*self.step(sample, decide))

    def step(self, sample: ImuSample, decide: bool = True) -> tuple[float, FaultStatus, tuple[DiagnosisEvent, ...]]:
        """:meth:`update` as (theta_AFTC, status, events), without the output object (the
        :class:`~aftc_companion.core.diagnosis.Diagnoser` builds its own)."""
        events: list[DiagnosisEvent] = list(self.run_pending()) if self._pending is not None else []
        t = sample.time_s
        st = self._state
        sig = st.signals
        k = st.k
        if k == 0:
            st.holdoff_until = st.start_holdoff = round(self.config.warmup_s / st.dt_s)
            w = self._restore_stuck
            if w is None:
                sig.y.reset(sample.pitch_rad)
            else:  # restored: the witness stands in for the stuck sensor from this sample on
                self._restore_stuck = None
                sig.y.reset(w)
                st.tracker.start(w, sample.gyro_y_rad_s * math.cos(sample.roll_rad) - sample.gyro_z_rad_s * math.sin(sample.roll_rad))
                st.tracker.freeze(w)
                st.tracker.substitute(True)
                st.stuck = True
        elif self._prev is not None:
            missing = round((t - self._prev[0].time_s) / st.dt_s) - 1
            if missing > 0:
                self._bridge(missing)
                k = st.k
        # 1. compensation (Eq. 26), 2. the tracker (Eq. 15) and the witness, the six histories
        # and the method's change statistic in one compiled call
        method = self._method
        y_in = st.chain.apply(sample.pitch_rad)
        tr = st.tracker
        roll, gy, gz = sample.roll_rad, sample.gyro_y_rad_s, sample.gyro_z_rad_s
        p = tr.next_params(y_in, roll, gy, gz)
        glr_n = HISTORY_SAMPLES if method.change_in_step(st) else 0
        y_in, z = _sample_step(tr.state, p, y_in, sample.u_pitch_nm, sample.reference_pitch_rad, roll, gy, gz, sample.pitch_rad, st.stuck, sig.bank, k, glr_n, tr.out)
        sig.pushed()
        st.k += 1
        out = tr.out.tolist()
        self._prev = (sample, y_in)
        if method.watches_samples:
            events += method.after_sample(st, sample.pitch_rad, out[TrackerOutput.CF], t)
        if k >= st.start_holdoff and not st.hold_off_checked:
            st.hold_off_checked = True
            method.hold_off_ended(st)
        # 3. decisions: the hop grid, plus the samples where the method's change test crosses
        change, rising = method.change_statistic(st, z if glr_n else None)
        on_grid = k >= WINDOW - 1 and (k - (WINDOW - 1)) % self.config.hop_samples == 0
        theta = method.theta(st, out, y_in, k)
        gated = bool(out[TrackerOutput.GATED])
        if decide and (on_grid or rising) and k >= st.holdoff_until:
            self._pending = (k, t, change, on_grid, gated)
        self._status = self._sample_snapshot(t, gated)
        return theta, self._status, tuple(events) if events else ()

    def run_pending(self) -> tuple[DiagnosisEvent, ...]:
        """Take the pending decision of the newest sample, if any (steps 3 and 4 of the module
        docstring); returns its events. :attr:`status` then carries its probabilities."""
        if self._pending is None:
            return ()
        k, t, change, on_grid, gated = self._pending
        self._pending = None
        st = self._state
        events: list[DiagnosisEvent] = []
        probs = None
        handled = self._method.decide_while_stuck(st, k, t) if st.stuck else None
        if handled is not None:
            events += handled
        elif self.models is None:  # the forests are still on their way (Diagnoser.provide_models)
            self.decisions_without_models += 1
        else:
            probs = self._classify()
            dst = st.decider.update(probs, t, n_trees=self.models.classifier.n_estimators, change_statistic=change, sprt=on_grid)
            if dst.changed and dst.kind is not FaultKind.NORMAL:
                # 4. a confirmed fault: identified and compensated by the method
                self._confirmed_p = float(probs[int(dst.kind)])
                events += self._method.confirm(st, dst.kind, k, t, self._features)
        self._status = self._snapshot(t, probs, gated)
        return tuple(events)

    # --- internals -------------------------------------------------------------
    def _bridge(self, missing: int) -> None:
        """Samples missing before this one (lost on the link): the tracker and the histories step
        over them on the last sample's inputs, the witness's pitch carried on by the last gyro rate, so that the
        sample index stays the time base; and no decision is taken until the bridged stretch
        has left the decision window (a fault is never confirmed from missing data)."""
        st = self._state
        sig = st.signals
        prev, _ = self._prev
        rate = prev.gyro_y_rad_s * math.cos(prev.roll_rad) - prev.gyro_z_rad_s * math.sin(prev.roll_rad)
        self.gaps += 1
        self.samples_missing += missing
        y_prev = float(sig.cf[st.k - 1])  # the witness's pitch: its innovation over the hole stays ~0, no noise repeated
        for i in range(1, missing + 1):
            step = i * st.dt_s * rate
            y_in = y_prev + step
            out = st.tracker.update(y_in, prev.u_pitch_nm, prev.reference_pitch_rad, prev.roll_rad, prev.gyro_y_rad_s, prev.gyro_z_rad_s)
            if st.stuck:
                y_in = float(out[TrackerOutput.USED])
            sig.push(out[TrackerOutput.EL], y_in, out[TrackerOutput.NU], out[TrackerOutput.CF], rate, y_in)
            st.k += 1
        st.tracker.resettle()
        st.holdoff_until = max(st.holdoff_until, st.k + st.tracker.settle_samples + WINDOW)

    def _classify(self) -> np.ndarray:
        """Class probabilities of the newest window (Eq. 22), indexed by FaultKind."""
        sig = self._state.signals
        fs = self.config.feature_set
        el = sig.el.view_last(WINDOW)  # views: the features read them, keep nothing of them
        if fs is FeatureSet.PAPER:
            x = compute_features_one(fs, el)
        else:
            x = compute_features_one(fs, el, sig.y.view_last(HISTORY_SAMPLES), sig.nu.view_last(HISTORY_SAMPLES))
        self._features = x
        p = self.models.classifier.predict_proba(x)[0]
        full = np.zeros(len(CLASSES))
        full[self.models.classifier.classes] = p
        return full

    def _snapshot(self, t: float, probs, gated: bool) -> FaultStatus:
        st = self._state
        active = st.chain.active
        self._snap_key = (st.stuck, active)
        kind, size = compensated_fault(st.stuck, active)
        if kind is not FaultKind.NORMAL:
            conf = self._confirmed_p
        else:
            conf = float(probs[int(kind)]) if probs is not None else self._status.confidence
        return FaultStatus(t, kind, size, conf, probs, gated, bool(st.chain) or st.stuck)

    def _sample_snapshot(self, t: float, gated: bool) -> FaultStatus:
        """:meth:`_snapshot` of a sample (no probabilities): the last status at the new time
        when nothing else changed (the same stuck flag and newest correction object, which is
        immutable, the same gate and compensation), built afresh otherwise."""
        st = self._state
        prev = self._status
        key = self._snap_key
        if (
            prev.probabilities is None
            and prev.gated is gated
            and key[0] is st.stuck
            and key[1] is st.chain.active
            and prev.compensating is (bool(st.chain) or st.stuck)
        ):
            return status_at(prev, t)
        return self._snapshot(t, None, gated)
