"""The contract of lockstep equality: vehicle and daemon as processes over UDP = ``run_aftc`` in process.

The vehicle (``python -m sitl_shim.mavlink --lockstep``) and the
daemon (``python -m aftc_companion.apps.daemon``) run as separate processes over
UDP loopback, with a ground-station peer on the vehicle's GCS link. The
vehicle's trace must equal ``run_aftc``'s for the same seed, fault, reference
and duration bit for bit, its summary JSON must carry ``run_aftc``'s metrics,
and the daemon's detections (its summary JSON) must equal ``run_aftc``'s
exactly. The same run checks the daemon's clean SIGTERM exit, its tlog and
that its STATUSTEXT reaches the ground station.
"""

from __future__ import annotations

import json
import re
import signal

import numpy as np
import pytest

from aftc_companion.research.closed_loop import run_aftc
from aftc_companion.core.diagnosis import DiagnoserConfig
from aftc_companion.io.mavlink_codec import mavlink
from sitl_shim import kernel as K
from aftc_companion.core.faults import parse_fault
from sitl_shim.metrics import fault_effect_settling
from sitl_shim.scenario import ScenarioConfig, run_batch

from tests.mavlink_peers import LOCALHOST, DaemonProcess, SitlProcess, UdpPeer, drain_while_flying, free_udp_port

SEED = 11
FAULT = "hard_over:2@1.5"
DURATION_S = 3.0  # the paper's run length
STEPS = 3000
LOCKSTEP_TIMEOUT_MS = 30_000  # a timed-out step would break equality; none may happen
FLIGHT_TIMEOUT_S = 90.0  # daemon start (loading the forests) + the lockstep flight


@pytest.fixture(scope="module")
def e2e(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    gcs = UdpPeer(255, 190)
    port = free_udp_port()
    trace, summary, tlog, vehicle_summary = tmp / "trace.npz", tmp / "summary.json", tmp / "companion.tlog", tmp / "vehicle_summary.json"
    # the in-process run has no flight phase: the daemon diagnoses from the first sample too
    daemon = DaemonProcess(tmp, "--connection", f"udpin://{LOCALHOST}:{port}", "--summary-json", summary, "--tlog", tlog, "--log-format", "json", "--log-level", "info", "--flight-phase", "ignore")
    vehicle = SitlProcess(
        tmp, "--lockstep", "--lockstep-timeout-ms", LOCKSTEP_TIMEOUT_MS, "--duration", DURATION_S, "--seed", SEED, "--fault", FAULT, "--trace", trace,
        "--summary-json", vehicle_summary, "--gcs-port", gcs.port, "--gcs-local-port", 0, "--onboard-port", port, "--onboard-local-port", 0, "--log-level", "warning",
    )
    try:
        drain_while_flying(vehicle, gcs, FLIGHT_TIMEOUT_S)  # the GCS link read while flying
        vehicle_code = vehicle.wait()
        daemon_code = daemon.stop(signal.SIGTERM)
        yield {
            "vehicle_code": vehicle_code, "vehicle_err": vehicle.stderr, "vehicle_summary": json.loads(vehicle_summary.read_text(encoding="utf-8")),
            "daemon_code": daemon_code, "daemon_err": daemon.stderr, "gcs": gcs.log, "gcs_drops": gcs.kernel_drops(),
            "trace": np.load(trace), "summary": json.loads(summary.read_text(encoding="utf-8")), "tlog": tlog,
        }
    finally:
        vehicle.close()
        daemon.close()
        gcs.close()


@pytest.fixture(scope="module")
def in_process(witness_models):
    dcfg = DiagnoserConfig.for_method("ours")
    config = ScenarioConfig(controller="aftc", seed=SEED, duration_s=DURATION_S, faults=(parse_fault(FAULT),))
    return run_aftc(config, witness_models, dcfg)


def test_both_processes_exit_cleanly(e2e):
    assert e2e["vehicle_code"] == 0, e2e["vehicle_err"]
    assert e2e["daemon_code"] == 0, e2e["daemon_err"]
    stats = e2e["vehicle_summary"]["stats"]
    assert (stats["steps"], stats["lockstep_timeouts"], stats["corrections_used"], stats["steps_on_correction"]) == (STEPS, 0, STEPS, STEPS)


def test_trace_equals_run_aftc_bit_for_bit(e2e, in_process):
    npz = e2e["trace"]
    data = np.column_stack([npz[name] for name in K.TRACE_NAMES])
    np.testing.assert_array_equal(data, in_process.trace.data)


def test_vehicle_summary_carries_the_faults_and_run_aftc_metrics(e2e, in_process):
    doc = e2e["vehicle_summary"]
    assert doc["faults"] == [{**parse_fault(FAULT).to_json(), "unit": "deg", "source": "scripted", "cleared_t_s": None}]
    cfg = in_process.config
    (twin,) = run_batch([cfg.model_copy(update={"controller": "pftc", "faults": ()})])  # as aftc evaluate flies the twin
    tr = in_process.trace
    effect = fault_effect_settling(tr["pitch_true_rad"], twin.trace["pitch_true_rad"], tr["reference_rad"], 1.5, cfg.sim.firmware.dt_s, max(abs(r.pitch_rad) for r in cfg.reference))
    assert doc["metrics"] == {**in_process.metrics.to_json(), "fault_effect_settling_s": effect}


def test_detections_equal_run_aftc_exactly(e2e, in_process):
    assert e2e["summary"]["detections"] == in_process.detections
    assert [d["kind"] for d in in_process.detections] == ["hard_over"]


def test_daemon_stats_and_final_log_line(e2e):
    stats = e2e["summary"]["stats"]
    assert (stats["samples"], stats["corrections_sent"], stats["corrections_failed"]) == (STEPS, STEPS, 0)
    assert (stats["spoofed"], stats["bad_frames"], stats["handler_errors"], stats["detections"]) == (0, 0, 0, 1)
    lines = [json.loads(l) for l in e2e["daemon_err"].splitlines() if l.startswith("{")]
    assert lines[-1]["event"] == "stats" and lines[-1]["samples"] == STEPS  # the final stats line, as JSON
    assert any(l.get("event") == "detection" and l["kind"] == "hard_over" for l in lines)


def test_the_ground_station_sees_the_daemon_statustext(e2e):
    assert e2e["gcs_drops"] in (0, None), f"the kernel dropped {e2e['gcs_drops']} datagrams for the ground station's socket"
    texts = [m for m in e2e["gcs"] if m.get_type() == "STATUSTEXT" and (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)]
    mode, detection, *repeats = texts
    assert (mode.severity, mode.text) == (mavlink.MAV_SEVERITY_NOTICE, "AFTC: nominal diagnosis at 1000 Hz")
    assert detection.severity == mavlink.MAV_SEVERITY_ERROR
    # the standing fault said again (at most every 3 s of wall time), with its decision time
    assert all(r.severity == mavlink.MAV_SEVERITY_ERROR and r.text.split(" @")[1] == detection.text.split(" @")[1] for r in repeats)
    assert re.fullmatch(r"AFTC: hard_over \d\.\d\d deg @1\.5\d\ds", detection.text)
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191 and m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER for m in e2e["gcs"])


def test_tlog_holds_both_directions(e2e, monkeypatch):
    monkeypatch.setenv("MAVLINK20", "1")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(e2e["tlog"]), dialect="common")
    counts: dict = {}
    try:
        while (m := conn.recv_msg()) is not None:
            key = (m.get_type(), m.get_srcComponent())
            counts[key] = counts.get(key, 0) + 1
    finally:
        conn.close()
    assert counts[("ODOMETRY", 191)] == STEPS and counts[("HIGHRES_IMU", 1)] == STEPS and counts[("STATUSTEXT", 191)] == 2 + e2e["summary"]["stats"]["fault_repeats"]  # the mode, the detection, its repeats
