"""The vehicle and the daemon as processes over UDP loopback, attacked by a third party on the
link while a fault is compensated: the vehicle must fly as well as without the attacks.

The attacker listens on the vehicle's GCS link for the newest sample time (as anyone on a
ground link can) and sends, to the daemon, forged sample sets from the autopilot's ids 100 s
ahead, and to the vehicle, forged ODOMETRY from the companion's ids 30 deg off and stamped
2^62, then a burst of random datagrams to the daemon. docs/robustness.md records a longer run.
The daemon runs under half a core's CPU quota where the kernel offers one
(``tests.mavlink_peers.realtime_daemon_quota``): its margin is part of what is tested.
"""

from __future__ import annotations

import math
import random
import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink

from aftc_companion.core.samples import ImuSample
from aftc_companion.io import mavlink_codec as codec
from aftc_companion.io.processes import LOCALHOST, read_summary, start_pair

from tests.mavlink_peers import free_udp_port, realtime_daemon_quota

FLIGHT_S = 8.0
FAULT = "hard_over:2@5"


class _Attacker:
    def __init__(self, gcs_port: int) -> None:
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind((LOCALHOST, gcs_port))
        self.gcs.settimeout(0.1)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.autopilot = mavlink.MAVLink(None, 1, 1)
        self.companion = mavlink.MAVLink(None, 1, 191)
        self.t_us = 0
        self.pitch = 0.0
        self._stop = False
        self._thread = threading.Thread(target=self._sniff, daemon=True)
        self._thread.start()

    def _sniff(self) -> None:
        rx = mavlink.MAVLink(None, 0, 0)
        while not self._stop:
            try:
                data = self.gcs.recv(65536)
            except OSError:
                continue
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "HIGHRES_IMU":
                    self.t_us = m.time_usec
                elif m.get_type() == "ATTITUDE":
                    self.pitch = m.pitch

    def forged_samples(self, t_s: float) -> bytes:
        s = ImuSample(t_s, 0.17, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81, 0.17, 0.0)
        return b"".join(m.pack(self.autopilot) for m in codec.sample_messages(s, 0.0))

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        self.gcs.close()
        self.tx.close()


def _end(pair, attacker: _Attacker, timeout_s: float) -> tuple[dict, dict]:
    """Wait for the flight's end, reap both processes, and read their summaries."""
    try:
        assert pair.vehicle.wait(timeout_s) == 0
        assert pair.daemon.stop() == 0
    finally:
        pair.close()
        attacker.close()
    return read_summary(pair.vehicle_summary_path, "vehicle"), read_summary(pair.daemon_summary_path, "companion")


def test_attacks_on_the_link_leave_the_flight_as_it_was(tmp_path):
    ports = {k: free_udp_port() for k in ("onboard", "onboard_local", "gcs")}
    attacker = _Attacker(ports["gcs"])
    pair = start_pair(
        tmp_path, vehicle_args=["--duration", f"{FLIGHT_S:g}", "--fault", FAULT, "--log-level", "warning"],
        onboard_port=ports["onboard"], onboard_local_port=ports["onboard_local"],
        gcs_port=ports["gcs"], gcs_local_port=0, daemon_cpu_quota=realtime_daemon_quota(),
    )
    daemon, vehicle = (LOCALHOST, ports["onboard"]), (LOCALHOST, ports["onboard_local"])
    sent = {"ahead": 0, "odometry_30": 0, "odometry_2_62": 0, "random": 0}
    try:
        t0 = time.monotonic()
        while attacker.t_us == 0 and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        assert attacker.t_us > 0, "no sample seen on the GCS link"
        time.sleep(1.0)
        for k in range(10):  # one forged sample set 100 s ahead every 50 ms
            attacker.tx.sendto(attacker.forged_samples(attacker.t_us * 1e-6 + 100.0 + 0.8 * k), daemon)
            sent["ahead"] += 1
            time.sleep(0.05)
        t1 = time.monotonic()
        while time.monotonic() - t1 < 0.5:  # forged corrections for the newest sample, 30 deg off
            attacker.tx.sendto(codec.correction_message(int(attacker.t_us), attacker.pitch + math.radians(30)).pack(attacker.companion), vehicle)
            sent["odometry_30"] += 1
            time.sleep(0.001)
        for _ in range(5):
            attacker.tx.sendto(codec.correction_message(2**62, 0.0).pack(attacker.companion), vehicle)
            sent["odometry_2_62"] += 1
        rnd = random.Random(7)
        for _ in range(2000):
            attacker.tx.sendto(rnd.randbytes(rnd.randint(1, 280)), daemon)
            sent["random"] += 1
    except BaseException:
        pair.close()
        attacker.close()
        raise
    v, d = _end(pair, attacker, FLIGHT_S * 3 + 30)
    vs, ds, m = v["stats"], d["stats"], v["metrics"]
    # the flight: the fault detected once, compensated, nothing forged flown
    assert [x["kind"] for x in d["detections"]] == ["hard_over"]
    assert m["steady_state_error_deg"] < 0.3 and m["lost_control_t_s"] is None and m["max_abs_error_deg"] < 1.5
    assert vs["steps_on_correction"] >= 0.9 * vs["steps"]
    # every attack was seen and counted
    assert ds["off_timeline_samples"] >= sent["ahead"] and ds["restarts"] == ds["time_jumps"] == 0
    assert vs["corrections_implausible"] >= 0.5 * sent["odometry_30"] and vs["corrections_unknown"] >= sent["odometry_2_62"]
    assert ds["bad_frames"] > 0 and ds["handler_errors"] == 0


def test_with_signing_forged_frames_within_the_bound_are_refused_unread(tmp_path):
    """The bound leaves a forger a correction within 15 deg of the measurement; with MAVLink 2
    signing on the onboard link the vehicle refuses it unread (unsigned), and the daemon refuses
    forged samples the same way."""
    key = tmp_path / "signing.key"
    key.write_bytes(bytes(range(32)))
    ports = {k: free_udp_port() for k in ("onboard", "onboard_local", "gcs")}
    attacker = _Attacker(ports["gcs"])
    pair = start_pair(
        tmp_path, vehicle_args=["--duration", "6", "--fault", FAULT, "--log-level", "warning", "--signing-key-file", str(key)],
        daemon_args=["--signing-key-file", str(key)], onboard_port=ports["onboard"], onboard_local_port=ports["onboard_local"],
        gcs_port=ports["gcs"], gcs_local_port=0, daemon_cpu_quota=realtime_daemon_quota(),
    )
    forged = 0
    try:
        t0 = time.monotonic()
        while attacker.t_us == 0 and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        time.sleep(1.0)
        while time.monotonic() - t0 < 2.5:  # 5 deg off: within the bound, flown without signing
            attacker.tx.sendto(codec.correction_message(int(attacker.t_us), attacker.pitch + math.radians(5)).pack(attacker.companion), (LOCALHOST, ports["onboard_local"]))
            attacker.tx.sendto(attacker.forged_samples(attacker.t_us * 1e-6 + 100.0), (LOCALHOST, ports["onboard"]))
            forged += 1
            time.sleep(0.002)
    except BaseException:
        pair.close()
        attacker.close()
        raise
    v, d = _end(pair, attacker, 60)
    vs, ds = v["stats"], d["stats"]
    assert vs["unsigned_refused"] >= forged and vs["corrections_implausible"] == vs["corrections_unknown"] == 0
    assert ds["unsigned_refused"] >= 4 * forged and ds["off_timeline_samples"] == 0  # four messages a set, none read
    assert vs["signed_ok"] > 1000 and ds["signed_ok"] > 4000
    assert [x["kind"] for x in d["detections"]] == ["hard_over"] and v["metrics"]["steady_state_error_deg"] < 0.3
