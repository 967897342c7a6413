"""The IMU vote in the daemon, as processes over UDP: beside the px4 profile's vehicle with three
IMUs (lockstep), the daemon asks for SCALED_IMU, SCALED_IMU2 and SCALED_IMU3 once the stream is
diagnosed model-free, joins them by time, names the IMU channel that fails, and the ground
station reads it."""

from __future__ import annotations

import json
import re
import signal

import pytest

from aftc_companion.io.mavlink_codec import mavlink
from tests.mavlink_peers import LOCALHOST, DaemonProcess, SitlProcess, UdpPeer, drain_while_flying, free_udp_port

FAULT = "imu2.accel_x=hard_over:0.8@7"
DURATION_S = 10.0
FLIGHT_TIMEOUT_S = 120.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("imu_vote")
    gcs = UdpPeer(255, 190)
    port = free_udp_port()
    summary = tmp / "summary.json"
    daemon = DaemonProcess(tmp, "--connection", f"udpin://{LOCALHOST}:{port}", "--summary-json", summary, "--log-level", "info")
    vehicle = SitlProcess(
        tmp, "--profile", "px4", "--imus", 3, "--lockstep", "--lockstep-timeout-ms", 30_000, "--duration", DURATION_S, "--fault", FAULT,
        "--gcs-port", gcs.port, "--gcs-local-port", 0, "--onboard-port", port, "--onboard-local-port", 0, "--log-level", "warning",
    )
    try:
        drain_while_flying(vehicle, gcs, FLIGHT_TIMEOUT_S)  # the GCS link read while flying
        vehicle_code = vehicle.wait()
        daemon_code = daemon.stop(signal.SIGTERM)
        yield {"vehicle_code": vehicle_code, "daemon_code": daemon_code, "daemon_err": daemon.stderr, "summary": json.loads(summary.read_text(encoding="utf-8")), "gcs": gcs.log}
    finally:
        vehicle.close()
        daemon.close()
        gcs.close()


def test_the_daemon_names_the_imu_channel_that_failed(flight):
    assert flight["vehicle_code"] == 0 and flight["daemon_code"] == 0, flight["daemon_err"]
    st = flight["summary"]["stats"]
    assert st["mode"] == "model-free"
    assert st["imu_groups"] > 0 and st["imu_messages"] >= 3 * st["imu_groups"]
    (det,) = flight["summary"]["detections"]
    assert (det["sensor"], det["imu"], det["kind"]) == ("accel_x", 2, "hard_over")
    assert det["size_est"] == pytest.approx(0.8, abs=0.08)
    assert 6.95 <= det["onset_t_s"] <= 7.05 and det["t_s"] < 7.6


def test_the_ground_station_reads_it_at_the_accelerometers_severity(flight):
    texts = [(m.severity, m.text) for m in flight["gcs"] if m.get_type() == "STATUSTEXT" and m.text.startswith("AFTC: imu")]
    (severity, text), = texts
    assert severity == mavlink.MAV_SEVERITY_ERROR
    assert re.fullmatch(r"AFTC: imu2 accel_x hard_over 0\.\d+ m/s\^2 @\d+\.\d{3}s", text), text
    # and its NAMED_VALUE: no IMU channel at fault until the detection, imu2's accel_x after it
    masks = [(m.time_boot_ms, m.value) for m in flight["gcs"] if m.get_type() == "NAMED_VALUE_INT" and m.name == "aftc_imu"]
    (det,) = flight["summary"]["detections"]
    assert {v for t, v in masks if t < 1000 * det["t_s"] - 100} == {0} and {v for t, v in masks if t > 1000 * det["t_s"] + 200} == {1 << 15}


FAILOVER_FAULT = "imu0.gyro_y=hard_over:3@5"  # on the IMU the vehicle flies on


@pytest.fixture(scope="module")
def failover(tmp_path_factory):
    """The same vehicle, the fault on IMU 0 (the one in use), the daemon with ``imu_failover``."""
    tmp = tmp_path_factory.mktemp("imu_failover")
    gcs = UdpPeer(255, 190)
    port = free_udp_port()
    summary, vehicle_summary = tmp / "summary.json", tmp / "vehicle.json"
    config = tmp / "aftc.toml"
    config.write_text("imu_failover = true\n", encoding="utf-8")
    daemon = DaemonProcess(tmp, "--config", config, "--connection", f"udpin://{LOCALHOST}:{port}", "--summary-json", summary, "--log-level", "info")
    vehicle = SitlProcess(
        tmp, "--profile", "px4", "--imus", 3, "--lockstep", "--lockstep-timeout-ms", 30_000, "--duration", 11.0, "--fault", FAILOVER_FAULT,
        "--gcs-port", gcs.port, "--gcs-local-port", 0, "--onboard-port", port, "--onboard-local-port", 0, "--log-level", "warning",
        "--summary-json", vehicle_summary,
    )
    try:
        drain_while_flying(vehicle, gcs, FLIGHT_TIMEOUT_S)
        vehicle_code = vehicle.wait()
        daemon_code = daemon.stop(signal.SIGTERM)
        yield {
            "codes": (vehicle_code, daemon_code), "daemon_err": daemon.stderr, "gcs": gcs.log,
            "summary": json.loads(summary.read_text(encoding="utf-8")), "vehicle": json.loads(vehicle_summary.read_text(encoding="utf-8")),
        }
    finally:
        vehicle.close()
        daemon.close()
        gcs.close()


def test_an_imu_named_failed_is_disabled_by_its_priority_and_the_vehicle_fails_over(failover):
    assert failover["codes"] == (0, 0), failover["daemon_err"]
    st = failover["summary"]["stats"]
    (det,) = failover["summary"]["detections"]
    assert (det["sensor"], det["imu"], det["kind"]) == ("gyro_y", 0, "hard_over") and 5.0 <= det["t_s"] < 5.6
    (req,) = st["imu_failovers"]
    assert (req["imu"], req["parameter"], req["outcome"], req["tries"], req["answered_value"]) == (0, "CAL_GYRO0_PRIO", "confirmed", 1, 0)
    # the vehicle stopped IMU 0 at the next whole second, and its voter left it for IMU 1
    (off,) = failover["vehicle"]["imus_off"]
    assert (off["imu"], off["sensor"], off["cause"]) == (0, "imu", "CAL_GYRO0_PRIO 0") and off["t_s"] == pytest.approx(6.0, abs=0.005)
    moves = sorted((e["sensor"], e["imu"], e["reason"], e["selected"]) for e in failover["vehicle"]["imu_events"] if e["kind"] == "failover")
    assert moves == [("accel", 0, "TIMEOUT", 1), ("gyro", 0, "TIMEOUT", 1)]
    # the daemon learnt the IMUs left and voted on them again; no more detections
    assert st["imu_relearns"] == 1 and st["imu_groups"] > 0


def test_the_ground_station_reads_the_failover(failover):
    texts = [(m.severity, m.text) for m in failover["gcs"] if m.get_type() == "STATUSTEXT"]
    (fault, disabled) = [t for t in texts if t[1].startswith("AFTC: imu")]
    assert fault[0] == mavlink.MAV_SEVERITY_CRITICAL and re.fullmatch(r"AFTC: imu0 gyro_y hard_over \d\.\d+ deg/s @5\.\d{3}s", fault[1]), fault
    assert disabled == (mavlink.MAV_SEVERITY_WARNING, "AFTC: imu0 disabled (CAL_GYRO0_PRIO 0)")
    assert any(sev == mavlink.MAV_SEVERITY_EMERGENCY and "#0 fail:  TIMEOUT!" in text for sev, text in texts)  # PX4's own words for it
