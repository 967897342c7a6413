"""``aftc monitor``: the daemon's texts read back, the fleet's events, the dashboard, and the
real thing: in tmux against ``aftc demo`` through MAVProxy as the fan-out, beside ``--json``.

Two process scenarios of ``aftc demo`` (about 20 s each): the dashboard in a tmux pane on the
demo's GCS port, a second simulated vehicle (system 2, no companion) sending there too; and
MAVProxy on the GCS port, printing and fanning out to ``aftc monitor --json``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

from aftc_companion.apps.daemon.reports import detection_text
from aftc_companion.apps.monitor import Fleet, parse_report, render
from aftc_companion.core.diagnosis import Detection
from aftc_companion.core.fault_kind import FaultKind

from tests.mavlink_peers import LOCALHOST, PROCESS_EXIT_TIMEOUT_S, REPO_ROOT, OutputLines, SitlProcess, free_udp_port, realtime_daemon_quota

T0 = 1_800_000_000.0  # wall clock of the synthetic streams (s since the epoch)
COMPANION = 191


# --- the daemon's texts --------------------------------------------------------------------

@pytest.mark.parametrize(
    ("det", "event", "kind", "size", "unit"),
    [
        (Detection(4.0, FaultKind.HARD_OVER, 1.7234), "detection", FaultKind.HARD_OVER, 1.72, "deg"),
        (Detection(4.0, FaultKind.HARD_OVER, -2.5), "detection", FaultKind.HARD_OVER, -2.5, "deg"),
        (Detection(12.345, FaultKind.SLOW_VARYING, 0.9391), "detection", FaultKind.SLOW_VARYING, 0.939, "gain"),
        (Detection(4.0, FaultKind.STUCK, 10.03), "detection", FaultKind.STUCK, 10.03, "deg"),
        (Detection(4.0, FaultKind.OUTLIER, None), "detection", FaultKind.OUTLIER, None, None),
        (Detection(4.0, FaultKind.NORMAL, None), "recovery", FaultKind.NORMAL, None, None),
        (Detection(4.0, FaultKind.NORMAL, None, withdrawn=FaultKind.SLOW_VARYING), "withdrawal", FaultKind.SLOW_VARYING, None, None),
        (Detection(4.0, FaultKind.UNKNOWN, None), "anomaly", FaultKind.UNKNOWN, None, None),
    ],
)
def test_the_daemons_detection_texts_read_back(det, event, kind, size, unit):
    r = parse_report(detection_text(det))
    assert (r.event, r.kind, r.size, r.unit, r.t_s) == (event, kind, size, unit, det.t_s)


@pytest.mark.parametrize(
    ("det", "size", "unit"),
    [
        (Detection(12.007, FaultKind.HARD_OVER, 3.1, sensor="gyro_y", imu=0), 3.1, "deg/s"),
        (Detection(5.28, FaultKind.HARD_OVER, -0.923, sensor="gyro_y"), -0.923, "deg/s"),
        (Detection(5.6, FaultKind.DRIFT, 0.318, sensor="accel_x", imu=2), 0.318, "m/s^2/s"),
        (Detection(6.2, FaultKind.SLOW_VARYING, 1.2008, sensor="gyro_x", imu=1), 1.2, "gain"),
        (Detection(5.044, FaultKind.STUCK, -0.4561, sensor="gyro_z", imu=1), -0.456, "deg/s"),
        (Detection(6.5, FaultKind.NOISE, 2.08, sensor="accel_z", imu=2), 2.08, "gain"),
    ],
)
def test_an_imu_channels_detection_reads_back_with_its_sensor_and_imu(det, size, unit):
    r = parse_report(detection_text(det))
    assert (r.event, r.kind, r.size, r.unit, r.t_s, r.sensor, r.imu) == ("detection", det.kind, size, unit, det.t_s, det.sensor, det.imu)


@pytest.mark.parametrize(
    ("text", "event", "fields"),
    [
        ("AFTC: now slow_varying x0.940 @1.820s", "reread", {"kind": FaultKind.SLOW_VARYING, "size": 0.94, "t_s": 1.82}),
        ("AFTC: restored hard_over 2.01 deg", "restored", {"kind": FaultKind.HARD_OVER, "size": 2.01, "unit": "deg"}),
        ("AFTC: restored slow_varying 0.94", "restored", {"kind": FaultKind.SLOW_VARYING, "size": 0.94, "unit": "gain"}),
        ("AFTC: 12 samples lost, deciding paused", "gap", {"size": 12.0}),
        ("AFTC: gap in the samples, diagnosis reset", "gap", {"detail": "diagnosis reset"}),
        ("AFTC: 40 datagrams dropped, behind", "drops", {"size": 40.0}),
        ("AFTC: autopilot restarted, diagnosis reset", "autopilot_restart", {}),
        ("AFTC: numerical failure, diagnosis restarted", "numerical_failure", {}),
        ("AFTC: nominal diagnosis at 1000 Hz", "diagnosis", {"detail": "nominal at 1000 Hz"}),
        ("AFTC: off diagnosis (stream at 20 Hz, below the 50 Hz the diagnosis needs)", "diagnosis", {"detail": "off (stream at 20 Hz, below the 50 Hz the diagnosis needs)"}),
    ],
)
def test_the_companions_other_texts_read_back(text, event, fields):
    r = parse_report(text)
    assert r is not None and r.event == event
    for k, v in fields.items():
        assert getattr(r, k) == v, k


def test_a_text_that_is_not_the_daemons_is_none():
    assert parse_report("Pitch fault: hard_over 2 deg @ 4.000 s") is None
    assert parse_report("AFTC: hard_over two deg @4s") is None


# --- the fleet's events --------------------------------------------------------------------

def _hb(state: int) -> dict:
    return {"type": 18, "autopilot": 8, "system_status": state}


def _text(text: str, severity: int = 3, mid: int = 0, seq: int = 0) -> str:
    return json.dumps({"severity": severity, "text": text, "id": mid, "chunk_seq": seq})


def _events(fleet: Fleet, *msgs) -> list[str]:
    out = []
    for t, comp, name, fields in msgs:
        out += [e.event for e in fleet.on_message(T0 + t, 1, comp, name, fields)]
    return out


def test_a_flight_seen_from_the_ground_gives_each_event_once():
    fleet = Fleet()
    got = _events(
        fleet,
        (0.0, 1, "ATTITUDE", None),
        (0.1, COMPANION, "HEARTBEAT", _hb(3)),  # STANDBY: warming up
        (1.1, COMPANION, "HEARTBEAT", _hb(4)),
        (4.0, COMPANION, "STATUSTEXT", _text("AFTC: hard_over 1.72 deg @4.000s")),
        (4.1, COMPANION, "HEARTBEAT", _hb(5)),
        (7.0, COMPANION, "STATUSTEXT", _text("AFTC: hard_over 2.01 deg @4.000s")),  # the repeat, refined: no new event
        (7.2, COMPANION, "STATUSTEXT", _text("AFTC: now slow_varying x0.940 @4.300s")),
        (10.2, COMPANION, "STATUSTEXT", _text("AFTC: now slow_varying x0.940 @4.300s")),  # its repeat: none
        (11.0, COMPANION, "STATUSTEXT", _text("AFTC: back to normal @11.000s", 5)),
        (11.1, 1, "STATUSTEXT", _text("Pitch fault: cleared", 5)),
    )
    assert got == ["vehicle", "companion", "companion_state", "detection", "companion_state", "reread", "recovery", "statustext"]
    det = next(e for e in fleet.events if e.event == "detection")
    assert det.to_json() == {"time": T0 + 4.0, "system": 1, "event": "detection", "component": COMPANION, "severity": "ERROR",
                             "text": "AFTC: hard_over 1.72 deg @4.000s", "kind": "hard_over", "size": 1.72, "unit": "deg", "t_s": 4.0}
    states = [(e.fields["was"], e.fields["state"]) for e in fleet.events if e.event == "companion_state"]
    assert states == [("STANDBY", "ACTIVE"), ("ACTIVE", "CRITICAL")]


def test_a_fault_heard_first_as_a_repeat_is_marked_late():
    fleet = Fleet()
    _events(fleet, (0.0, COMPANION, "HEARTBEAT", _hb(5)), (0.0, COMPANION, "NAMED_VALUE_INT", {"name": "aftc_kind", "time_boot_ms": 123_400, "value": 2}))
    (e,) = fleet.on_message(T0 + 1.0, 1, COMPANION, "STATUSTEXT", _text("AFTC: stuck 10.03 deg @120.500s", 2))
    assert (e.event, e.fields["kind"], e.fields["severity"], e.fields.get("late")) == ("detection", "stuck", "CRITICAL", True)
    (e,) = fleet.on_message(T0 + 1.1, 1, COMPANION, "STATUSTEXT", _text("AFTC: hard_over 1.00 deg @123.400s", 3))
    assert "late" not in e.fields  # said with its decision


def test_the_imu_votes_recovery_and_failover_texts_are_read_back():
    assert parse_report("AFTC: imu1 gyro_y back to normal @10.120s") == parse_report("AFTC: imu1 gyro_y back to normal @10.120s")
    r = parse_report("AFTC: imu? accel_z back to normal @10.120s")
    assert (r.event, r.kind, r.sensor, r.imu, r.t_s) == ("recovery", FaultKind.NORMAL, "accel_z", None, 10.12)
    r = parse_report("AFTC: imu0 disabled (CAL_GYRO0_PRIO 0)")
    assert (r.event, r.detail, r.imu) == ("failover", "CAL_GYRO0_PRIO", 0)
    r = parse_report("AFTC: imu2 not disabled (no answer)")
    assert (r.event, r.detail, r.imu) == ("failover_failed", "no answer", 2)
    fleet = Fleet()
    _events(fleet, (0.0, COMPANION, "HEARTBEAT", _hb(4)))
    (e,) = fleet.on_message(T0 + 1.0, 1, COMPANION, "STATUSTEXT", _text("AFTC: imu0 disabled (CAL_GYRO0_PRIO 0)", 4))
    assert e.to_json()["imu"] == 0 and e.describe() == "AFTC: imu0 disabled (CAL_GYRO0_PRIO 0) [WARNING]"


def test_the_imu_channels_at_fault_are_shown_from_their_named_value():
    from aftc_companion.apps.daemon.reports import imu_fault_bit, imu_fault_names
    from aftc_companion.apps.monitor import _fault_line

    mask = imu_fault_bit(0, 1) | imu_fault_bit(None, 5)
    assert imu_fault_names(mask) == ["imu0 gyro_y", "imu? accel_z"] and imu_fault_bit(2, 3) == 1 << 15
    fleet = Fleet()
    _events(fleet, (0.0, COMPANION, "HEARTBEAT", _hb(4)), (0.0, COMPANION, "NAMED_VALUE_INT", {"name": "aftc_kind", "time_boot_ms": 100, "value": 0}))
    v = fleet.vehicles[1]
    assert _fault_line(v) == "none (normal)" and v.imu_mask is None
    _events(fleet, (0.1, COMPANION, "NAMED_VALUE_INT", {"name": "aftc_imu", "time_boot_ms": 200, "value": mask}))
    assert _fault_line(v) == "none (normal); IMU: imu0 gyro_y, imu? accel_z"


def test_link_loss_companion_loss_and_restart_by_the_clock():
    fleet = Fleet(link_timeout_s=3.0)
    _events(fleet, (0.0, 1, "ATTITUDE", None), (0.0, COMPANION, "HEARTBEAT", _hb(4)))
    assert fleet.tick(T0 + 2.9) == []
    (lost,) = fleet.tick(T0 + 3.1)
    assert (lost.event, lost.fields["silent_s"]) == ("link_lost", 3.1)
    assert fleet.tick(T0 + 4.0) == []  # said once
    assert _events(fleet, (4.5, 1, "ATTITUDE", None)) == ["link_back"]
    # the autopilot streams on, the companion is silent: lost after five missed heartbeats
    for k in range(50, 62):
        fleet.on_message(T0 + k / 10, 1, 1, "ATTITUDE", None)
    assert [e.event for e in fleet.tick(T0 + 6.1)] == ["companion_lost"]
    # it comes back in STANDBY: a daemon started again (its warm-up)
    assert _events(fleet, (9.0, COMPANION, "HEARTBEAT", _hb(3))) == ["companion_restart"]
    assert fleet.events[-1].fields == {"silent_s": 9.0, "state": "STANDBY"}


def test_a_quick_companion_restart_is_seen_by_its_standby_after_missed_heartbeats():
    fleet = Fleet()
    got = _events(fleet, (0.0, COMPANION, "HEARTBEAT", _hb(4)), (1.0, COMPANION, "HEARTBEAT", _hb(5)), (4.0, COMPANION, "HEARTBEAT", _hb(3)), (5.0, COMPANION, "HEARTBEAT", _hb(4)))
    assert got == ["vehicle", "companion", "companion_state", "companion_restart", "companion_state"]
    # STANDBY on time (e.g. landed) is a state change, no restart
    assert _events(fleet, (6.0, COMPANION, "HEARTBEAT", _hb(3))) == ["companion_state"]


def test_a_ground_station_is_no_vehicle_and_a_restored_fault_is_one_event():
    fleet = Fleet()
    assert fleet.on_message(T0, 255, 190, "HEARTBEAT", {"type": 6, "autopilot": 8, "system_status": 4}) == []
    assert 255 not in fleet.vehicles
    restored = _text("AFTC: restored hard_over 2.01 deg")
    got = _events(fleet, (0.0, COMPANION, "HEARTBEAT", _hb(3)), (0.1, COMPANION, "STATUSTEXT", restored), (3.1, COMPANION, "STATUSTEXT", restored))
    assert got == ["vehicle", "companion", "restored"]  # its repeat 3 s later is none
    for k in range(60, 100):
        fleet.on_message(T0 + k / 10, 1, 1, "ATTITUDE", None)
    assert [e.event for e in fleet.tick(T0 + 9.9)] == ["companion_lost"]
    # restarted again, it restores again: news
    assert _events(fleet, (12.0, COMPANION, "HEARTBEAT", _hb(3)), (12.1, COMPANION, "STATUSTEXT", restored)) == ["companion_restart", "restored"]


def test_a_stalled_stream_while_the_others_flow_is_a_gap():
    fleet = Fleet()
    for k in range(200):  # 2 s: the autopilot at 100 Hz, the companion's corrections with it for 1 s
        fleet.on_message(T0 + k / 100, 1, 1, "ATTITUDE", None)
        if k < 100:
            fleet.on_message(T0 + k / 100, 1, COMPANION, "ODOMETRY", None)
        if k % 10 == 0:
            assert fleet.tick(T0 + k / 100) == []
    (gap,) = fleet.tick(T0 + 2.0)
    assert (gap.event, gap.fields["component"], gap.fields["message"], gap.fields["silent_s"]) == ("stream_gap", COMPANION, "ODOMETRY", 1.01)
    assert fleet.tick(T0 + 2.01) == []  # said once
    assert _events(fleet, (2.02, COMPANION, "ODOMETRY", None)) == ["stream_back"]
    # the whole link going silent is a link loss, not a gap per stream
    assert [e.event for e in fleet.tick(T0 + 5.1)] == ["link_lost"]


def test_chunked_statustext_is_assembled():
    fleet = Fleet()
    long = "AFTC: " + "x" * 60
    assert _events(fleet, (0.0, COMPANION, "STATUSTEXT", _text(long[:50], 4, mid=7, seq=0))) == ["vehicle"]
    assert _events(fleet, (0.0, COMPANION, "STATUSTEXT", _text(long[50:], 4, mid=7, seq=1))) == ["statustext"]
    assert fleet.events[-1].fields["text"] == long


def test_stream_rates_and_ages():
    fleet = Fleet()
    for k in range(101):
        fleet.on_message(T0 + k * 0.02, 1, 1, "ATTITUDE", None)  # 50 Hz for 2 s
    fleet.on_message(T0 + 0.5, 1, 1, "COMMAND_ACK", None)  # a one-off reply
    v = fleet.vehicles[1]
    rows = v.stream_rows(T0 + 2.5)
    assert [(comp, name) for comp, name, *_ in rows] == [(1, "ATTITUDE"), (1, "COMMAND_ACK")]
    (_, _, rate, age, stale), (_, _, _, ack_age, ack_stale) = rows
    assert rate == pytest.approx(101 / 2.5) and age == pytest.approx(0.5) and not stale
    assert ack_age == pytest.approx(2.0) and not ack_stale
    assert v.stream_rows(T0 + 4.1)[0][4] and not v.stream_rows(T0 + 4.1)[1][4]  # the stream stale past 2 s, the reply never


def test_the_dashboard_shows_each_vehicle_its_fault_and_the_log():
    from rich.console import Console

    fleet = Fleet()
    for k in range(30):  # 3 s of named values at 10 Hz, a 2 deg offset from 1.5 s on
        t_ms = 100 * k
        meas = 10.0 + (2.0 if k >= 15 else 0.0)
        for name, value in (("aftc_meas", meas), ("aftc_corr", 10.0), ("aftc_kind", 1 if k >= 15 else 0), ("aftc_size", 2.01 if k >= 15 else None), ("aftc_conf", 0.97)):
            kind = "NAMED_VALUE_INT" if name == "aftc_kind" else "NAMED_VALUE_FLOAT"
            fleet.on_message(T0 + k / 10, 1, COMPANION, kind, {"name": name, "time_boot_ms": t_ms, "value": value})
    fleet.on_message(T0 + 1.6, 1, COMPANION, "HEARTBEAT", _hb(5))
    fleet.on_message(T0 + 1.6, 1, COMPANION, "STATUSTEXT", _text("AFTC: hard_over 1.94 deg @1.500s"))
    fleet.on_message(T0 + 2.0, 2, 1, "HEARTBEAT", {"type": 2, "autopilot": 12, "system_status": 4})
    console = Console(record=True, width=180, height=48, color_system=None)
    console.print(render(fleet, T0 + 3.0, 180, 48))
    screen = console.export_text()
    assert "vehicle 1" in screen and "vehicle 2" in screen
    assert "hard_over 2.01 deg" in screen  # what it compensates now
    assert "AFTC: hard_over 1.94 deg @1.500s" in screen  # the detection in the log
    assert "CRITICAL" in screen and "measured" in screen and "corrected" in screen
    v = fleet.vehicles[1]
    assert len(v.pitch) == 30 and v.pitch[-1] == (2.9, 12.0, 10.0)


# --- the command line ----------------------------------------------------------------------

def _aftc(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "aftc_companion.apps.cli", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout_s)


def test_a_bad_url_is_a_one_line_usage_error():
    p = _aftc("monitor", "--connect", "14550")
    assert p.returncode == 2 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1 and "--connect" in p.stderr


def test_no_vehicle_within_the_timeout_is_a_one_line_error():
    port = free_udp_port()
    p = _aftc("monitor", "--json", "--connect", f"udpin://{LOCALHOST}:{port}", "--timeout", "0.5")
    assert p.returncode == 1 and p.stdout == ""
    assert p.stderr.strip() == f"aftc monitor: error: no vehicle heard on udpin://{LOCALHOST}:{port} within 0.5 s"


# --- the real thing: tmux, aftc demo, a second vehicle; MAVProxy and --json --------------------

FAULT_ONSET_S = 3.0
DEMO_DURATION_S = 8.0  # 5 s of flight after the fault: long enough for a repeat (3 s)
SCREEN_POLL_S = 0.05
SCENARIO_TIMEOUT_S = 120.0
MAX_SCREEN_LAG_S = 0.5
LINK_LOSS_WAIT_S = 8.0  # the link timeout (3 s) after the vehicle's last message, and slack
TMUX_SIZE = ("200", "60")
_DAEMON_DECISION = re.compile(r"^companion \| (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) \w+ aftc_companion\.daemon: detection: (AFTC: (\w+) (\d+\.\d+) deg @[\d.]+s)$")




def _popen(args: list[str], cwd) -> subprocess.Popen:
    return subprocess.Popen(args, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(PROCESS_EXIT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _local_epoch(stamp: str, ms: str) -> float:
    """A logging asctime (local time) as seconds since the epoch."""
    return time.mktime(time.strptime(stamp, "%Y-%m-%d %H:%M:%S")) + int(ms) / 1000


def _demo(aftc: list[str], gcs_port: int) -> subprocess.Popen:
    quota = realtime_daemon_quota()  # the companion as on a computer twice as slow, where the kernel can
    return _popen([*aftc, "demo", "--duration", f"{DEMO_DURATION_S:g}", "--fault", f"hard_over:2@{FAULT_ONSET_S:g}", "--gcs-port", str(gcs_port),
                   "--gcs-local-port", "0", "--onboard-port", str(free_udp_port()), "--onboard-local-port", "0",
                   *(["--cpu-quota", f"{quota:g}"] if quota is not None else [])], REPO_ROOT)


AFTC = [sys.executable, "-m", "aftc_companion.apps.cli"]


@pytest.fixture(scope="module")
def dashboard(tmp_path_factory):
    """The dashboard in a tmux pane, on the GCS port that ``aftc demo`` (system 1) and a second
    vehicle (system 2, no companion) send to; its screen read every 50 ms until the demo ends."""
    tmux_bin = shutil.which("tmux")
    if tmux_bin is None:
        pytest.skip("tmux is not installed")
    tmp = tmp_path_factory.mktemp("dashboard")
    port = free_udp_port()
    tmux = [tmux_bin, "-S", str(tmp / "tmux.sock")]  # a server of our own
    demo = second = lines = None
    screens: list[tuple[float, str]] = []
    try:
        subprocess.run([*tmux, "new-session", "-d", "-s", "mon", "-x", TMUX_SIZE[0], "-y", TMUX_SIZE[1], "bash --norc --noprofile"], check=True, cwd=REPO_ROOT, env=dict(os.environ, PS1="$ "))
        monitor_cmd = " ".join([*AFTC, "monitor", "--connect", f"udpin://{LOCALHOST}:{port}", "--timeout", "90"])
        subprocess.run([*tmux, "send-keys", "-t", "mon", f"cd {REPO_ROOT} && {monitor_cmd}", "Enter"], check=True)
        (tmp / "second").mkdir()
        second = SitlProcess(tmp / "second", "--system-id", 2, "--duration", 60, "--gcs-port", port, "--gcs-local-port", 0,
                             "--onboard-port", free_udp_port(), "--onboard-local-port", 0, "--log-level", "warning")
        demo = _demo(AFTC, port)
        lines = OutputLines(demo.stdout)
        deadline = time.monotonic() + SCENARIO_TIMEOUT_S
        last = None
        while demo.poll() is None and time.monotonic() < deadline:
            screen = subprocess.run([*tmux, "capture-pane", "-p", "-t", "mon"], capture_output=True, text=True, check=True).stdout
            if screen != last:
                screens.append((time.time(), screen))
                last = screen
            time.sleep(SCREEN_POLL_S)  # a screen poll, not a wait for an outcome: the deadline bounds it
        assert demo.poll() is not None, "aftc demo did not end in time"
        final = subprocess.run([*tmux, "capture-pane", "-p", "-t", "mon"], capture_output=True, text=True, check=True).stdout
        # Ctrl-C ends the dashboard and gives the shell back
        subprocess.run([*tmux, "send-keys", "-t", "mon", "C-c"], check=True)
        quit_deadline = time.monotonic() + PROCESS_EXIT_TIMEOUT_S
        command = "python"
        while time.monotonic() < quit_deadline:
            command = subprocess.run([*tmux, "display-message", "-p", "-t", "mon", "#{pane_current_command}"], capture_output=True, text=True, check=True).stdout.strip()
            if command == "bash":
                break
            time.sleep(SCREEN_POLL_S)
    finally:
        if demo is not None:
            _stop(demo)
        if lines is not None:
            lines.join()
        if second is not None:
            second.close()
        subprocess.run([*tmux, "kill-server"], capture_output=True)
    return {"screens": screens, "final": final, "after_ctrl_c": command, "demo": lines.lines}


@pytest.fixture(scope="module")
def fanout(tmp_path_factory):
    """MAVProxy on the GCS port of ``aftc demo``, printing, and fanning out to ``aftc monitor
    --json``."""
    pytest.importorskip("MAVProxy")
    tmp = tmp_path_factory.mktemp("fanout")
    gcs, js = free_udp_port(), free_udp_port()
    procs: dict[str, subprocess.Popen] = {}
    lines: dict[str, OutputLines] = {}
    try:
        procs["json"] = _popen([*AFTC, "monitor", "--json", "--connect", f"udpin://{LOCALHOST}:{js}", "--timeout", "90"], REPO_ROOT)
        procs["mavproxy"] = _popen([sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:{LOCALHOST}:{gcs}", f"--out=udpout:{LOCALHOST}:{js}",
                                    "--non-interactive", f"--state-basedir={tmp}", "--target-system", "1", "--target-component", "0"], tmp)
        procs["demo"] = _demo(AFTC, gcs)
        lines = {name: OutputLines(p.stdout) for name, p in procs.items()}
        procs["demo"].wait(SCENARIO_TIMEOUT_S)
        lines["json"].wait_for('"event": "link_lost"', LINK_LOSS_WAIT_S)  # the vehicle is gone: said within the link timeout (3 s)
        codes = {name: _stop(p, signal.SIGINT if name == "json" else signal.SIGTERM) for name, p in procs.items()}
    finally:
        for p in procs.values():
            _stop(p)
        for l in lines.values():
            l.join()
    return {"codes": codes, "lines": {k: l.lines for k, l in lines.items()}}


def _decision(demo_lines) -> tuple[float, str, str, str]:
    """The daemon's decision (from its own log line, echoed by aftc demo): wall time, text, class, size."""
    for _, line in demo_lines:
        m = _DAEMON_DECISION.match(line)
        if m:
            return _local_epoch(m[1], m[2]), m[3], m[4], m[5]
    raise AssertionError("the daemon logged no detection: " + "\n".join(l for _, l in demo_lines[-20:]))


def test_the_dashboard_shows_the_fault_within_half_a_second_of_the_decision(dashboard):
    ground = dashboard
    t_decision, text, kind, size = _decision(ground["demo"])
    assert kind == "hard_over"
    shown = [t for t, screen in ground["screens"] if re.search(rf"\b{kind} {re.escape(size)} deg\b", screen)]
    assert shown, "the fault never appeared on the screen:\n" + ground["final"]
    lag = shown[0] - t_decision
    assert -0.05 <= lag <= MAX_SCREEN_LAG_S, f"on screen {lag:.3f} s after the decision"
    assert text in ground["final"]  # the event log keeps it


def test_a_second_vehicle_has_its_own_panel(dashboard):
    final = dashboard["final"]
    assert "vehicle 1 (PX4 quadrotor)" in final and "vehicle 2 (PX4 quadrotor)" in final, final
    # system 1 has a companion, system 2 none
    panel2 = final[final.index("vehicle 2 (PX4 quadrotor)"):]
    assert "companion not heard" in panel2 and "vehicle 2 heard" in final


def test_ctrl_c_ends_the_dashboard(dashboard):
    assert dashboard["after_ctrl_c"] == "bash"


def _key(text: str) -> str:
    """A detection and its repeats (the standing fault said again, its size refined) are one
    event: keyed by class and decision time."""
    m = re.fullmatch(r"AFTC: (hard_over|stuck|slow_varying|outlier) \S+(?: deg)? @([\d.]+)s", text)
    return f"{m[1]}@{m[2]}" if m else text


def test_json_and_mavproxy_show_the_same_events(fanout):
    events = [json.loads(l) for _, l in fanout["lines"]["json"]]
    assert fanout["codes"]["json"] == 0
    ours = [e for e in events if e["system"] == 1 and "text" in e]
    theirs = [l.removeprefix("AP: ") for _, l in fanout["lines"]["mavproxy"] if l.startswith("AP: ")]
    assert {_key(e["text"]) for e in ours} == {_key(t) for t in theirs}, (ours, theirs)
    _, decision, kind, _ = _decision(fanout["lines"]["demo"])
    # the detection once (its repeats are not new events), even if MAVProxy lost the first frame
    # (it reads some 1300 datagrams a second, the companion's corrections forwarded among them):
    # a repeat follows 3 s later
    (det,) = [e for e in events if e["event"] == "detection"]
    assert (_key(det["text"]), det["kind"], det["severity"], det["system"]) == (_key(decision), kind, "ERROR", 1)
    assert {"diagnosis", "companion", "detection"} <= {e["event"] for e in events}, events
    assert [e["state"] for e in events if e["event"] == "companion_state"][-1] == "CRITICAL", events
    (lost,) = [e for e in events if e["event"] == "link_lost"]
    assert lost["system"] == 1 and 3.0 <= lost["silent_s"] < 3.5
