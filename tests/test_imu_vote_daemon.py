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
