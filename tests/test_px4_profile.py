"""The px4 sensing profile of the shim: an attitude estimate streamed like PX4's, measured against real logs.

The statistics of a simulated hover are compared with those measured on the PX4 ULog files
in ``../shared/data/real-flight/`` (:data:`MEASURED`; :func:`test_measured_figures_are_those_of_the_logs`
re-measures them where pyulog and the files are at hand). Both sides go through the same
:func:`hover_statistics`: the pitch change per sample, the innovation of the companion's gyro
witness (a 0.5 rad/s complementary filter, as ``core.tracker``, started at the stretch's first
sample, counted from one second on) and the gyro's first-difference noise.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from aftc_companion.core.faults import parse_fault
from sitl_shim import kernel as K
from sitl_shim.params import PX4_DEFAULT_RATE_HZ, Px4SensingParams, SimulationParams
from sitl_shim.publication import PublicationSchedule
from sitl_shim.scenario import ReferenceStep, ScenarioConfig, run_batch, run_scenario
from sitl_shim.vehicle import NOISE_BLOCK_STEPS, Vehicle

from tests.conftest import DEG, DT_S

LOGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-flight"
RFLYMAD_HOVER_S = (11.0, 18.5)  # both RflyMAD logs hover steadily at 10 m from 10 s to the motor fault at 19 s
WITNESS_SETTLE_S = 1.0  # the witness's start-up is not counted
HOVER_SEEDS = range(12)
HOVER_S = (1.0, 8.5)  # the simulated hover: the same 7.5 s stretch length as the logs'

#: Measured on the two RflyMAD logs over RFLYMAD_HOVER_S (mean of a and b): as logged (222 and
#: 227 Hz) and with the IMU integrated over pairs of samples (111 and 114 Hz, what a 100 Hz-class
#: IMU integration gives). rate_hz is the measured rate of the stretch.
MEASURED = {
    "logged": {"rate_hz": 224.2, "pitch_change_deg": 0.00230, "witness_deg": 0.0109, "gyro_diff_rad_s": 0.00306, "gyro_xy_sd_rad_s": 0.0088},
    "pairs": {"rate_hz": 112.0, "pitch_change_deg": 0.00428, "witness_deg": 0.0116, "gyro_diff_rad_s": 0.00380, "gyro_xy_sd_rad_s": 0.0085},
}
#: How close the simulated hover must come (relative): the witness innovation depends much on
#: each seed's residual gyro bias, which the witness has to learn.
TOLERANCE = {"pitch_change_deg": 0.25, "witness_deg": 0.35, "gyro_diff_rad_s": 0.2, "gyro_xy_sd_rad_s": 0.25}


def witness_innovation(t_s, pitch_rad, roll_rad, gyro_y_rad_s, gyro_z_rad_s, cf_gain_rad_s=0.5, bias_gain=0.05) -> np.ndarray:
    """The gyro witness of ``core.tracker`` with each sample's own period; its innovation per sample (rad)."""
    cf, bias = float(pitch_rad[0]), 0.0
    prev = gyro_y_rad_s[0] * math.cos(roll_rad[0]) - gyro_z_rad_s[0] * math.sin(roll_rad[0])
    nu = np.empty(len(t_s) - 1)
    for i in range(1, len(t_s)):
        dt = t_s[i] - t_s[i - 1]
        rate = gyro_y_rad_s[i] * math.cos(roll_rad[i]) - gyro_z_rad_s[i] * math.sin(roll_rad[i])
        pred = cf + dt * (0.5 * (rate + prev) - bias)
        prev = rate
        nu[i - 1] = pitch_rad[i] - pred
        cf = pred + dt * cf_gain_rad_s * nu[i - 1]
        bias -= dt * bias_gain * nu[i - 1]
    return nu


def hover_statistics(t_s, pitch_rad, roll_rad, gyro_rad_s) -> dict:
    """The figures of a hovering stretch of an attitude + gyro stream (``gyro_rad_s``: n x 3)."""
    nu = witness_innovation(t_s, pitch_rad, roll_rad, gyro_rad_s[:, 1], gyro_rad_s[:, 2])
    late = t_s[1:] >= t_s[0] + WITNESS_SETTLE_S
    return {
        "rate_hz": (len(t_s) - 1) / (t_s[-1] - t_s[0]),
        "pitch_change_deg": math.degrees(np.diff(pitch_rad).std()),
        "witness_deg": math.degrees(nu[late].std()),
        "gyro_diff_rad_s": float(np.mean(np.diff(gyro_rad_s[:, :2], axis=0).std(0)) / math.sqrt(2)),
        "gyro_xy_sd_rad_s": float(np.mean(gyro_rad_s[:, :2].std(0))),
        "repeats": int(np.sum(np.diff(pitch_rad) == 0.0)),
    }


def _published(trace, t0=0.0, t1=math.inf):
    m = trace.published & (trace["time_s"] >= t0) & (trace["time_s"] < t1)
    gyro = np.column_stack([trace[f"gyro_{a}_rad_s"][m] for a in "xyz"])
    return trace["time_s"][m], trace["pitch_meas_rad"][m], trace["roll_meas_rad"][m], gyro


def _px4(rate_hz=None, **px4) -> SimulationParams:
    return SimulationParams(profile="px4", rate_hz=rate_hz, px4=Px4SensingParams(**px4))


def _hover(rate_hz, seeds=HOVER_SEEDS, **px4):
    level = (ReferenceStep(t_s=0.0, pitch_rad=0.0),)
    sim = _px4(rate_hz, **px4)
    return run_batch([ScenarioConfig(seed=s, duration_s=HOVER_S[1], reference=level, sim=sim) for s in seeds])


# --- configuration ----------------------------------------------------------------------

def test_profile_and_rate_live_in_the_simulation_parameters():
    assert SimulationParams().stream_rate_hz == 1000.0 and SimulationParams().profile == "paper"
    assert SimulationParams(rate_hz=1000).stream_rate_hz == 1000.0
    assert _px4().stream_rate_hz == PX4_DEFAULT_RATE_HZ == 250.0
    assert _px4(137.5).stream_rate_hz == 137.5
    cfg = ScenarioConfig(sim=_px4(100))
    assert (cfg.profile, cfg.rate_hz) == ("px4", 100.0)
    with pytest.raises(ValueError, match="paper profile streams every firmware step"):
        SimulationParams(rate_hz=250)
    for bad in (49.0, 1001.0, math.inf):
        with pytest.raises(ValueError, match="px4 profile serves 50 to 1000 Hz"):
            _px4(bad)
    with pytest.raises(ValueError):
        SimulationParams(profile="ardupilot")
    for name, field in Px4SensingParams.model_fields.items():  # every figure says where it came from
        assert field.description and ("Measured" in field.description or "Fitted" in field.description or "Assumed" in field.description or "PX4's" in field.description), name


def test_the_paper_profile_keeps_its_trace_and_publishes_every_step():
    veh = Vehicle()
    assert veh.trace_names == K.TRACE_NAMES and len(veh.sense()) == K.N_TRACE == 32
    assert veh.published
    assert not math.isnan(veh.sample().u_pitch_nm)
    res = run_scenario(ScenarioConfig(duration_s=0.1))
    assert res.trace.data.shape == (100, K.N_TRACE) and res.trace.published.all()
    assert res.to_json()["profile"] == "paper" and res.to_json()["rate_hz"] == 1000.0


# --- bit for bit, whoever steps it -----------------------------------------------------------

def test_stepwise_px4_vehicle_equals_the_scenario_runner_and_any_batch():
    faults = (parse_fault("stuck:hold@1.0"), parse_fault("outlier:30@1.8"))
    sim = _px4(225, jitter_std_s=3e-4, drop_probability=0.05, gap_rate_hz=0.5)
    cfg = ScenarioConfig(seed=3, duration_s=2.5, faults=faults, sim=sim)  # not a whole number of noise blocks
    ref = run_scenario(cfg).trace
    assert ref.data.shape == (2500, K.N_TRACE_PX4) and ref.names == K.TRACE_NAMES_PX4
    veh = Vehicle(sim, seed=3, reference=[(r.t_s, r.pitch_rad) for r in cfg.reference], faults=faults)
    rows = np.array([veh.step().copy() for _ in range(cfg.n_steps)])
    np.testing.assert_array_equal(rows, ref.data)
    assert cfg.n_steps % NOISE_BLOCK_STEPS != 0
    # inside a batch that mixes profiles, in any order
    mixed = [ScenarioConfig(seed=5, duration_s=2.5), cfg, ScenarioConfig(seed=4, duration_s=2.5, sim=_px4(100))]
    batch = run_batch(mixed)
    np.testing.assert_array_equal(batch[1].trace.data, ref.data)
    np.testing.assert_array_equal(batch[0].trace.data, run_scenario(mixed[0]).trace.data)
    rev = run_batch(mixed[::-1])[::-1]
    for a, b in zip(batch, rev, strict=True):
        np.testing.assert_array_equal(a.trace.data, b.trace.data)


# --- the rate, the time stamps and the jitter ---------------------------------------------------

@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 225.0, 250.0, 333.3, 1000.0])
def test_a_sample_is_published_at_the_first_step_at_or_after_each_nominal_time(rate_hz):
    steps = 3000
    flags = PublicationSchedule(rate_hz, DT_S, Px4SensingParams(), np.random.default_rng(0)).flags(0, steps)
    n = np.arange(math.ceil(steps * DT_S * rate_hz))
    expected = np.unique(np.ceil(n * (1.0 / (rate_hz * DT_S)) - 1e-9).astype(int))
    np.testing.assert_array_equal(np.flatnonzero(flags), expected[expected < steps])
    periods = np.diff(np.flatnonzero(flags))
    assert set(periods) <= {math.floor(1000 / rate_hz), math.ceil(1000 / rate_hz)}  # whole steps around the nominal period
    assert abs(flags.sum() - steps * DT_S * rate_hz) <= 1


def test_jitter_drops_and_gaps_are_seeded_and_as_configured():
    steps = 60_000  # a simulated minute at 250 Hz: 15 000 samples
    timing = Px4SensingParams(jitter_std_s=5e-4, drop_probability=0.1, gap_rate_hz=0.2, gap_duration_s=0.1)

    def schedule(seed, timing=timing, block=None):
        sch = PublicationSchedule(250.0, DT_S, timing, np.random.default_rng(seed))
        if block is None:
            return sch.flags(0, steps)
        return np.concatenate([sch.flags(k, min(k + block, steps)) for k in range(0, steps, block)])

    a = schedule(1)
    np.testing.assert_array_equal(a, schedule(1, block=NOISE_BLOCK_STEPS))  # the same, asked a block at a time
    np.testing.assert_array_equal(a, schedule(1, block=777))
    assert not np.array_equal(a, schedule(2))
    periods_ms = np.round(np.diff(np.flatnonzero(a)) * DT_S * 1e3)
    kept = periods_ms[periods_ms < 6]
    assert {3.0, 4.0, 5.0} <= set(np.unique(kept)) and kept.min() >= 1.0  # a 0.5 ms jitter moves a sample by a step now and then, never onto another
    assert np.mean(kept == 4.0) == pytest.approx(1 - 2 * 0.32 * 0.68, abs=0.03)  # P(|j| > half a step) = 0.32, and either end of a period may move
    doubled = np.mean((periods_ms >= 7) & (periods_ms <= 9))
    assert doubled == pytest.approx(0.1 * 0.9, abs=0.015)  # one dropped sample between two kept ones
    gaps = np.sum(periods_ms >= 95)
    assert 5 <= gaps <= 20  # 0.2 per second over 60 s: 12 expected
    # off by default: a regular stream
    plain = np.diff(np.flatnonzero(PublicationSchedule(250.0, DT_S, Px4SensingParams(), np.random.default_rng(1)).flags(0, steps)))
    assert set(plain) == {4}


def test_a_published_sample_is_the_estimate_and_the_imu_integrated_since_the_last_one():
    sim = _px4(225)
    veh = Vehicle(sim, seed=2, reference=[(0.0, 5 * DEG)])
    rows, samples = [], {}
    with pytest.raises(RuntimeError, match="sense"):
        veh.published  # noqa: B018 - a property that needs a sensed step
    for k in range(400):
        veh.sense()
        if veh.published:
            samples[k] = veh.sample()
        else:
            with pytest.raises(RuntimeError, match="publishes no sample"):
                veh.sample()
        rows.append(veh.actuate().copy())
    rows = np.array(rows)
    steps = sorted(samples)
    assert steps[:5] == [0, 5, 9, 14, 18]  # ceil(n * 4.444)
    for prev, k in zip(steps, steps[1:]):
        s = samples[k]
        assert s.time_s == k * DT_S  # the IMU sample time
        np.testing.assert_allclose([s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s], rows[prev + 1 : k + 1, K.T_GYRO_RAW : K.T_GYRO_RAW + 3].mean(0), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose([s.accel_x_m_s2, s.accel_y_m_s2, s.accel_z_m_s2], rows[prev + 1 : k + 1, K.T_ACC_RAW : K.T_ACC_RAW + 3].mean(0), rtol=1e-12)
        assert (s.roll_rad, s.pitch_rad, s.yaw_rad) == tuple(rows[k, K.T_ROLL_EST : K.T_ROLL_EST + 3])  # the estimate, no fault
        assert s.reference_pitch_rad == 5 * DEG and math.isnan(s.u_pitch_nm)  # no applied control streamed
        assert rows[k, K.T_ATT_TIME] == pytest.approx(s.time_s + sim.px4.attitude_latency_s, abs=1e-12)  # published a little later


# --- the estimate in hover against the real logs ----------------------------------------------

@pytest.mark.parametrize("rate_hz, reference", [(250.0, "logged"), (100.0, "pairs")])
def test_hover_statistics_match_the_real_logs(rate_hz, reference):
    sims = [hover_statistics(*_published(r.trace, *HOVER_S)) for r in _hover(rate_hz)]
    got = {key: float(np.mean([s[key] for s in sims])) for key in TOLERANCE}
    want = dict(MEASURED[reference])
    # the pitch change per sample grows with the period (motion well below the sample rate)
    want["pitch_change_deg"] *= want["rate_hz"] / rate_hz
    for key, tol in TOLERANCE.items():
        assert got[key] == pytest.approx(want[key], rel=tol), (key, got, want)
    assert all(s["rate_hz"] == pytest.approx(rate_hz, rel=1e-3) for s in sims)


@pytest.mark.skipif(not LOGS.is_dir(), reason="the real-flight logs are not here")
def test_measured_figures_are_those_of_the_logs():
    ulog = pytest.importorskip("pyulog")
    figures = {"logged": [], "pairs": []}
    for name in ("rflymad_hil_motor_fault_a.ulg", "rflymad_hil_motor_fault_b.ulg"):
        log = ulog.ULog(str(LOGS / name), ["vehicle_attitude", "sensor_combined"])
        att, imu = (next(d.data for d in log.data_list if d.name == topic) for topic in ("vehicle_attitude", "sensor_combined"))
        t_us = att["timestamp_sample"]
        t_s = (t_us - log.start_timestamp) * 1e-6
        sel = (t_s >= RFLYMAD_HOVER_S[0]) & (t_s < RFLYMAD_HOVER_S[1])
        w, x, y, z = (att[f"q[{i}]"][sel].astype(float) for i in range(4))
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
        idx = np.searchsorted(imu["timestamp"], t_us[sel])
        assert np.array_equal(imu["timestamp"][idx], t_us[sel])  # every estimate has its IMU sample
        gyro = np.column_stack([imu[f"gyro_rad[{i}]"][idx] for i in range(3)]).astype(float)
        period = imu["gyro_integral_dt"][idx].astype(float)
        figures["logged"].append(hover_statistics(t_s[sel], pitch, roll, gyro))
        n = len(pitch) // 2 * 2  # integrate the IMU over pairs: the attitude of the second, the gyro of both
        pair_w = period[:n].reshape(-1, 2)
        pair_gyro = (gyro[:n].reshape(-1, 2, 3) * pair_w[..., None]).sum(1) / pair_w.sum(1)[:, None]
        figures["pairs"].append(hover_statistics(t_s[sel][1:n:2], pitch[1:n:2], roll[1:n:2], pair_gyro))
        assert figures["logged"][-1]["repeats"] == 0  # no exact repeats of the pitch
    for reference, runs in figures.items():
        for key, value in MEASURED[reference].items():
            assert np.mean([r[key] for r in runs]) == pytest.approx(value, rel=0.03), (reference, key)


@pytest.mark.parametrize("rate_hz", [250.0, 100.0, 50.0])
def test_no_exact_repeats_of_the_pitch_in_a_healthy_flight(rate_hz):
    for res in run_batch([ScenarioConfig(seed=s, sim=_px4(rate_hz)) for s in range(4)]):
        t, pitch, _, gyro = _published(res.trace)
        assert np.all(np.diff(pitch) != 0.0) and np.all(np.diff(gyro, axis=0) != 0.0)


# --- the fault kinds act on the published estimate -----------------------------------------------

def _fault_run(fault, rate_hz=225.0, seed=6):
    tr = run_scenario(ScenarioConfig(seed=seed, faults=(parse_fault(fault),), sim=_px4(rate_hz))).trace
    m = tr.published
    return tr["time_s"][m], tr["pitch_meas_rad"][m], tr["pitch_est_rad"][m]


def test_a_stuck_estimate_repeats_its_value_exactly():
    t, pub, est = _fault_run("stuck:hold@1.0015")  # onset between two samples
    after = t >= 1.0015
    assert np.all(pub[after] == est[after][0])  # the first sample at or after the onset, held bit for bit
    assert np.all(pub[~after] == est[~after]) and np.all(np.diff(pub[~after]) != 0.0)
    t, pub, _ = _fault_run("stuck:3@1.5")
    assert np.all(pub[t >= 1.5] == 3 * DEG)


def test_an_outlier_is_one_published_sample_and_the_other_kinds_act_on_every_sample():
    t, pub, est = _fault_run("outlier:30@1.0015")  # at 225 Hz, samples at 1.000 and 1.005 s
    hit = np.flatnonzero(pub != est)
    assert len(hit) == 1 and t[hit[0]] == t[t >= 1.0015][0] == pytest.approx(1.005)  # the first sample at or after the onset
    assert pub[hit[0]] - est[hit[0]] == pytest.approx(30 * DEG, abs=1e-12)
    t, pub, est = _fault_run("hard_over:2@1.5")
    np.testing.assert_allclose(pub[t >= 1.5] - est[t >= 1.5], 2 * DEG, atol=1e-12)
    assert np.all(pub[t < 1.5] == est[t < 1.5])
    t, pub, est = _fault_run("slow_varying:0.92@1.5")
    np.testing.assert_allclose(pub[t >= 1.5], 0.92 * est[t >= 1.5], rtol=1e-12)


# --- the firmware flies on the estimate ---------------------------------------------------------

@pytest.mark.parametrize("rate_hz", [1000.0, 250.0, 100.0, 50.0])
def test_the_firmware_settles_on_the_reference_flying_on_the_estimate(rate_hz):
    results = run_batch([ScenarioConfig(seed=s, sim=_px4(rate_hz)) for s in range(8)])
    for res in results:
        m = res.metrics
        # PX4's cascade: an attitude loop of time constant 1 / MC_PITCH_P = 0.15 s over a fast rate loop settles
        # to 2 % in about 4 of them (the paper's LADRC in Fig. 5a: 0.49 s)
        assert m.settling_time_s is not None and m.settling_time_s < 0.6, m
        assert m.overshoot_pct < 2.0 and m.steady_state_error_deg < 0.15
        tr = res.trace
        # between samples the firmware carries the newest sample forward by the estimate's change
        np.testing.assert_allclose(tr["pitch_feedback_rad"], tr["pitch_est_rad"], atol=1e-12)


def test_a_pitch_fault_moves_the_vehicle_as_in_the_paper_profile():
    def offset_deg(sim):
        tr = run_scenario(ScenarioConfig(seed=1, duration_s=4.0, reference=(ReferenceStep(t_s=0.0, pitch_rad=5 * DEG),), faults=(parse_fault("hard_over:2@1.5"),), sim=sim)).trace
        late = tr["time_s"] >= 3.0
        return math.degrees(np.mean(tr["pitch_true_rad"][late] - tr["reference_rad"][late]))

    assert offset_deg(_px4(250)) == pytest.approx(-2.0, abs=0.15)
    assert offset_deg(SimulationParams()) == pytest.approx(-2.0, abs=0.15)


def test_external_pitch_is_flown_for_a_period_carried_by_the_estimate():
    """The companion's correction for a sample holds until the next sample is due (one period plus the
    paper's 5 ms), carried forward by the estimate's own change, then the firmware falls back."""
    sim = _px4(100)
    veh = Vehicle(sim, seed=4, faults=[parse_fault("hard_over:2@0.05")])
    correction = -2 * DEG  # what a companion that found the bias would hand back: measured minus 2 deg
    rows = []
    for k in range(120):
        veh.sense()
        if veh.published and k == 60:
            s = veh.sample()
            rows.append(veh.actuate(s.pitch_rad + correction, s.time_s).copy())
        else:
            rows.append(veh.actuate().copy())
    rows = np.array(rows)
    used = rows[:, K.T_EXT_USED] == 1.0
    timeout_steps = round((sim.firmware.external_pitch_timeout_s + 1 / 100) / DT_S)
    assert np.flatnonzero(used).tolist() == list(range(60, 60 + timeout_steps + 1))
    np.testing.assert_allclose(rows[used, K.T_PITCH_FEEDBACK], rows[used, K.T_PITCH_EST], atol=1e-12)  # the bias removed
    np.testing.assert_allclose(rows[~used & (rows[:, K.T_TIME] > 0.05), K.T_PITCH_FEEDBACK] - rows[~used & (rows[:, K.T_TIME] > 0.05), K.T_PITCH_EST], 2 * DEG, atol=1e-12)


def test_noise_scale_zero_is_a_noise_free_px4_flight():
    quiet = SimulationParams(profile="px4", px4=Px4SensingParams().scaled(0.0))
    tr = run_scenario(ScenarioConfig(duration_s=1.0, sim=quiet)).trace
    np.testing.assert_allclose(tr["pitch_est_rad"], tr["pitch_true_rad"], atol=1e-4)  # the estimator follows the body exactly but for the integration
    assert np.all(tr["turbulence_pitch_nm"] == 0.0)
    with pytest.raises(ValueError):
        Px4SensingParams().scaled(-1.0)
