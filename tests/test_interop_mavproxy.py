"""Interoperation with MAVProxy as a non-interactive ground station and router."""

from __future__ import annotations

import subprocess
import sys

import pytest

from aftc_companion.io.mavlink_codec import mavlink

from tests.mavlink_peers import LOCALHOST, PROCESS_EXIT_TIMEOUT_S, OutputLines, SitlProcess, UdpPeer, command_long, free_udp_port

pytest.importorskip("MAVProxy")

LINE_TIMEOUT_S = 15.0  # MAVProxy loads some twenty modules before it connects


class _Lines(OutputLines):
    """MAVProxy's output; a line that does not come in time fails the test."""

    def wait_for(self, text: str, timeout_s: float = LINE_TIMEOUT_S) -> str:
        line = super().wait_for(text, timeout_s)
        assert line is not None, f"{text!r} not printed within {timeout_s} s; got {self.texts()}"
        return line

    def join(self) -> None:
        self._thread.join(PROCESS_EXIT_TIMEOUT_S)



def _stop(proc: subprocess.Popen) -> None:
    """Terminate, then kill if it does not exit in time; always reaped."""
    proc.terminate()
    try:
        proc.wait(PROCESS_EXIT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()

def test_mavproxy_routes_and_prints_the_fault_announcement(tmp_path):
    gcs_port = free_udp_port()
    peer = UdpPeer(255, 190)  # a second ground station behind MAVProxy's --out
    vehicle = SitlProcess(
        tmp_path, "--duration", 60, "--gcs-port", gcs_port, "--gcs-local-port", 0, "--onboard-port", free_udp_port(), "--onboard-local-port", 0, "--log-level", "warning",
    )
    mavproxy = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:{LOCALHOST}:{gcs_port}", f"--out=udpout:{LOCALHOST}:{peer.port}", "--non-interactive", f"--state-basedir={tmp_path}"],
        cwd=tmp_path,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = _Lines(mavproxy.stdout)
    try:
        lines.wait_for("Detected vehicle 1:1")
        lines.wait_for("Mode STABILIZED")  # PX4 custom mode decoded from our HEARTBEAT
        hb = peer.wait_type("HEARTBEAT", LINE_TIMEOUT_S)
        assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.autopilot) == (1, 1, mavlink.MAV_AUTOPILOT_PX4)
        peer.send(command_long(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SENSOR_VIO, mavlink.FAILURE_TYPE_SLOW, 0, 0.9))
        assert peer.wait_type("COMMAND_ACK", command=mavlink.MAV_CMD_INJECT_FAILURE).result == mavlink.MAV_RESULT_ACCEPTED
        assert "ACCEPTED" in lines.wait_for("Got COMMAND_ACK: INJECT_FAILURE")
        assert lines.wait_for("Pitch fault: slow_varying x0.9 @").startswith("AP: ")
    finally:
        _stop(mavproxy)
        lines.join()
        vehicle.close()
        peer.close()


def test_mavproxy_prints_the_daemon_fault_statustext(tmp_path):
    """MAVProxy on the vehicle's GCS link prints the daemon's (component 191) STATUSTEXT.

    By default MAVProxy locks onto the autopilot's component and prints only its
    texts; ``--target-system 1 --target-component 0`` (or ``set target_component 0``)
    makes it process every component of system 1, the companion's included.
    """
    from tests.mavlink_peers import DaemonProcess

    gcs_port, onboard_port = free_udp_port(), free_udp_port()
    peer = UdpPeer(255, 190)
    vehicle = SitlProcess(
        tmp_path, "--lockstep", "--lockstep-timeout-ms", 5000, "--duration", 600, "--gcs-port", gcs_port, "--gcs-local-port", 0,
        "--onboard-port", onboard_port, "--onboard-local-port", 0, "--log-level", "warning",
    )
    daemon = DaemonProcess(tmp_path, "--connection", f"udpin://{LOCALHOST}:{onboard_port}", "--log-level", "warning")
    mavproxy = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:{LOCALHOST}:{gcs_port}", f"--out=udpout:{LOCALHOST}:{peer.port}", "--non-interactive", f"--state-basedir={tmp_path}",
         "--target-system", "1", "--target-component", "0"],
        cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    lines = _Lines(mavproxy.stdout)
    try:
        lines.wait_for("Detected vehicle 1:1")
        # once a second of lockstep flight has passed (the daemon loaded and answering), inject the hard-over
        peer.wait_for(lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms > 1000, 60.0)
        peer.send(command_long(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SENSOR_VIO, mavlink.FAILURE_TYPE_WRONG, 0, 2.0))
        text = peer.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191, 20.0)
        assert text.text.startswith("AFTC: hard_over") and text.severity == mavlink.MAV_SEVERITY_ERROR
        assert "AFTC: hard_over" in lines.wait_for("AFTC: hard_over")
    finally:
        _stop(mavproxy)
        lines.join()
        vehicle.close()
        daemon.close()
        peer.close()
