"""Test-side MAVLink peers on plain UDP sockets, and the SITL vehicle as a child process.

Everything binds and sends to 127.0.0.1 only. Waiting is always on a socket
or a process with a deadline, never a sleep.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from aftc_companion.io.link import RECEIVE_BUFFER_BYTES, udp_kernel_drops

LOCALHOST = "127.0.0.1"
REPO_ROOT = Path(__file__).resolve().parent.parent
PROCESS_EXIT_TIMEOUT_S = 10.0


class OutputLines:
    """A child's output lines, read on a thread, each with its wall-clock arrival time."""

    def __init__(self, stream) -> None:
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            with self._cond:
                self.lines.append((time.time(), line.rstrip("\n")))
                self._cond.notify_all()
        stream.close()

    def wait_for(self, text: str, timeout_s: float) -> str | None:
        """The first line containing ``text`` once it has been read; None after ``timeout_s``."""
        def found() -> str | None:
            return next((l for _, l in self.lines if text in l), None)

        with self._cond:
            self._cond.wait_for(lambda: found() is not None, timeout_s)
            return found()

    def texts(self) -> list[str]:
        return [l for _, l in self.lines]

    def join(self, timeout_s: float = PROCESS_EXIT_TIMEOUT_S) -> None:
        self._thread.join(timeout_s)


#: The share of one core the real-time process tests give the daemon, where the kernel offers a
#: CPU quota (aftc_companion.io.cpu_quota): a companion computer twice as slow as this machine.
#: A test asserting on steps, latencies or counters that passes so has the daemon's margin built
#: in: on a day twice as slow it meets the same conditions unthrottled (docs/evaluation.md).
REALTIME_DAEMON_SHARE = 0.5


def realtime_daemon_quota() -> float | None:
    """:data:`REALTIME_DAEMON_SHARE` where a quota can be set here, else None (unthrottled)."""
    from aftc_companion.io.cpu_quota import quota_unavailable_reason

    return REALTIME_DAEMON_SHARE if quota_unavailable_reason() is None else None


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (for peers that bind it themselves)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCALHOST, 0))
        return s.getsockname()[1]


class UdpPeer:
    """A blocking MAVLink peer with ``udpin`` manners: it binds, and replies to the last speaker.

    Every message received is kept in ``log`` (in arrival order) together with
    its raw frame, so tests can count and compare after the fact.
    """

    def __init__(self, system_id: int = 255, component_id: int = 190, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # as the daemon's link: a test process descheduled for a few tens of ms beside a vehicle
        # and a daemon in lockstep on two cores must not lose datagrams (the default 208 KiB
        # held ~50 ms of the forwarded streams; see kernel_drops)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        except OSError:
            pass
        self.sock.bind((LOCALHOST, port))
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, system_id, component_id)
        self.rx = mavlink.MAVLink(None, 0, 0)
        self.rx.robust_parsing = True
        self.remote: tuple[str, int] | None = None
        self.log: list[mavlink.MAVLink_message] = []
        self._unread: list[mavlink.MAVLink_message] = []

    def fileno(self) -> int:
        return self.sock.fileno()

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped for this peer's socket, its receive buffer full (Linux)."""
        return udp_kernel_drops(os.fstat(self.sock.fileno()).st_ino)

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, *msgs: mavlink.MAVLink_message) -> bytes:
        """Send ``msgs`` in one datagram to the last speaker; returns the bytes sent."""
        data = b"".join(self.pack(m) for m in msgs)
        self.send_raw(data)
        return data

    def send_raw(self, data: bytes) -> None:
        assert self.remote is not None, "nobody has spoken to this peer yet"
        self.sock.sendto(data, self.remote)

    def read_ready(self) -> list[mavlink.MAVLink_message]:
        """Parse one datagram that select() reported readable."""
        data, addr = self.sock.recvfrom(65535)
        self.remote = addr
        msgs = [m for m in (self.rx.parse_buffer(data) or []) if not isinstance(m, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown))]
        self.log.extend(msgs)
        self._unread.extend(msgs)
        return msgs

    def wait_for(self, pred: Callable[[mavlink.MAVLink_message], bool], timeout_s: float = 5.0) -> mavlink.MAVLink_message:
        """The next message not yet waited for that matches ``pred``; AssertionError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._unread:
                m = self._unread.pop(0)
                if pred(m):
                    return m
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no matching message within {timeout_s} s on port {self.port}")
            if select.select([self.sock], [], [], left)[0]:
                self.read_ready()

    def wait_type(self, type_name: str, timeout_s: float = 5.0, **fields) -> mavlink.MAVLink_message:
        """The first new message of ``type_name`` whose fields equal ``fields``."""
        return self.wait_for(lambda m: m.get_type() == type_name and all(getattr(m, k) == v for k, v in fields.items()), timeout_s)

    def close(self) -> None:
        self.sock.close()


def drain_while_flying(vehicle: "SitlProcess", gcs: UdpPeer, timeout_s: float) -> None:
    """Read the ground station's link until the vehicle process has ended and the link is
    empty; AssertionError when the flight takes longer than ``timeout_s``."""
    import select
    import time

    deadline = time.monotonic() + timeout_s
    while vehicle.proc.poll() is None or select.select([gcs], [], [], 0)[0]:
        left = deadline - time.monotonic()
        assert left > 0, "the flight did not finish in time"
        if select.select([gcs], [], [], min(left, 0.5))[0]:
            gcs.read_ready()


def command_long(command: int, *params: float, target=(1, 1)) -> mavlink.MAVLink_command_long_message:
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target[0], target[1], command, 0, *p)


class SitlProcess:
    """``python -m sitl_shim.mavlink ARGS`` as a child; always reaped by :meth:`stop`."""

    module = "sitl_shim.mavlink"
    name = "sitl"

    def __init__(self, workdir: Path, *args: object) -> None:
        self.stdout_path = workdir / f"{self.name}.stdout"
        self.stderr_path = workdir / f"{self.name}.stderr"
        self._out = open(self.stdout_path, "w", encoding="utf-8")
        self._err = open(self.stderr_path, "w", encoding="utf-8")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", self.module, *map(str, args)],
            cwd=REPO_ROOT,
            stdin=subprocess.DEVNULL,
            stdout=self._out,
            stderr=self._err,
            env=env,
        )
        self.returncode: int | None = None

    def wait(self, timeout_s: float = PROCESS_EXIT_TIMEOUT_S) -> int:
        """Wait for the process to end by itself; kill it if it does not."""
        try:
            self.returncode = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise
        return self.returncode

    def stop(self, sig: int = signal.SIGTERM) -> int:
        """Signal the process, wait for it (kill after a timeout), close the files."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.returncode = self.proc.wait(timeout=PROCESS_EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.returncode = self.proc.wait()
        return self.returncode

    def close(self) -> None:
        if self.proc.poll() is None:
            self.stop(signal.SIGKILL)
        self.proc.wait()
        self._out.close()
        self._err.close()

    @property
    def stdout(self) -> str:
        return self.stdout_path.read_text(encoding="utf-8")

    @property
    def stderr(self) -> str:
        return self.stderr_path.read_text(encoding="utf-8")


class DaemonProcess(SitlProcess):
    """``python -m aftc_companion.apps.daemon ARGS`` as a child (reaped the same way)."""

    module = "aftc_companion.apps.daemon"
    name = "daemon"
