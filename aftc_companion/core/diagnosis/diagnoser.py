"""The streaming diagnoser: one sample in, a pitch to fly on, a status and events out.

A small orchestrator over parts that each do one thing:

- :mod:`.config` the configuration; the method names are in :mod:`aftc_companion.core.method`;
- :mod:`.nominal` the paper's structure with the nominal-model residual (Eq. 15), the forests
  and the sequential decision, at the models' rate with the applied control, and
  :mod:`.methods` the paper's method and ours on it, as two strategies;
- :mod:`.model_free` ours on an autopilot's estimate and gyro alone, at any rate from
  ``min_rate_hz``;
- :mod:`.identification` onset, size, class and withdrawal as pure functions;
- :mod:`.compensation` the chain of corrections (Eq. 26);
- :mod:`.status` the immutable events (detection, revision) and the status snapshot.

:class:`Diagnoser` checks every sample (refused and counted when it is not finite, not later
than the last, or lacks what the engine needs), picks the engine for the stream (``model``:
nominal when the samples carry the control at the models' rate, else model-free; the paper's
method and its contrast exist only as nominal), watches the rate (a nominal engine that finds
its stream at another rate hands over to the model-free one before its first decision could
be taken), holds decisions until the vehicle is armed, airborne and settled when it is told
the flight phase, and never raises on input: a numerical failure inside an engine is caught,
counted, reported once in the status, the engine starts afresh and the sample passes
uncorrected.

A nominal engine's decision (features, forest, SPRT; about 0.1-1.5 ms) runs after the
sample's answer: :meth:`Diagnoser.update` answers, :meth:`Diagnoser.run_pending` decides (the
daemon calls it once the correction has left), and the next ``update`` decides first if
nobody called it; see :mod:`.nominal`.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
import numpy as np

from aftc_companion.core.diagnosis.compensation import Correction, compensated_fault
from aftc_companion.core.diagnosis.config import DiagnoserConfig
from aftc_companion.core.diagnosis.imu_vote import ImuVote
from aftc_companion.core.diagnosis.methods import WINDOW
from aftc_companion.core.diagnosis.model_free import ModelFreeDiagnosis
from aftc_companion.core.diagnosis.nominal import DiagnoserModels, NominalDiagnosis
from aftc_companion.core.diagnosis.status import Detection, DiagnoserOutput, DiagnosisEvent, FaultStatus, Observation, evolve_status, status_at
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import MAX_IMUS
from aftc_companion.core.feature_sets import feature_names
from aftc_companion.core.method import Method
from aftc_companion.core.samples import ImuSample

__all__ = ["WINDOW", "DiagnoserModels", "Diagnoser", "MODE_NOMINAL", "MODE_FREE", "MODE_OFF"]

MODE_NOMINAL = "nominal"
MODE_FREE = "model-free"
MODE_OFF = "off"
#: Periods whose median measures the stream's rate.
_RATE_WINDOW = 64
#: Samples after which the rate is judged (well before the nominal engine's first decision).
_RATE_JUDGED_AFTER = 32
#: The rate is judged again every this many samples (a median of 64 periods costs ~50 us).
_RATE_EVERY = 256
#: The flight phase when the autopilot tells none.
_NO_PHASE = (None, None)
#: Observations (changes too small to report) a Diagnoser keeps, newest; every one is counted.
OBSERVATIONS_KEPT = 1000


class Diagnoser:
    """Streaming fault diagnosis and compensation for one vehicle.

    Parameters
    ----------
    models : the forests (:func:`aftc_companion.io.models.load_models`). Ours may start without
        them (None): the model-free diagnosis needs none, and a stream that turns out to carry
        the applied control starts the nominal engine without them, which then asks for them
        (:attr:`wants_models`, ``on_models_wanted``) and takes its decisions once they are given
        (:meth:`provide_models`); a daemon beside a PX4 never holds a forest it cannot use.
    config : method and tuning; defaults to ours.
    """

    def __init__(self, models: DiagnoserModels | None, config: DiagnoserConfig | None = None) -> None:
        self.config = DiagnoserConfig() if config is None else config
        cfg = self.config
        #: called (no arguments) when an engine that needs the forests started without them
        self.on_models_wanted: Callable[[], None] | None = None
        if models is None:
            if cfg.method is not Method.OURS:
                raise ValueError(f"the {cfg.method} method needs its models from the start; only ours starts without them")
        else:
            if tuple(models.feature_names) != feature_names(cfg.feature_set):
                raise ValueError(f"models were trained on another feature set than the '{cfg.method}' method uses")
            if cfg.method is not Method.OURS and (models.hard_over is None or models.slow_varying is None):
                raise ValueError("the paper method needs the hard_over and slow_varying identifiers")
        self.models = models
        self.reset()

    def reset(self) -> None:
        """Start afresh: no history, no compensation, an empty record, the engine chosen again."""
        self._engine: NominalDiagnosis | ModelFreeDiagnosis | None = None
        self._gaps_before = (0, 0)
        self._hole_steps_before = 0
        self._restore: list[Correction] = []
        self._last_gyro: tuple[float, float, float] | None = None
        self._mode = MODE_OFF
        self._reason: str | None = "no sample yet"
        self._last_t = -math.inf
        self._periods: collections.deque[float] = collections.deque(maxlen=_RATE_WINDOW)
        self._samples = 0
        self._record: list[Detection] = []  # detections of engines handed over
        self._imu_vote: ImuVote | None = None
        self._imu_record: list[Detection] = []  # detections of IMU votes ended by the flight phase
        #: the changes confirmed but too small to report (:class:`Observation`), the newest
        #: OBSERVATIONS_KEPT of them, and their count by kind (every one)
        self.observations: collections.deque[Observation] = collections.deque(maxlen=OBSERVATIONS_KEPT)
        self.unreported: dict[str, int] = {}
        self.invalid_samples = 0
        self.refused: dict[str, int] = {}
        self.numerical_failures = 0
        self.first_failure: str | None = None
        self._phase: tuple[bool | None, bool | None] = _NO_PHASE
        self._airborne_since = math.nan
        self._free_key: tuple | None = None
        self._status = FaultStatus(0.0, FaultKind.NORMAL, None, 1.0, None, False, False, mode=MODE_OFF, diagnosing=False, reason=self._reason)

    # --- public ----------------------------------------------------------------
    @property
    def status(self) -> FaultStatus:
        return self._status

    @property
    def mode(self) -> str:
        """nominal, model-free, or off (not diagnosing this stream)."""
        return self._mode

    @property
    def detections(self) -> tuple[Detection, ...]:
        """Every detection since the start or the last reset, with its revisions applied: the
        attitude output's, and the IMUs' (:meth:`update_imus`) in time order among them."""
        own = self._engine.detections if self._engine is not None else ()
        imu = (*self._imu_record, *(self._imu_vote.detections if self._imu_vote is not None else ()))
        if not imu:
            return (*self._record, *own)
        return tuple(sorted((*self._record, *own, *imu), key=lambda d: d.t_s))

    @property
    def imu_vote(self) -> ImuVote | None:
        """The IMU vote, once :meth:`update_imus` was called (None before)."""
        return self._imu_vote

    def update_imus(self, t_s: float, gyro, accel) -> tuple[DiagnosisEvent, ...]:
        """Every IMU's sample of one instant, ``gyro`` (rad/s) and ``accel`` (m/s^2) of shape
        (n, 3), FRD, n the IMUs (1 to 3, fixed by the first call), into the IMU vote
        (:mod:`~aftc_companion.core.diagnosis.imu_vote`): which channel of which IMU failed.
        Returns its events, which :attr:`detections` holds too (an Observation is counted in
        :attr:`unreported`). It votes while the diagnosis may decide (armed, airborne, settled,
        or no phase told) and starts afresh after (its baselines learnt in the air). Never raises on input: a sample with another number of IMUs, not
        finite, or not later than the last is refused (``imu_vote.refused``)."""
        try:
            x = np.hstack((np.asarray(gyro, dtype=float), np.asarray(accel, dtype=float)))
        except ValueError:  # rows of other lengths, other counts
            x = None
        return self.update_imu_array(t_s, x)

    def restart_imu_vote(self) -> None:
        """The IMUs changed (one fell silent, was disabled, came back): the vote starts afresh on
        the next sample, with as many IMUs as it brings; what it found so far stays in
        :attr:`detections`."""
        if self._imu_vote is not None:
            self._imu_record.extend(self._imu_vote.detections)
            self._imu_vote = None

    def update_imu_array(self, t_s: float, x) -> tuple[DiagnosisEvent, ...]:
        """:meth:`update_imus` of one (n, 6) float array, each IMU's gyro x y z then accelerometer
        x y z (the daemon's IMU join hands its buffer over as it is)."""
        if self._phase != _NO_PHASE and not self._may_decide(t_s)[0]:
            # disarmed, landed or settling after takeoff: the IMUs' baselines of the ground are not
            # the air's (the motors' vibration); the vote starts afresh once the vehicle flies
            self.restart_imu_vote()
            return ()
        vote = self._imu_vote
        shape = getattr(x, "shape", None)
        if vote is None:
            if shape is None or len(shape) != 2 or shape[1] != 6:
                return ()
            vote = self._imu_vote = ImuVote(max(1, min(shape[0], MAX_IMUS)), self.config.imu_vote)
        if shape != (vote.n_imus, 6) or x.dtype != np.float64:
            vote.refused += 1
            return ()
        events = vote.step(t_s, x if x.flags.c_contiguous else np.ascontiguousarray(x))
        if events:
            self._observed(events)
            return tuple(events)
        return ()

    @property
    def decision_pending(self) -> bool:
        """The newest sample's decision has not run yet (:meth:`run_pending` runs it)."""
        engine = self._engine
        return isinstance(engine, NominalDiagnosis) and engine.decision_pending

    def run_pending(self) -> tuple[DiagnosisEvent, ...]:
        """Take the newest sample's pending decision, if any, and return its events; never
        raises (a numerical failure restarts the engine, as in :meth:`update`). Afterwards
        :attr:`status` holds the decision's probabilities (None when none ran)."""
        engine = self._engine
        if not (isinstance(engine, NominalDiagnosis) and engine.decision_pending):
            return ()
        t = self._status.t_s
        try:
            events = engine.run_pending()
        except (ArithmeticError, ValueError, FloatingPointError) as exc:
            self._failed(t, exc)
            return ()
        self._adopt(engine.status, self._status.diagnosing, self._status.reason)
        if events:
            self._observed(events)
        return events

    @property
    def rate_judged(self) -> bool:
        """True once enough samples came to judge the stream's rate (and so the engine)."""
        return self._samples >= _RATE_JUDGED_AFTER

    @property
    def rate_hz(self) -> float | None:
        """The stream's rate from the median of its recent periods (None before two samples)."""
        if not self._periods:
            return None
        return 1.0 / float(np.median(np.fromiter(self._periods, float, len(self._periods))))

    def set_flight_phase(self, armed: bool | None, airborne: bool | None, t_s: float) -> None:
        """What the autopilot says of the flight (None: it does not say). With a phase given,
        decisions wait for armed and airborne plus ``settle_s``."""
        flying = armed is not False and airborne is not False and (armed is not None or airborne is not None)
        if flying and math.isnan(self._airborne_since):
            self._airborne_since = t_s
        elif not flying:
            self._airborne_since = math.nan
        self._phase = (armed, airborne)

    def update(self, sample: ImuSample) -> DiagnoserOutput:
        """Process one sample; never raises on input (bad samples are counted and refused)."""
        why = self._refusal(sample)
        if why is not None:
            self.invalid_samples += 1
            self.refused[why] = self.refused.get(why, 0) + 1
            return DiagnoserOutput(None, self._status)
        if self._last_t > -math.inf:
            self._periods.append(sample.time_s - self._last_t)
        self._last_t = sample.time_s
        self._last_gyro = (sample.gyro_x_rad_s, sample.gyro_y_rad_s, sample.gyro_z_rad_s)
        self._samples += 1
        engine = self._engine
        if engine is None and self._mode == MODE_OFF:
            self._choose(sample)
        n = self._samples
        if n >= _RATE_JUDGED_AFTER and not (n - _RATE_JUDGED_AFTER) % _RATE_EVERY:  # the per-sample path calls as few functions as it can
            self._watch_rate()
        engine = self._engine
        if engine is None:
            self._status = evolve_status(self._status, t_s=sample.time_s, mode=self._mode, diagnosing=False, reason=self._reason)
            return DiagnoserOutput(None, self._status)
        if self._phase == _NO_PHASE:
            decide, reason = True, self._reason  # as _may_decide
        else:
            decide, reason = self._may_decide(sample.time_s)
        try:
            if type(engine) is NominalDiagnosis:
                theta, status, events = engine.step(sample, decide)
            else:
                theta, status, events = self._step(sample, decide, reason)
        except (ArithmeticError, ValueError, FloatingPointError) as exc:  # a numerical failure, never the caller's problem
            return self._failed(sample.time_s, exc)
        if status.mode != self._mode or status.diagnosing != decide or status.reason != reason:
            self._adopt(status, decide, reason)
        else:
            self._status = status
        if theta is not None and not (math.isfinite(theta) and abs(theta) <= math.pi / 2):
            return self._failed(sample.time_s, FloatingPointError(f"the engine answered a pitch of {theta!r} rad"))
        if events:
            self._observed(events)
        return DiagnoserOutput(theta, self._status, events)

    # --- internals -------------------------------------------------------------
    def _observed(self, events) -> None:
        for e in events:
            if type(e) is Observation:
                self.observations.append(e)
                self.unreported[e.kind.label] = self.unreported.get(e.kind.label, 0) + 1

    def _adopt(self, st: FaultStatus, decide: bool, reason: str | None) -> None:
        """The engine's status, with the facade's mode, decision gate and reason."""
        if st.mode != self._mode or st.diagnosing != decide or st.reason != reason:
            st = evolve_status(st, mode=self._mode, diagnosing=decide, reason=reason)
        self._status = st

    def _refusal(self, s: ImuSample) -> str | None:
        why = s.refusal()
        if why is not None:
            return why
        if s.time_s <= self._last_t:
            return "time not increasing"
        g = self._last_gyro
        if g is not None:
            step = max(abs(s.gyro_x_rad_s - g[0]), abs(s.gyro_y_rad_s - g[1]), abs(s.gyro_z_rad_s - g[2]))
            cfg = self.config
            if not step <= cfg.max_gyro_step_rad_s + cfg.max_angular_accel_rad_s2 * (s.time_s - self._last_t):
                return "gyro step beyond its physical bound"
        if isinstance(self._engine, NominalDiagnosis) and not (s.has_control and s.has_reference):
            return "no applied control or setpoint"
        return None

    def _choose(self, s: ImuSample) -> None:
        cfg = self.config
        with_model = s.has_control and s.has_reference
        if cfg.method is not Method.OURS:
            if with_model:
                self._start(MODE_NOMINAL)
            else:
                self._stand_aside(f"the {cfg.method} method needs the applied control (ACTUATOR_CONTROL_TARGET) and the setpoint; use ours")
        elif cfg.model == "nominal" or (cfg.model == "auto" and with_model):
            if not with_model:
                self._stand_aside("model = nominal needs the applied control (ACTUATOR_CONTROL_TARGET) and the setpoint")
            else:
                self._start(MODE_NOMINAL)
        else:
            self._start(MODE_FREE)

    @property
    def witness_pitch_rad(self) -> float | None:
        """The gyro witness's pitch after the newest sample (rad; the tracker's in the nominal
        engine, the model-free engine's own otherwise); None while no engine runs."""
        return None if self._engine is None else self._engine.witness_pitch_rad

    @property
    def compensation(self) -> tuple[Correction, ...]:
        """The bias and gain corrections in force, oldest first, then a stuck sensor's witness
        substitution as ``Correction(STUCK, the pitch the newest sample was replaced by)``: what a
        daemon saves to take back after a restart (:meth:`restore`)."""
        e = self._engine
        if e is None:
            return tuple(self._restore)
        chain = e.chain
        out = tuple(chain[i] for i in range(len(chain)) if chain[i].kind in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING))
        stuck = getattr(e, "stuck_pitch_rad", None)
        return out if stuck is None else (*out, Correction(FaultKind.STUCK, stuck))

    def restore(self, corrections: Sequence[Correction]) -> None:
        """Apply ``corrections`` (a bias or a gain each, or a stuck sensor's witness pitch, as
        :attr:`compensation` gave them) from
        the next sample on, as if this diagnosis had confirmed them: a daemon restarted in flight
        takes back what it was compensating (the fault has no onset left to detect). Only before
        the first sample (or right after :meth:`reset`)."""
        if self._engine is not None or self._samples:
            raise RuntimeError("a compensation is restored before the first sample only")
        for c in corrections:
            if c.kind not in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.STUCK) or not math.isfinite(c.value):
                raise ValueError(f"not a bias, gain or stuck correction: {c!r}")
            if c.kind is FaultKind.STUCK and not abs(c.value) <= 0.5 * math.pi:
                raise ValueError(f"stuck pitch out of range: {c.value!r} rad")
            if c.kind is FaultKind.SLOW_VARYING and not 0.5 <= c.value <= 2.0:
                raise ValueError(f"gain out of range: {c.value!r}")
            if c.kind is FaultKind.HARD_OVER and not abs(c.value) <= math.radians(30.0):
                raise ValueError(f"bias out of range: {c.value!r} rad")
        self._restore = list(corrections)

    @property
    def samples_missing(self) -> int:
        """:attr:`gaps`' second figure alone (the daemon reads it twice a sample)."""
        e = self._engine
        return self._gaps_before[1] + (e.samples_missing if type(e) is NominalDiagnosis else 0)

    @property
    def gaps(self) -> tuple[int, int]:
        """(holes in the stream, samples missing in them) the nominal engine stepped over since
        the start or the last reset (see :class:`NominalDiagnosis`)."""
        e = self._engine
        own = (e.gaps, e.samples_missing) if isinstance(e, NominalDiagnosis) else (0, 0)
        return (self._gaps_before[0] + own[0], self._gaps_before[1] + own[1])

    @property
    def hole_steps(self) -> int:
        """Steps of the model-free innovation right after a hole in the stream, taken as no evidence of a fault
        (:attr:`ModelFreeDiagnosis.hole_steps`), since the start or the last reset."""
        e = self._engine
        return self._hole_steps_before + (e.hole_steps if isinstance(e, ModelFreeDiagnosis) else 0)

    @property
    def wants_models(self) -> bool:
        """The nominal engine runs without its forests: its decisions wait for :meth:`provide_models`."""
        return isinstance(self._engine, NominalDiagnosis) and self._engine.models is None

    def provide_models(self, models: DiagnoserModels) -> None:
        """The forests of a diagnosis started without them (ValueError for another feature set):
        the nominal engine's decisions take them from its next decision point on."""
        if tuple(models.feature_names) != feature_names(self.config.feature_set):
            raise ValueError(f"models were trained on another feature set than the '{self.config.method}' method uses")
        self.models = models
        if isinstance(self._engine, NominalDiagnosis) and self._engine.models is None:
            self._engine.attach_models(models)

    def models_unusable(self, why: str) -> None:
        """The forests asked for cannot be had (``why``): a nominal engine waiting for them hands
        over to the model-free diagnosis, which needs none."""
        if isinstance(self._engine, NominalDiagnosis) and self._engine.models is None:
            self._record.extend(self._engine.detections)
            self._start(MODE_FREE)
            self._reason = f"models unusable ({why}): model-free"

    @property
    def decisions_without_models(self) -> int:
        """Decision points the nominal engine passed while its forests were on their way."""
        return self._engine.decisions_without_models if isinstance(self._engine, NominalDiagnosis) else 0

    def _start(self, mode: str) -> None:
        e = self._engine
        if isinstance(e, NominalDiagnosis):
            self._gaps_before = (self._gaps_before[0] + e.gaps, self._gaps_before[1] + e.samples_missing)
        elif isinstance(e, ModelFreeDiagnosis):
            self._hole_steps_before += e.hole_steps
        self._mode = mode
        self._reason = None
        self._engine = NominalDiagnosis(self.models, self.config) if mode == MODE_NOMINAL else ModelFreeDiagnosis(self.config)
        if mode == MODE_NOMINAL and self.models is None and self.on_models_wanted is not None:
            self.on_models_wanted()
        self._free_key = None  # what the model-free engine's last status was built from
        if self._restore:  # the first engine of a restored diagnosis starts compensating
            chain = self._engine.chain
            for c in self._restore:
                if c.kind is FaultKind.STUCK:
                    if isinstance(self._engine, NominalDiagnosis):  # the model-free engine has no witness to start on
                        self._engine.restore_stuck(c.value)
                else:
                    chain.append(c)
            self._restore = []

    def _stand_aside(self, reason: str) -> None:
        if self._engine is not None:
            self._record.extend(self._engine.detections)
        self._engine = None
        self._mode = MODE_OFF
        self._reason = reason

    def _watch_rate(self) -> None:
        cfg = self.config
        n = self._samples
        if n < _RATE_JUDGED_AFTER or (n - _RATE_JUDGED_AFTER) % _RATE_EVERY or not self._periods:
            return
        rate = self.rate_hz
        if rate is None:
            return
        if isinstance(self._engine, NominalDiagnosis) and abs(rate / cfg.models_rate_hz - 1.0) > cfg.rate_tolerance:
            if cfg.method is Method.OURS and cfg.model != "nominal":
                self._record.extend(self._engine.detections)
                self._start(MODE_FREE)
                self._reason = f"stream at {rate:.0f} Hz, the nominal model is for {cfg.models_rate_hz:.0f} Hz: model-free"
            else:
                self._stand_aside(f"stream at {rate:.0f} Hz: the {cfg.method} method runs at {cfg.models_rate_hz:.0f} Hz only")
        elif not cfg.serves_rate(rate) and self._engine is not None:
            self._stand_aside(f"stream at {rate:.0f} Hz, below the {cfg.min_rate_hz:.0f} Hz the diagnosis needs")

    def _may_decide(self, t_s: float) -> tuple[bool, str | None]:
        armed, airborne = self._phase
        if armed is None and airborne is None:
            return True, self._reason
        if armed is False:
            return False, "disarmed"
        if airborne is False:
            return False, "landed"
        if math.isnan(self._airborne_since) or t_s - self._airborne_since < self.config.settle_s:
            return False, "settling after takeoff"
        return True, self._reason

    def _step(self, s: ImuSample, decide: bool, reason: str | None) -> tuple[float, FaultStatus, tuple[DiagnosisEvent, ...]]:
        engine = self._engine
        if isinstance(engine, NominalDiagnosis):
            return engine.step(s, decide)
        theta, events, gated = engine.update(s, decide)
        if not math.isfinite(theta):
            raise FloatingPointError(f"the model-free witness gave {theta!r}")
        stuck, active, comp = engine.stuck, engine.active, engine.compensating
        key = (stuck, active, gated, comp, self._mode, decide, reason)
        prev = self._free_key
        if (prev is not None and stuck is prev[0] and active is prev[1] and gated is prev[2] and comp is prev[3]
                and key[4] is prev[4] and decide is prev[5] and reason is prev[6]):
            # nothing but the time changed (the correction objects are immutable)
            status = status_at(self._status, s.time_s)
        else:
            kind, size = compensated_fault(stuck, active)
            status = FaultStatus(s.time_s, kind, size, 1.0, None, gated, comp, mode=self._mode, diagnosing=decide, reason=reason)
        self._free_key = key
        return theta, status, tuple(events) if events else ()

    def _failed(self, t_s: float, exc: Exception) -> DiagnoserOutput:
        self.numerical_failures += 1
        if self.first_failure is None:
            self.first_failure = f"{type(exc).__name__}: {exc}"
        # the engine's state may be half updated: it starts afresh on the next sample
        mode = self._mode
        self._record.extend(self._engine.detections)
        self._start(mode)
        reason = f"numerical failure ({self.first_failure}); diagnosis restarted"
        self._status = evolve_status(self._status, t_s=t_s, diagnosing=False, reason=reason)
        return DiagnoserOutput(None, self._status)
