"""`aftc replay --inject` on an IMU channel: the logged IMU faulted, the attitude re-estimated from it.

The faults on synthetic series first, then on the real PX4 logs of ../shared/data/real-flight/:
with nothing injected the re-estimated attitude follows the logged one within the logged
attitude's own wander and raises no alarm; a gyro bias moves the estimate as a gyro bias moves
the px4 profile's estimate; an accelerometer bias tilts it; a default-profile log (attitude at
20 Hz) is diagnosed from its IMU.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from aftc_companion.apps import cli
from aftc_companion.apps.replay import replay
from aftc_companion.core.diagnosis import DiagnoserConfig
from aftc_companion.core.estimator import EstimatorGains
from aftc_companion.core.faults import parse_fault
from aftc_companion.io.flightlog import read_flight_log
from aftc_companion.io.reestimation import fault_imu, interpolate_quaternions, reestimate_log
from aftc_companion.core.samples import pitch_to_quaternion, quaternion_to_euler

from tests.test_replay import LOGS_DIR

DEG = math.pi / 180.0
HIL = "rflymad_hil_motor_fault_a.ulg"
HIL_AIRBORNE = (2.5, 18.0)  # armed, airborne and settled, before the motor fault (s, log clock)
DEFAULT_PROFILE = "rflysim_sitl_gyro_noise_gain_5.ulg"  # attitude logged at 20 Hz, IMU at 250 Hz
DEFAULT_AIRBORNE = (25.0, 38.0)  # hover before the gyro noise fault (38.7 s)

needs_logs = pytest.mark.skipif(not LOGS_DIR.is_dir(), reason=f"the real logs are not at {LOGS_DIR}")


# --- the faults on a series -------------------------------------------------------------


def _series(n=200):
    t = np.arange(n) * 0.004
    rng = np.random.default_rng(1)
    gyro = 0.01 * rng.standard_normal((n, 3))
    accel = np.tile([0.0, 0.0, -9.81], (n, 1)) + 0.05 * rng.standard_normal((n, 3))
    return t, gyro, accel


@pytest.mark.parametrize(
    "fault, check",
    [
        ("gyro_y=hard_over:3@0.4", lambda g0, g, on: np.allclose(g[on, 1] - g0[on, 1], 3 * DEG)),
        ("gyro_x=slow_varying:1.5@0.4", lambda g0, g, on: np.allclose(g[on, 0], 1.5 * g0[on, 0])),
        ("gyro_z=stuck:hold@0.4", lambda g0, g, on: np.all(g[on, 2] == g0[on, 2][0])),
        ("gyro_z=stuck:2@0.4", lambda g0, g, on: np.allclose(g[on, 2], 2 * DEG)),
        ("gyro_y=outlier:100@0.4", lambda g0, g, on: np.flatnonzero(g[:, 1] != g0[:, 1]).tolist() == [int(np.argmax(on))]),
        ("gyro_y=drift:1@0.4", lambda g0, g, on: np.allclose(g[on, 1] - g0[on, 1], 1 * DEG * (np.arange(200)[on] * 0.004 - 0.4))),
    ],
)
def test_each_gyro_fault_kind_acts_on_its_channel_from_its_onset(fault, check):
    t, gyro, accel = _series()
    g, a = fault_imu(t, gyro, accel, [parse_fault(fault)])
    on = t + 1e-9 >= 0.4
    assert check(gyro, g, on)
    assert np.array_equal(g[~on], gyro[~on]) and np.array_equal(a, accel)  # nothing before the onset, nothing else
    others = [c for c in range(3) if c != "xyz".index(fault.split("=")[0][-1])]
    assert np.array_equal(g[:, others], gyro[:, others])


def test_a_noise_fault_multiplies_the_channels_own_noise_and_an_accelerometer_bias_is_in_m_s2():
    t, gyro, accel = _series(4000)
    t = np.arange(4000) * 0.004
    _, a = fault_imu(t, gyro, accel, [parse_fault("accel_z=noise:5@0"), parse_fault("accel_x=hard_over:0.5@0")])
    assert np.std(a[:, 2] - accel[:, 2]) == pytest.approx(4 * 0.05, rel=0.1)  # (5 - 1) x the white noise's sd
    assert np.allclose(a[:, 0] - accel[:, 0], 0.5)
    again, _ = fault_imu(t, gyro, accel, [parse_fault("gyro_x=noise:5@0")])
    assert np.array_equal(again, fault_imu(t, gyro, accel, [parse_fault("gyro_x=noise:5@0")])[0])  # seeded


def test_faults_of_the_attitude_or_of_another_imu_are_refused():
    t, gyro, accel = _series()
    for text, needle in (("pitch=hard_over:2@1", "not an IMU fault"), ("imu1.gyro_y=hard_over:2@1", "one IMU")):
        with pytest.raises(ValueError, match=needle):
            fault_imu(t, gyro, accel, [parse_fault(text)])


def test_quaternions_are_interpolated_on_the_shorter_arc_and_held_beyond_the_ends():
    q = np.array([pitch_to_quaternion(0.0, 0.0, 0.0), [-v for v in pitch_to_quaternion(0.2, 0.0, 0.0)]])  # the second on the far arc
    out = interpolate_quaternions(np.array([0.0, 1.0]), q, np.array([-1.0, 0.5, 2.0]))
    pitches = [quaternion_to_euler(tuple(r))[1] for r in out]
    assert pitches == pytest.approx([0.0, 0.1, 0.2], abs=1e-3)


# --- on the real logs ------------------------------------------------------------------


def _reestimated(name, faults=(), stretch=HIL_AIRBORNE):
    log = read_flight_log(LOGS_DIR / name)
    logged = [(t, m.roll, m.pitch) for t, m in log.messages if m.get_type() == "ATTITUDE"]
    r = reestimate_log(log, [parse_fault(f) for f in faults], *stretch)
    return log, r, np.array(logged)


def _pitch_at(log, t_s):
    att = [(t, m.pitch) for t, m in log.messages if m.get_type() == "ATTITUDE"]
    return att[int(np.searchsorted([a[0] for a in att], t_s)) - 1][1]


@needs_logs
@pytest.mark.parametrize("name, stretch", [(HIL, HIL_AIRBORNE), (DEFAULT_PROFILE, DEFAULT_AIRBORNE), ("px4_cuav_default_profile_gps_interference.ulg", (6.5, 60.0))])
def test_with_nothing_injected_the_reestimate_follows_the_logged_attitude_within_its_wander(name, stretch, witness_models):
    log, r, _ = _reestimated(name, stretch=stretch)
    assert log.reestimated and log.imu_series.has_bias and r.compared > 100
    for angle in ("roll", "pitch"):
        assert r.deviation_deg[angle]["rms"] < 0.1 and r.deviation_deg[angle]["rms"] < r.logged_wander_deg[angle], (angle, r.to_json())
    assert log.attitude_rate_hz == pytest.approx(log.imu_rate_hz, rel=0.05)  # an attitude per IMU sample, as EKF2 publishes it
    doc = replay(log, DiagnoserConfig(), witness_models, t_from=stretch[0], t_to=stretch[1])
    assert doc["reestimated"] is True and doc["diagnosing_s"] > 5.0
    assert [d for d in doc["detections"] if d["kind"] not in ("normal", "unknown")] == []


@needs_logs
def test_a_gyro_bias_moves_the_estimate_as_it_moves_the_px4_profiles():
    clean, _, _ = _reestimated(HIL)
    log, _, _ = _reestimated(HIL, ["gyro_y=hard_over:3@12"])
    b = 3 * DEG
    before = _pitch_at(log, 11.9) - _pitch_at(clean, 11.9)
    after_1s = _pitch_at(log, 13.0) - _pitch_at(clean, 13.0)
    after_5s = _pitch_at(log, 17.0) - _pitch_at(clean, 17.0)
    assert before == 0.0
    # propagated with the biased gyro, held by the accelerometer's correction at ATT_W_ACC: at most b / w_acc
    w_acc = EstimatorGains().accel_weight
    assert 0.7 * b * (1 - math.exp(-w_acc * 1.0)) / w_acc < after_1s < b * 1.0
    assert after_1s < after_5s < b / w_acc
    imu = [m for t, m in log.messages if m.get_type() == "HIGHRES_IMU" and t >= 12.0]
    imu_clean = [m for t, m in clean.messages if m.get_type() == "HIGHRES_IMU" and t >= 12.0]
    assert imu[0].ygyro - imu_clean[0].ygyro == pytest.approx(b, rel=1e-5)  # the stream carries the faulted gyro


@needs_logs
def test_an_accelerometer_bias_tilts_the_estimate():
    clean, _, _ = _reestimated(HIL)
    log, _, _ = _reestimated(HIL, ["accel_x=hard_over:0.5@8"])
    tilt = _pitch_at(log, 17.9) - _pitch_at(clean, 17.9)
    # +x specific force reads as a nose-up tilt: the reference turns by atan(0.5 / g) = 2.9 deg, the
    # estimate follows at ATT_W_ACC, its gyro-bias learning (ATT_W_GYRO_BIAS) overshooting a little
    assert 0.7 * math.atan(0.5 / 9.80665) < tilt < 1.3 * math.atan(0.5 / 9.80665)


@needs_logs
def test_the_command_line_reestimates_and_says_so(tmp_path):
    out = tmp_path / "replay.json"
    proc = subprocess.run(
        [sys.executable, "-m", "aftc_companion.apps.cli", "replay", str(LOGS_DIR / HIL), "--inject", "gyro_y=hard_over:3@12", "--to", "18", "--json", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["reestimated"] is True and doc["injected"] == [{"kind": "hard_over", "size": pytest.approx(3.0), "t_s": 12.0, "sensor": "gyro_y", "imu": 0}]
    assert doc["reestimation"]["samples"] > 3000 and doc["reestimation"]["deviation_deg"]["pitch"]["max"] > 3.0
    assert "attitude re-estimated from the faulted IMU" in proc.stdout and "re-estimated - logged" in proc.stdout
    plain = read_flight_log(LOGS_DIR / "px4_cubeorange_hop.ulg")
    assert plain.reestimated is False and plain.to_json()["reestimated"] is False


@needs_logs
def test_a_default_profile_log_is_diagnosed_from_its_imu_without_asking(capsys):
    """The minimum rate applies to the IMU (issue 22): the 20 Hz attitude is re-estimated from it, and said."""
    log = str(LOGS_DIR / DEFAULT_PROFILE)
    assert cli.main(["replay", log, "--to", "30"]) == 0
    out = capsys.readouterr().out
    assert "attitude 20 Hz" in out and "attitude logged at 20 Hz, below the 50 Hz the diagnosis needs: diagnosing the attitude re-estimated from the IMU at" in out
    assert cli.main(["replay", log, "--quiet", "--reestimate", "--to", "30"]) == 0
    assert cli.main(["replay", log, "--quiet", "--inject", "imu1.gyro_y=hard_over:3@27"]) == 2
    assert "one IMU" in capsys.readouterr().err
