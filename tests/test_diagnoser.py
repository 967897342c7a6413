"""The streaming diagnoser in the loop: detection, identification, compensation, robustness."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import replace

import numpy as np
import pytest

from aftc_companion.research.closed_loop import run_aftc
from aftc_companion.core.diagnosis import Detection, Diagnoser, DiagnoserConfig, Revision
from aftc_companion.io.models import load_models
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.forest import ModelArtifactError
from aftc_companion.core.samples import correction_roundtrip, quantize_sample
from aftc_companion.core.faults import parse_fault
from sitl_shim.scenario import ScenarioConfig, run_scenario
from sitl_shim.vehicle import Vehicle

from tests.conftest import DEG

FAULT_T_S = 1.5


@pytest.fixture(scope="module")
def ours():
    return load_models("ours")


@pytest.fixture(scope="module")
def paper():
    return load_models("paper")


def _aftc(models, faults=(), seed=0, config=None, **kw):
    cfg = ScenarioConfig(controller="aftc", seed=seed, faults=tuple(parse_fault(f) for f in faults), **kw)
    return run_aftc(cfg, models, config)


def test_hard_over_detected_identified_and_compensated(ours):
    pftc = run_scenario(ScenarioConfig(seed=7, faults=(parse_fault("hard_over:2@1.5"),)))
    res = _aftc(ours, ["hard_over:2@1.5"], seed=7)
    (det,) = res.detections
    assert det["kind"] == "hard_over"
    assert FAULT_T_S <= det["t_s"] <= FAULT_T_S + 0.04
    assert det["size_final"] == pytest.approx(2.0, rel=0.05)
    assert pftc.metrics.steady_state_error_deg > 1.7
    assert res.metrics.steady_state_error_deg < 0.3


def test_no_false_alarm_in_fault_free_flight_with_maneuvers(ours):
    for seed in range(3):
        res = _aftc(ours, seed=100 + seed, reference=None or ScenarioConfig().reference)
        assert res.detections == []


def test_stuck_sensor_is_replaced_by_the_gyro_witness(ours):
    res = _aftc(ours, ["stuck:hold@1.5"], seed=3)
    assert res.detections[0]["kind"] == "stuck"
    assert res.metrics.lost_control_t_s is None
    assert res.metrics.steady_state_error_deg < 0.5  # PFTC loses the attitude


def test_sequential_faults_both_compensated(ours):
    res = _aftc(ours, ["slow_varying:0.94@1.5", "hard_over:2@2"], seed=5)
    kinds = [d["kind"] for d in res.detections]
    assert kinds == ["slow_varying", "hard_over"]
    assert res.metrics.steady_state_error_deg < 0.3


def test_outlier_reported_without_compensation(ours):
    res = _aftc(ours, ["outlier:40@1.5"], seed=2)
    (det,) = res.detections
    assert det["kind"] == "outlier" and det["size_est"] == pytest.approx(40.0, abs=2.0)
    assert res.diagnoser.status.kind is FaultKind.NORMAL


def test_paper_method_identifies_with_its_regressors_and_compensates(paper):
    """Table 5: a 3 deg hard-over is classified in one or two hops; the hard-over RF sizes it
    (Eq. 25) and the fixed compensation (Eq. 26) removes the 3 deg error the passive loop keeps."""
    config = ScenarioConfig(seed=1, faults=(parse_fault("hard_over:3@1.5"),))
    pftc = run_scenario(config)
    res = _aftc(paper, ["hard_over:3@1.5"], seed=1, config=DiagnoserConfig.for_method("paper"))
    (first, *_) = [d for d in res.detections if d["t_s"] >= FAULT_T_S]
    assert first["kind"] == "hard_over"
    assert first["t_s"] - FAULT_T_S <= 0.04
    assert first["size_est"] == pytest.approx(3.0, rel=0.10)
    assert first["size_final"] == first["size_est"]  # the paper's sizes are fixed at t_d
    assert pftc.metrics.steady_state_error_deg > 2.5
    assert res.metrics.steady_state_error_deg < 0.3


def test_bad_samples_are_refused_not_fatal(ours):
    veh = Vehicle(seed=0, reference=[(0.0, 10 * DEG)])
    diag = Diagnoser(ours)
    for _ in range(300):
        veh.sense()
        out = diag.update(veh.sample())
        veh.actuate(out.theta_aftc_rad)
    veh.sense()
    good = veh.sample()
    bad = replace(good, pitch_rad=math.nan)
    assert diag.update(bad).theta_aftc_rad is None
    assert diag.update(replace(good, time_s=0.0)).theta_aftc_rad is None  # time went backwards
    assert diag.invalid_samples == 2
    assert diag.update(good).theta_aftc_rad is not None


def test_models_must_match_the_method(ours, paper):
    with pytest.raises(ValueError, match="feature set"):
        Diagnoser(ours, DiagnoserConfig.for_method("paper"))
    with pytest.raises(ModelArtifactError):
        load_models("ours", "/nonexistent")


def test_a_lone_float32_repeat_is_not_a_stuck_sensor(ours):
    """Two consecutive float32 pitch samples can be equal by chance (about once per
    10**6 samples); the stuck signature is a run of repeats, so nothing is confirmed."""
    veh = Vehicle(seed=11, reference=[(0.0, 10 * DEG)])
    diag = Diagnoser(ours)
    previous = None
    for k in range(2000):
        veh.sense()
        s = quantize_sample(veh.sample())
        if k == 1400:
            s = replace(s, pitch_rad=previous.pitch_rad)
        out = diag.update(s)
        veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
        previous = s
    assert diag.detections == ()


def test_the_witness_change_test_decides_between_hops_and_earlier(ours):
    """A gain of 0.97 at 10 deg is 1.2 noise sigma per sample: the change statistic crosses
    its threshold between two hops and the decision is taken there."""
    plain = DiagnoserConfig(sequential=DiagnoserConfig().sequential.model_copy(update={"change_threshold": None}))
    with_test, without = [], []
    for seed in range(6):
        for config, delays in ((None, with_test), (plain, without)):
            (det, *_) = _aftc(ours, ["slow_varying:0.97@1.5"], seed=seed, config=config).detections
            assert det["kind"] == "slow_varying"
            delays.append(det["t_s"] - FAULT_T_S)
    grid = 0.01
    off_grid = [d for d in with_test if abs((d - 0.009) / grid - round((d - 0.009) / grid)) > 1e-6]
    assert off_grid, with_test
    assert all(abs((d - 0.009) / grid - round((d - 0.009) / grid)) < 1e-6 for d in without)
    assert sorted(with_test)[3] <= sorted(without)[3] and sum(with_test) < sum(without)


def test_a_noise_excursion_is_withdrawn_once_identified(ours):
    """A 20-sample bump of 1.6 sigma (a false crossing, made certain) is confirmed, then
    identification over 0.3 s finds no step and the correction is withdrawn."""
    veh = Vehicle(seed=5, reference=[(0.0, 10 * DEG)])
    diag = Diagnoser(ours)
    bump = range(1500, 1520)
    outputs = []
    for k in range(2300):
        veh.sense()
        s = quantize_sample(veh.sample())
        if k in bump:
            s = replace(s, pitch_rad=s.pitch_rad + 1.6 * 0.0045)
        out = diag.update(s)
        outputs.append(out)
        veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
    fault, withdrawal = diag.detections
    assert fault.kind.is_fault and 1.5 <= fault.t_s <= 1.53
    events = [e for out in outputs for e in out.events]
    assert [type(e).__name__ for e in events] == ["Detection", "Revision", "Detection"]
    assert events[1].reason == "withdrawn" and events[1].previous is events[0] and events[2] is withdrawal
    assert withdrawal.kind is FaultKind.NORMAL and withdrawal.withdrawn is fault.kind
    assert withdrawal.to_json()["withdrawn"] == fault.kind.label
    assert 0.25 <= withdrawal.t_s - fault.onset_t_s <= 0.35
    assert not outputs[-1].status.compensating and outputs[-1].status.kind is FaultKind.NORMAL


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_other_noise_levels_raise_no_false_alarm_and_still_detect(ours, scale):
    """A real sensor is not the paper's 0.0045 rad: the forest is trained at 0.4-3 x noise."""
    from sitl_shim.params import ImuParams, SimulationParams

    imu = ImuParams(**{k: v * scale for k, v in ImuParams().model_dump().items()})
    sim = SimulationParams(imu=imu)
    for seed in range(2):
        assert _aftc(ours, seed=seed, sim=sim).detections == []
    (det, *_) = _aftc(ours, ["hard_over:2@1.5"], seed=3, sim=sim).detections
    assert det["kind"] == "hard_over" and FAULT_T_S <= det["t_s"] <= FAULT_T_S + 0.03


def test_a_re_read_detection_is_a_new_event_and_the_confirmed_one_is_unchanged(ours):
    """A 1.275 deg bias at 10 deg is also a 0.98 gain: confirmed as slow_varying, identification
    re-reads it as hard_over. The re-reading is a Revision event naming the detection it revises;
    the Detection returned at the decision is never changed, the record holds the revision."""
    config = ScenarioConfig(controller="aftc", seed=5, faults=(parse_fault("hard_over:1.275@1.5"),))
    veh = Vehicle(config.sim, seed=config.seed, reference=[(r.t_s, r.pitch_rad) for r in config.reference], faults=config.faults)
    diag = Diagnoser(ours)
    events = []
    for _ in range(config.n_steps):
        veh.sense()
        s = quantize_sample(veh.sample())
        out = diag.update(s)
        events += out.events
        veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
    confirmed, revision = events
    assert isinstance(confirmed, Detection) and isinstance(revision, Revision)
    assert confirmed.kind is FaultKind.SLOW_VARYING and confirmed.size_final == confirmed.size_est
    assert revision.previous is confirmed and revision.reclassified and revision.reason == "identified"
    assert revision.t_s == pytest.approx(confirmed.onset_t_s + 0.3, abs=0.002)
    (record,) = diag.detections
    assert record is revision.detection
    assert record.kind is FaultKind.HARD_OVER and record.kind_at_decision is FaultKind.SLOW_VARYING
    assert record.size_final == pytest.approx(1.275, rel=0.1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        confirmed.kind = FaultKind.HARD_OVER  # type: ignore[misc]



def test_a_decision_runs_after_the_answer_and_acts_from_the_next_sample(ours):
    """The daemon answers a sample, then runs its decision (run_pending); offline the next
    update runs it first. Both see the samples up to the decision point only, so the answers,
    the events and the detections are the same, sample for sample."""
    samples = []
    veh = Vehicle(seed=4, reference=[(0.0, 10 * DEG)], faults=[parse_fault("hard_over:2@1.3")])
    for _ in range(1700):
        veh.sense()
        samples.append(quantize_sample(veh.sample()))
        veh.actuate(None)
    eager, lazy = Diagnoser(ours), Diagnoser(ours)
    eager_events, lazy_events = [], []
    pending, decided = 0, 0
    for s in samples:
        a, b = eager.update(s), lazy.update(s)
        assert a.theta_aftc_rad == b.theta_aftc_rad
        eager_events += a.events
        lazy_events += b.events
        if eager.decision_pending:
            pending += 1
            assert a.status.probabilities is None  # the answer leaves before the forest runs
            eager_events += eager.run_pending()
            assert not eager.decision_pending and eager.run_pending() == ()
            decided += eager.status.probabilities is not None
    lazy_events += lazy.run_pending()
    assert pending > 50 and decided == pending
    assert eager_events == lazy_events and eager.detections == lazy.detections
    assert [d.kind for d in eager.detections] == [FaultKind.HARD_OVER]


@pytest.mark.parametrize("start_s", [1.3, 3.7, 6.6])
def test_a_diagnoser_started_in_flight_observes_before_it_acts(ours, start_s):
    """A daemon started late (or restarted) on a healthy vehicle at 10 deg: the tracker starts on
    the first sample, the witness settles on its fast crossover, and no decision is taken in the
    first second of samples. No false detection, and the pitch it answers never leaves the
    measurement by more than noise (a tracker started at 0 rad once answered 10 deg off)."""
    veh = Vehicle(seed=6, reference=[(0.0, 10 * DEG)])
    d = Diagnoser(ours)
    worst = 0.0
    for _ in range(8000):
        veh.sense()
        s = quantize_sample(veh.sample())
        if s.time_s >= start_s:
            out = d.update(s)
            d.run_pending()
            worst = max(worst, abs(out.theta_aftc_rad - s.pitch_rad))
        veh.actuate(None)
    assert d.detections == () and worst < 0.5 * DEG


def test_a_fault_after_a_late_start_is_still_found(ours):
    veh = Vehicle(seed=6, reference=[(0.0, 10 * DEG)], faults=[parse_fault("hard_over:2@5.5")])
    d = Diagnoser(ours)
    for _ in range(6500):
        veh.sense()
        s = quantize_sample(veh.sample())
        if s.time_s >= 4.0:
            d.update(s)
            d.run_pending()
        veh.actuate(None)
    (det,) = d.detections
    assert det.kind is FaultKind.HARD_OVER and 5.5 <= det.t_s <= 5.54 and det.onset_t_s == pytest.approx(5.5, abs=0.002)


def test_holes_in_the_stream_are_bridged_and_never_confirm_a_fault(ours):
    """Bursts of 1-20 lost samples, one every 0.5 s on average (seed 1 once cascaded into 13
    false detections): the engine steps over each hole on the witness's pitch, takes no
    decision until it has left the window, and counts it."""
    import numpy as np

    rng = np.random.default_rng(1)
    veh = Vehicle(seed=1)
    d = Diagnoser(ours)
    k, lost, holes = 0, 0, 0
    while k < 8000:
        veh.sense()
        s = quantize_sample(veh.sample())
        veh.actuate(None)
        k += 1
        if k > 1000 and rng.random() < 0.002:
            n = int(rng.integers(1, 21))
            for _ in range(n):
                veh.sense()
                veh.actuate(None)
            k, lost, holes = k + n, lost + n + 1, holes + 1  # the sample sensed, and n more
            continue
        out = d.update(s)
        d.run_pending()
        assert abs(out.theta_aftc_rad - s.pitch_rad) < 0.5 * DEG
    assert holes > 5 and d.gaps == (holes, lost)
    assert d.detections == ()


def test_a_gyro_spike_is_refused_and_a_lasting_step_is_taken(ours):
    """A forged or glitched gyro at 35 rad/s for 10 samples (once a lasting 20 deg error through
    the witness): refused, counted, answered with nothing to fly on; the diagnosis goes on as
    over a hole."""
    veh = Vehicle(seed=2, reference=[(0.0, 10 * DEG)])
    d = Diagnoser(ours)
    worst, answers = 0.0, []
    for k in range(4000):
        veh.sense()
        s = quantize_sample(veh.sample())
        veh.actuate(None)
        if 2000 <= k < 2010:
            s = replace(s, gyro_y_rad_s=35.0)
        out = d.update(s)
        d.run_pending()
        answers.append(out.theta_aftc_rad)
        if out.theta_aftc_rad is not None:
            worst = max(worst, abs(out.theta_aftc_rad - s.pitch_rad))
    assert answers[2000:2010] == [None] * 10 and all(a is not None for a in answers[2010:])
    assert d.refused == {"gyro step beyond its physical bound": 10} and d.gaps[1] == 10
    assert d.detections == () and worst < 0.5 * DEG
    # a gyro level that lasts is taken once the physical bound allows it: 10 rad/s plus
    # 1000 rad/s^2 over the time since the last accepted sample (a 20 rad/s step: 10 ms on)
    d2 = Diagnoser(ours)
    veh.sense()
    s0 = quantize_sample(veh.sample())
    for k in range(20):
        d2.update(replace(s0, time_s=s0.time_s + 0.001 * k, gyro_y_rad_s=0.0 if k < 2 else 20.0))
    assert d2.refused == {"gyro step beyond its physical bound": 10}


def test_confidence_of_a_compensation_is_that_of_its_confirmation(ours):
    """Once compensated, the forest sees the corrected stream and calls it normal: the status's
    confidence is the probability of the fault at the decision that confirmed it, not the
    forest's later calls (which made every compensated answer go out at ODOMETRY quality 1)."""
    from aftc_companion.research.closed_loop import aftc_step

    cfg = ScenarioConfig(controller="aftc", seed=7, faults=(parse_fault("hard_over:2@1.5"),))
    veh = Vehicle(cfg.sim, seed=cfg.seed, reference=[(r.t_s, r.pitch_rad) for r in cfg.reference], faults=cfg.faults)
    diag = Diagnoser(ours)
    confirmed_p = None
    later = []
    for _ in range(cfg.n_steps):
        before = diag.status.kind
        aftc_step(veh, diag)
        diag.run_pending()
        st = diag.status
        if before is FaultKind.NORMAL and st.kind is FaultKind.HARD_OVER:
            confirmed_p = float(st.probabilities[int(FaultKind.HARD_OVER)])
        elif confirmed_p is not None and st.probabilities is not None:
            later.append((st.confidence, float(st.probabilities[int(FaultKind.HARD_OVER)])))
    assert confirmed_p is not None and confirmed_p > 0.5
    assert later and all(conf == confirmed_p for conf, _ in later)
    assert min(p for _, p in later) < 0.5  # the forest's own later calls: the compensation works


def test_a_stuck_compensation_is_restored_on_the_witness_it_was_saved_with(ours):
    """A restarted daemon takes a stuck compensation back: ``compensation`` gives the witness's
    pitch while a stuck sensor is compensated, and a diagnoser restored with it stands the
    witness in from its first sample on (the gyro alone from there), with no detection of its
    own. Restored, the flight goes on as before the restart; without it the new diagnoser
    passes the frozen measurement through until it detects the stuck sensor anew (when the
    reference moves), and then starts its witness on that measurement: here 1 deg off. (Where
    the frozen value is off the reference the vehicle loses control within 0.3 s instead:
    the harm suite's run 113, docs/robustness.md.)"""
    fault, kill = parse_fault("stuck:hold@1.5"), 1700

    def fly(restore: bool | None):
        """The true pitch from the kill on; None: no restart at all."""
        veh = Vehicle(seed=11, reference=[(0.0, 10 * DEG), (1.0, 8 * DEG), (2.2, 12 * DEG)], faults=[fault])
        diag, saved, true = Diagnoser(ours), None, []
        for k in range(3000):
            veh.sense()
            s = quantize_sample(veh.sample())
            if k == kill and restore is not None:  # killed after sample kill - 1, started again on this one
                saved = diag.compensation
                diag = Diagnoser(ours)
                if restore:
                    diag.restore(saved)
            out = diag.update(s)
            row = veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
            if k == kill and restore:
                assert out.status.kind is FaultKind.STUCK and out.status.compensating
                assert out.theta_aftc_rad == pytest.approx(saved[-1].value, abs=0.05 * DEG)  # one sample's turn
            if k >= kill:
                true.append(row[1])
        return saved, diag, np.array(true)

    _, _, uninterrupted = fly(restore=None)
    saved, diag, restored = fly(restore=True)
    assert [c.kind for c in saved] == [FaultKind.STUCK] and abs(saved[0].value) < 0.5 * math.pi
    assert diag.detections == () and diag.status.kind is FaultKind.STUCK
    assert np.max(np.abs(restored - uninterrupted)) < 0.2 * DEG  # the step to 12 deg at 2.2 s flown as before
    _, fresh, lost = fly(restore=False)
    assert [d.kind for d in fresh.detections] == [FaultKind.STUCK]
    assert abs(lost[-1] - uninterrupted[-1]) > 0.5 * DEG
    with pytest.raises(ValueError, match="stuck pitch out of range"):
        Diagnoser(ours).restore([dataclasses.replace(saved[0], value=2.0)])


def _late_flight(models, seed: int, fault: str, t0: float | None, n: int = 5000):
    """A vehicle flown on its own measurement until ``t0`` (None: throughout), then on a diagnoser
    started there, as a daemon started in flight; (integrated |true - reference| pitch, detections)."""
    from sitl_shim.scenario import DEFAULT_REFERENCE

    veh = Vehicle(seed=seed, reference=[(r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE], faults=[parse_fault(fault)])
    diag, err = None, 0.0
    for _ in range(n):
        veh.sense()
        s = quantize_sample(veh.sample())
        if t0 is not None and s.time_s >= t0:
            diag = diag or Diagnoser(models)
            out = diag.update(s)
            row = veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
        else:
            row = veh.actuate()
        err += abs(row[1] - row[5]) * 1e-3  # |true - tracked reference|
    return err, (diag.detections if diag else ())


def test_a_gain_that_began_during_the_start_hold_off_is_sized_from_before_it(ours):
    """A diagnoser started 0.45 s before a 0.9095 gain: its first decision (1 s after the start)
    finds the innovation moved within its baseline, looks for the onset back to where the
    witness had settled and sizes the gain there (before: 0.992 from a witness that had taken
    the fault in, then four more gains above 1, 1.28 x the error without a companion: harm
    run 149)."""
    fault = "slow_varying:0.9095@2.752"
    without, _ = _late_flight(ours, 500149, fault, None)
    with_, dets = _late_flight(ours, 500149, fault, 2.3)
    assert [d.kind for d in dets] == [FaultKind.SLOW_VARYING]
    assert dets[0].size_est == pytest.approx(0.9095, abs=0.01) and dets[0].onset_t_s == pytest.approx(2.752, abs=0.02)
    assert with_ < 0.5 * without


def test_a_gain_that_began_as_the_witness_settled_is_observed_not_compensated(ours):
    """Started 0.26 s before a 1.0938 gain, the witness settled 0.2 s after the start: the level
    the onset would be measured against moved as it settled, and the gain is not compensated
    (before: a gain of 0.942, the wrong way, 1.09 x the error without a companion: harm run 163)."""
    fault = "slow_varying:1.0938@2.957"
    without, _ = _late_flight(ours, 500163, fault, None)
    with_, dets = _late_flight(ours, 500163, fault, 2.7)
    assert dets == ()
    assert with_ <= 1.01 * without


@pytest.mark.parametrize("t0", [2.5, 2.55])
def test_a_gain_the_witness_took_in_during_the_hold_off_is_not_sized_against_it(ours, t0):
    """Started 0.25 or 0.20 s before a 0.9095 gain, just as the witness settled: no decision can
    come before the hold-off ends, the slow witness takes the fault in meanwhile, and decisions
    after the early window read gains of 1.014-1.036 against it, three to six stacked (1.21
    and 1.49 x the error without a companion). The hold-off's end finds the innovation's level
    moved since the witness settled; gains are observed, not compensated, until the witness
    has forgotten the step."""
    fault = "slow_varying:0.9095@2.752"
    without, _ = _late_flight(ours, 500149, fault, None)
    with_, dets = _late_flight(ours, 500149, fault, t0)
    assert not any(d.kind is FaultKind.SLOW_VARYING for d in dets)
    assert with_ <= 1.01 * without


def test_the_hold_off_step_is_the_most_likely_split_into_two_levels():
    from aftc_companion.core.diagnosis.methods import _mean_shift

    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 0.0045, 800)
    j, z = _mean_shift(noise + np.where(np.arange(800) >= 300, 0.0045 * 0.6, 0.0), 20)
    assert abs(j - 300) <= 40 and z > 6
    zs = [_mean_shift(rng.normal(0.0, 0.0045, 800), 20)[1] for _ in range(50)]
    assert max(zs) < 6  # pure noise: no step


def test_the_soaks_false_gain_in_level_flight_is_observed_not_reported(ours):
    """The soak's one false alarm (issue 23), in process and level (vehicle seed 0): the forest
    confirms a slow-varying fault at 158.615 s, a step of 0.23 deg over 36 samples that
    identification later finds to be noise. It had been reported, flown for 0.27 s and
    withdrawn. Level, a gain is not observable (it would read 1.000): the step is read as a
    bias, 0.23 deg, below ``min_report`` (0.6 deg): an Observation, nothing reported or
    compensated. (At the soak's 8 deg the same excursion reads as a 1.028 gain and is still
    reported: docs/robustness.md says why.)"""
    veh = Vehicle(seed=0)
    diag = Diagnoser(ours)
    changed = 0
    for _ in range(159_000):
        veh.sense()
        s = quantize_sample(veh.sample())
        out = diag.update(s)
        if diag.decision_pending:
            diag.run_pending()
        changed += out.theta_aftc_rad != s.pitch_rad
        veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
    assert diag.detections == ()
    (obs,) = diag.observations
    assert obs.kind is FaultKind.HARD_OVER and obs.t_s == pytest.approx(158.615, abs=0.002)
    assert obs.deviation == pytest.approx(0.227, abs=0.002) and obs.size_est == obs.deviation and diag.unreported == {"hard_over": 1}
    assert changed < 50  # the innovation gate's few samples; none for a compensation
