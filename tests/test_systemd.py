"""The daemon under systemd's notification protocol, as a process: READY=1 once it serves,
WATCHDOG=1 from its event loop, STOPPING=1 on SIGTERM (docs/aftc-companion.service)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

from aftc_companion.io.systemd import Notifier

from tests.mavlink_peers import free_udp_port


def _listen(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.5)
    return sock, path


def _messages(sock, until_s: float, stop=lambda got: False) -> list[str]:
    got: list[str] = []
    end = time.monotonic() + until_s
    while time.monotonic() < end and not stop(got):
        try:
            got.append(sock.recv(4096).decode())
        except TimeoutError:
            continue
    return got


def test_the_notifier_does_nothing_outside_systemd_and_reads_its_environment(tmp_path):
    assert not Notifier({}).enabled and Notifier({}).ready() is False
    sock, path = _listen(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_s == 2.0 and n.ready("up") and n.watchdog()
    assert _messages(sock, 2.0, lambda got: len(got) == 2) == ["READY=1\nSTATUS=up", "WATCHDOG=1"]
    assert Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}).watchdog_s is None  # another process's
    n.close()
    sock.close()


def test_the_daemon_says_ready_feeds_the_watchdog_and_says_stopping(tmp_path):
    sock, path = _listen(tmp_path)
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "300000"}
    proc = subprocess.Popen([sys.executable, "-m", "aftc_companion.apps.daemon", "--connection", f"udpin://127.0.0.1:{free_udp_port()}", "--log-level", "warning"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        got = _messages(sock, 60.0, lambda got: sum(m == "WATCHDOG=1" for m in got) >= 3)
        assert got[0].startswith("READY=1\nSTATUS=serving udpin://127.0.0.1:") and got.count("WATCHDOG=1") >= 3
        proc.send_signal(signal.SIGTERM)
        assert "STOPPING=1" in _messages(sock, 10.0, lambda got: "STOPPING=1" in got)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        sock.close()
