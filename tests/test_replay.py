"""`aftc replay` on the real PX4 logs of ../shared/data/real-flight/ (issue 9's acceptance).

On every log: no sensor-fault alarm in healthy flight (armed, airborne, settled); each of
hard_over:2, stuck:hold, slow_varying:0.92 and outlier:30 injected into a healthy stretch is
detected with the right class within 0.05 s and its size within 5 %; the RflyMAD motor failure
(near 19.1 s) is not called a pitch-sensor fault.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from aftc_companion.apps.replay import replay
from aftc_companion.core.diagnosis import DiagnoserConfig
from aftc_companion.core.faults import parse_fault
from aftc_companion.io.flightlog import FlightLogError, inject_faults, read_flight_log
from aftc_companion.io.mavlink_codec import mavlink

#: the logs beside the clone (``../shared``), or where $AFTC_REAL_LOGS says
LOGS_DIR = Path(os.environ.get("AFTC_REAL_LOGS") or Path(__file__).resolve().parents[2] / "shared" / "data" / "real-flight")
#: a healthy stretch of each log (armed, airborne, settled), where the faults are injected (s, log clock)
HEALTHY_T_S = {"rflymad_hil_motor_fault_a.ulg": 12.0, "rflymad_hil_motor_fault_b.ulg": 12.0, "px4_cubeorange_hop.ulg": 2.9}
MOTOR_FAULT_T_S = 19.1  # RflyMAD's commanded motor fault (README of the logs)
DELAY_LIMIT_S = 0.05
SIZE_TOLERANCE = 0.05
INJECTED = {"hard_over:2": 2.0, "stuck:hold": None, "slow_varying:0.92": 0.92, "outlier:30": 30.0}

pytestmark = pytest.mark.skipif(not LOGS_DIR.is_dir(), reason=f"the real logs are not at {LOGS_DIR}")


@pytest.fixture(scope="module")
def ours_models(witness_models):
    return witness_models


def _replay(name: str, models, faults=()):
    log = read_flight_log(LOGS_DIR / name)
    inject_faults(log, [parse_fault(f) for f in faults])
    return replay(log, DiagnoserConfig(), models)


@pytest.mark.parametrize("name", sorted(HEALTHY_T_S))
def test_healthy_flight_raises_no_sensor_fault_alarm(name, ours_models):
    doc = _replay(name, ours_models)
    assert doc["mode"] == "model-free"  # no applied control at the models' 1 kHz
    assert doc["diagnosing_s"] > 0.5  # it did diagnose, armed and airborne
    faults = [d for d in doc["detections"] if d["kind"] not in ("normal", "unknown")]
    assert faults == []
    assert doc["numerical_failures"] == 0 and doc["invalid_samples"] == 0


@pytest.mark.parametrize("name", sorted(HEALTHY_T_S))
@pytest.mark.parametrize("fault", sorted(INJECTED))
def test_an_injected_fault_is_detected_classified_and_sized(name, fault, ours_models):
    t_f = HEALTHY_T_S[name]
    doc = _replay(name, ours_models, [f"{fault}@{t_f}"])
    after = [d for d in doc["detections"] if d["t_s"] >= t_f - 1e-9]
    assert after, doc["detections"]
    first = after[0]
    kind = fault.split(":")[0]
    assert first["kind"] == kind
    assert first["t_s"] - t_f <= DELAY_LIMIT_S
    assert not [d for d in doc["detections"] if d["t_s"] < t_f]  # nothing before the onset
    true = INJECTED[fault]
    if true is not None:
        assert first["size_est"] == pytest.approx(true, rel=SIZE_TOLERANCE)
        assert first["size_final"] == pytest.approx(true, rel=SIZE_TOLERANCE)


@pytest.mark.parametrize("name", ["rflymad_hil_motor_fault_a.ulg", "rflymad_hil_motor_fault_b.ulg"])
def test_the_motor_failure_is_not_called_a_pitch_sensor_fault(name, ours_models):
    doc = _replay(name, ours_models)
    late = [d for d in doc["detections"] if d["t_s"] >= MOTOR_FAULT_T_S - 0.5]
    assert all(d["kind"] in ("unknown", "normal") for d in late), late


def test_the_log_is_read_at_its_own_rates_and_clock():
    log = read_flight_log(LOGS_DIR / "rflymad_hil_motor_fault_a.ulg")
    assert 240 < log.attitude_rate_hz < 260 and log.setpoint_rate_hz == pytest.approx(112, abs=5)
    assert 22.4 < log.duration_s < 22.6 and log.software == "v1.12.3"
    times = [t for t, _ in log.messages]
    assert times == sorted(times) and times[0] >= 0.0


def test_the_command_line_contract(tmp_path):
    out = tmp_path / "replay.json"
    name = "px4_cubeorange_hop.ulg"
    proc = subprocess.run(
        [sys.executable, "-m", "aftc_companion.apps.cli", "replay", str(LOGS_DIR / name), "--inject", "hard_over:2@2.9", "--json", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["log"].endswith(name) and 150 < doc["attitude_rate_hz"] < 250 and doc["duration_s"] > 6
    (det,) = doc["detections"]
    assert {"t_s", "kind", "size_est"} <= set(det) and det["kind"] == "hard_over" and 2.9 <= det["t_s"] <= 2.95
    assert doc["injected"] == [{"kind": "hard_over", "size": 2.0, "t_s": 2.9, "sensor": "pitch", "imu": None}]
    assert "detected hard_over" in proc.stdout


def _tlog(path: Path, rate_hz: float, seconds: float) -> None:
    """A tlog of ATTITUDE and HIGHRES_IMU from component 1 at ``rate_hz``."""
    mav = mavlink.MAVLink(None, 1, 1)
    with open(path, "wb") as fh:
        n = round(seconds * rate_hz)
        for k in range(n):
            t_us = round(k * 1e6 / rate_hz)
            for m in (mavlink.MAVLink_highres_imu_message(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0), mavlink.MAVLink_attitude_message(t_us // 1000, 0.0, 0.03 + 1e-5 * math.sin(k), 0.0, 0.0, 0.0, 0.0)):
                frame = m.pack(mav)
                mav.seq = (mav.seq + 1) % 256
                fh.write(struct.pack(">Q", 1_700_000_000_000_000 + t_us) + frame)


def test_a_tlog_is_replayed_and_a_slow_one_refused(tmp_path, capsys):
    from aftc_companion.apps import cli

    ok = tmp_path / "fast.tlog"
    _tlog(ok, 100.0, 3.0)
    log = read_flight_log(ok)
    assert log.format == "tlog" and log.attitude_rate_hz == pytest.approx(100.0, rel=0.02) and log.control_rate_hz is None
    slow = tmp_path / "slow.tlog"
    _tlog(slow, 30.0, 3.0)
    assert cli.main(["replay", str(slow)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "IMU at 30 Hz, attitude at 30 Hz: below the 50 Hz" in err


def test_bad_logs_are_refused_in_one_line(tmp_path):
    bad = tmp_path / "x.ulg"
    bad.write_bytes(b"not a ulog at all")
    with pytest.raises(FlightLogError, match="not a readable ULog"):
        read_flight_log(bad)
    other = tmp_path / "x.txt"
    other.write_text("x", encoding="utf-8")
    with pytest.raises(FlightLogError, match="unknown log format"):
        read_flight_log(other)
    with pytest.raises(FlightLogError, match="no such log"):
        read_flight_log(tmp_path / "missing.ulg")


DEFAULT_PROFILE_LOGS = ("px4_cuav_default_profile_gps_interference.ulg", "rflysim_sitl_accel_noise_gain_5.ulg", "rflysim_sitl_gyro_noise_gain_5.ulg")


@pytest.mark.parametrize("name", DEFAULT_PROFILE_LOGS)
def test_a_default_profile_log_is_diagnosed_from_its_imu(name, tmp_path, capsys):
    """PX4's default logging profile: attitude at 20 Hz, sensor_combined at 180-200 Hz. The
    minimum rate applies to the IMU: the attitude is re-estimated from it and diagnosed."""
    from aftc_companion.apps import cli

    if not (LOGS_DIR / name).exists():
        pytest.skip(f"{name} is not in {LOGS_DIR}")
    out = tmp_path / "replay.json"
    assert cli.main(["replay", str(LOGS_DIR / name), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert 15 < doc["logged_attitude_rate_hz"] < 25 and 150 < doc["attitude_rate_hz"] < 250
    assert doc["reestimation"] is not None and doc["diagnosing_s"] > 30
    assert "attitude logged at 20 Hz, below the 50 Hz the diagnosis needs: diagnosing the attitude re-estimated from the IMU at" in text
    assert [d for d in doc["detections"] if d["kind"] not in ("normal", "unknown") and d["sensor"] == "pitch"] == []
    imu = [(d["sensor"], d["imu"], d["kind"]) for d in doc["detections"] if d["sensor"] != "pitch"]
    if "noise" not in name:
        assert imu == []
        return
    # RflySim's noise x5 of one sensor from 38.5-38.7 s (README): that sensor's three axes, as noise, on IMU 0
    sensor = "accel" if "accel" in name else "gyro"
    assert sorted(imu) == [(f"{sensor}_{a}", 0, "noise") for a in "xyz"]
    for d in doc["detections"]:
        assert 38.4 <= d["onset_t_s"] <= 39.0 and d["t_s"] - d["onset_t_s"] < 2.0 and d["size_est"] > 10  # the median rises once half its window is noisy


@pytest.mark.parametrize("name", ["rflymad_hil_motor_fault_a.ulg", "rflymad_hil_motor_fault_b.ulg"])
def test_a_motor_failure_is_no_imu_fault(name, ours_models):
    """The vehicle shakes and tumbles after the motor fault: no IMU channel is named failed (at
    most an unknown: the gyro and the accelerometer both)."""
    doc = _replay(name, ours_models)
    assert [d for d in doc["detections"] if d["sensor"] != "pitch" and d["kind"] != "unknown"] == []


def test_a_tlog_with_every_imus_stream_is_voted_on_as_the_daemon_does(tmp_path):
    """A daemon's tlog holds SCALED_IMU, SCALED_IMU2 and SCALED_IMU3 beside the samples: replayed,
    the vote joins them by time and names the IMU (here a px4 flight of three IMUs, IMU 2's
    accelerometer x biased 0.8 m/s^2 from 5 s, written as the shim streams it)."""
    from aftc_companion.io.mavlink_codec import scaled_imu_message
    from aftc_companion.research.closed_loop import imu_samples
    from sitl_shim import kernel as K
    from sitl_shim.params import SimulationParams
    from sitl_shim.scenario import ScenarioConfig, run_scenario

    cfg = ScenarioConfig(seed=3, duration_s=9.0, sim=SimulationParams(profile="px4", imus=3), faults=(parse_fault("imu2.accel_x=hard_over:0.8@5"),))
    res = run_scenario(cfg)
    data, pub = res.trace.data, res.trace.published
    mav = mavlink.MAVLink(None, 1, 1)
    path = tmp_path / "three.tlog"

    with open(path, "wb") as fh:
        for k in range(len(data)):
            if not pub[k]:
                continue
            row = data[k]
            t = float(row[K.T_TIME])
            gyros, accels = imu_samples(row, 3)
            att = mavlink.MAVLink_attitude_message(round(t * 1000), float(row[K.T_ROLL_MEAS]), float(row[K.T_PITCH_MEAS]), float(row[K.T_YAW_MEAS]), *gyros[0])
            imu = mavlink.MAVLink_highres_imu_message(round(t * 1e6), *accels[0], *gyros[0], 0, 0, 0, 0, 0, 0, 0, 0x3F, 0)
            msgs = [imu, att] + [scaled_imu_message(i, t, gyros[i], accels[i]) for i in range(3)]
            for m in msgs:
                frame = m.pack(mav)
                mav.seq = (mav.seq + 1) % 256
                fh.write(struct.pack(">Q", 1_700_000_000_000_000 + round(t * 1e6)) + frame)
    log = read_flight_log(path)
    assert log.scaled_imus == 3
    doc = replay(log, DiagnoserConfig(), None)
    assert doc["vote_imus"] == [0, 1, 2]
    (det,) = [d for d in doc["detections"] if d["sensor"] != "pitch"]
    assert (det["sensor"], det["imu"], det["kind"]) == ("accel_x", 2, "hard_over") and det["size_est"] == pytest.approx(0.8, abs=0.08)
