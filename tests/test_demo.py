"""``aftc demo``: its report from the two summary files, end to end (lockstep, free ports), and the CLI wiring of run, sitl and demo."""

from __future__ import annotations

import io
import json
import re
import types

import pytest

from aftc_companion.apps import cli, demo
from aftc_companion.io.processes import ProcessPair, write_json_atomic
from sitl_shim.mavlink import SitlStats

from tests.mavlink_peers import free_udp_port

DEMO_DURATION_S = 2.5
ONSET_S = 1.5
STEPS = 2500


def _vehicle_summary(faults=(("hard_over", 2.0, ONSET_S),), metrics=True) -> dict:
    """A vehicle summary JSON as the vehicle writes it (its stats from SitlStats itself)."""
    stats = SitlStats(steps=STEPS, sim_time_s=2.5, wall_time_s=5.0, cpu_time_s=1.0, corrections_used=STEPS, steps_on_correction=2400, lockstep_timeouts=3)
    return {
        "stats": stats.to_json(),
        "faults": [{"kind": k, "size": size, "unit": "deg", "t_s": t, "source": "scripted", "cleared_t_s": None} for k, size, t in faults],
        "metrics": None if not metrics else {
            "settling_time_s": 0.5, "fault_settling_time_s": 0.9, "overshoot_pct": 1.0, "steady_state_error_deg": 0.1,
            "max_abs_error_deg": 1.047, "iae_deg_s": 0.3, "lost_control_t_s": None, "fault_effect_settling_s": 0.25,
        },
    }


def _daemon_summary(*detections) -> dict:
    stats = {"samples": STEPS, "corrections_sent": STEPS, "corrections_failed": 0, "decisions": 200, "max_latency_ms": 2.5, "mean_latency_ms": 0.4}
    return {"detections": [{"t_s": t, "kind": k, "size_est": 1.9, "size_final": 2.0} for k, t in detections], "stats": stats}


def _report(vehicle, daemon) -> tuple[bool, str]:
    out = io.StringIO()
    ok = demo.report(vehicle, daemon, out)
    return ok, out.getvalue()


def test_report_reads_the_vehicle_and_daemon_summaries():
    ok, text = _report(_vehicle_summary(), _daemon_summary(("hard_over", 1.52)))
    assert ok
    assert "sitl: 2500 steps (2.500 s simulated) in 5.000 s, real-time factor 0.50, cpu 20 %" in text
    assert "flew 2400 of 2500 steps on the companion's pitch (96.0 %); corrections used 2500; lockstep timeouts 3" in text
    assert "fault:     hard_over:2@1.5 (scripted)" in text and "decision hard_over at 1.520 s, 20 ms after the onset, size 1.9 (refined 2)" in text
    assert "fault effect settled 0.250 s after the onset" in text and "strict fault settling 0.900 s" in text and "lost control no" in text


@pytest.mark.parametrize(
    ("faults", "detections", "needle"),
    [
        ((("hard_over", 2.0, ONSET_S),), (), "NOT DETECTED"),
        ((("hard_over", 2.0, ONSET_S),), (("stuck", 1.6),), "WRONG CLASS: expected hard_over"),
        ((("hard_over", 2.0, ONSET_S),), (("hard_over", 1.0),), "early (false) detection: hard_over at 1.000 s"),  # before the onset: not the fault's
        ((), (("hard_over", 1.6),), "none went through the vehicle"),  # nothing injected is no success
        ((("hard_over", 2.0, 1.0), ("stuck", None, 2.0)), (("hard_over", 1.2),), "stuck:hold@2 (scripted)\n  NOT DETECTED"),  # the second one missed
    ],
)
def test_report_fails_when_a_fault_the_vehicle_went_through_was_missed(faults, detections, needle):
    ok, text = _report(_vehicle_summary(faults), _daemon_summary(*detections))
    assert not ok and needle in text, text


def test_report_without_vehicle_metrics_cannot_judge_the_compensation():
    verdict, text = _report(_vehicle_summary(metrics=False), _daemon_summary(("hard_over", 1.52)))
    assert not verdict and "metrics:   n/a (the vehicle recorded no trace)" in text
    assert verdict.failures == ("compensation not judged: the vehicle recorded no trace",)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"steady_state_error_deg": 2.0}, "not compensated: steady-state error 2.000 deg (below 0.3 deg)"),
        ({"lost_control_t_s": 2.1}, "control lost at 2.100 s"),
        ({"steps_on_correction": 500}, "flew 20.0 % of the steps on the companion (at least 90 %)"),
    ],
)
def test_a_detected_fault_is_no_pass_when_the_vehicle_flew_worse(change, needle):
    """Detection alone is no success: a vehicle left off after the fault, out of control, or
    mostly on its own measurement fails the demo, whatever the daemon said."""
    vehicle = _vehicle_summary()
    key = "stats" if "steps_on_correction" in change else "metrics"
    vehicle[key] = {**vehicle[key], **change}
    verdict, _ = _report(vehicle, _daemon_summary(("hard_over", 1.52)))
    assert not verdict and verdict.failures == (needle,) and verdict.line.startswith("FAILED (exit 1): ")


def _imu_fault_run(detected_imu, failovers, moves):
    vehicle = _vehicle_summary()
    vehicle["faults"] = [{"kind": "hard_over", "size": 3.0, "unit": "deg/s", "t_s": ONSET_S, "sensor": "gyro_y", "imu": 0, "source": "scripted", "cleared_t_s": None}]
    vehicle["imu_events"] = [{"t_s": 2.04, "kind": "failover", "sensor": s, "imu": 0, "reason": "TIMEOUT", "selected": 1} for s in moves]
    daemon = _daemon_summary()
    daemon["detections"] = [{"t_s": ONSET_S + 0.25, "kind": "hard_over", "size_est": 2.98, "size_final": 2.98, "sensor": "gyro_y", "imu": detected_imu}]
    daemon["stats"]["imu_failovers"] = failovers
    out = io.StringIO()
    return demo.report(vehicle, daemon, out, failover=True), out.getvalue()


def test_with_the_failover_an_imu_fault_passes_only_when_the_vehicle_left_that_imu():
    confirmed = [{"imu": 0, "parameter": "CAL_GYRO0_PRIO", "t_s": ONSET_S + 0.25, "tries": 1, "outcome": "confirmed", "answered_value": 0}]
    verdict, text = _imu_fault_run(0, confirmed, ("gyro", "accel"))
    assert verdict, text
    assert "of imu0 gyro_y" in text and "for imu1 at 2.040 s (TIMEOUT)" in text
    failures = lambda *a: _imu_fault_run(*a)[0].failures  # noqa: E731
    assert failures(0, [], ()) == ("imu0 not disabled",)
    assert failures(0, [{**confirmed[0], "outcome": "unanswered", "tries": 3}], ()) == ("imu0 failover unanswered",)
    assert failures(0, confirmed, ()) == ("the vehicle did not leave imu0",)
    assert failures(1, confirmed, ("gyro",)) == (f"hard_over at {ONSET_S:g} s read as hard_over of imu1 gyro_y",)  # the wrong IMU
    assert failures(None, [], ()) == ()  # two IMUs cannot name a bias's: no failover asked, none judged


def test_a_false_detection_before_the_fault_fails_the_demo():
    verdict, _ = _report(_vehicle_summary(), _daemon_summary(("slow_varying", 0.7), ("hard_over", 1.52)))
    assert not verdict and verdict.failures == ("1 false detection before the fault",)


class _FakeChild:
    lines: list[str] = []

    def wait(self, timeout_s):
        return 0

    def stop(self, *args):
        return 0

    def close(self):
        pass


def _fake_start_pair(vehicle_doc):
    """start_pair without processes: the children 'wrote' the given summaries into the workdir."""

    def start_pair(workdir, **kwargs):
        paths = types.SimpleNamespace(vehicle=workdir / "vehicle_summary.json", daemon=workdir / "summary.json")
        if vehicle_doc is not None:
            write_json_atomic(paths.vehicle, vehicle_doc)
        write_json_atomic(paths.daemon, _daemon_summary(("hard_over", 1.52)))
        return ProcessPair(_FakeChild(), _FakeChild(), workdir, paths.daemon, paths.vehicle, workdir / "trace.npz")

    return start_pair


def _demo_argv(tmp_path):
    return ["demo", "--quiet", "--duration", str(DEMO_DURATION_S), "--fault", f"hard_over:2@{ONSET_S:g}", "--workdir", str(tmp_path)]


def test_demo_judges_from_the_summary_files(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(demo, "start_pair", _fake_start_pair(_vehicle_summary()))
    assert cli.main(_demo_argv(tmp_path)) == 0
    assert "result:    every fault detected, identified and compensated" in capsys.readouterr().out


def test_demo_without_a_vehicle_summary_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(demo, "start_pair", _fake_start_pair(None))
    assert cli.main(_demo_argv(tmp_path)) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the vehicle wrote no summary" in err


def test_demo_lockstep_detects_the_fault_and_reports(capsys, tmp_path):
    argv = [
        "demo", "--lockstep", "--quiet", "--duration", str(DEMO_DURATION_S), "--fault", f"hard_over:2@{ONSET_S:g}", "--workdir", str(tmp_path),
        "--gcs-port", str(free_udp_port()), "--gcs-local-port", "0", "--onboard-port", str(free_udp_port()), "--onboard-local-port", "0",
    ]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert re.search(r"decision hard_over at 1\.5\d\d s, \d+ ms after the onset, size", out), out
    assert "lockstep timeouts 0" in out and "result:    every fault detected, identified and compensated" in out
    vehicle = json.loads((tmp_path / "vehicle_summary.json").read_text(encoding="utf-8"))
    assert vehicle["stats"]["steps"] == STEPS and vehicle["metrics"]["fault_effect_settling_s"] is not None
    assert f"fault effect settled {vehicle['metrics']['fault_effect_settling_s']:.3f} s" in out  # the vehicle's figure, as reported
    assert (tmp_path / "trace.npz").exists() and (tmp_path / "summary.json").exists() and (tmp_path / "companion.tlog").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["sitl", "--gcs-port", "0"], "argument --gcs-port"),
        (["sitl", "--summary-json", "/nonexistent-aftc-folder/summary.json", "--duration", "0.01"], "argument --summary-json: no such directory"),
        (["demo", "--fault", "bogus:1@1"], "argument --fault"),
        (["demo", "--fault", "hard_over:2@20", "--duration", "10"], "argument --fault"),
        (["run", "--log-format", "xml"], "log_format"),
        # refused before any work, by the subcommand's name (each once ran to its end first)
        (["simulate", "--fault", "hard_over:2@10", "--duration", "3"], "aftc simulate: error: argument --fault: every fault must start before --duration (3 s)"),
        (["sitl", "--fault", "hard_over:2@5", "--duration", "1"], "aftc sitl: error: argument --fault: every fault must start before"),
        (["simulate", "--json", "/nonexistent-aftc-folder/x.json"], "aftc simulate: error: argument --json: no such directory"),
        (["simulate", "--trace", "/nonexistent-aftc-folder/x.npz"], "aftc simulate: error: argument --trace: no such directory"),
        (["evaluate", "--json", "/nonexistent-aftc-folder/e.json"], "aftc evaluate: error: argument --json: no such directory"),
        (["bench", "cli", "--json", "/nonexistent-aftc-folder/b.json"], "aftc bench: error: argument --json: no such directory"),
        (["run", "--send-correction", "maybe"], "aftc run: error: unrecognized arguments: maybe"),
        (["train"], "aftc train: error: the following arguments are required: --out"),
        (["train", "--out", "models"], "aftc train: error: argument --out: models holds the shipped models; add --overwrite-shipped"),
    ],
)
def test_subcommands_refuse_bad_arguments_in_one_line(argv, needle, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and needle in err and err.count("\n") == 1, err
