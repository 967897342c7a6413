"""systemd's notification protocol (``sd_notify(3)``) without libsystemd: READY, WATCHDOG,
STATUS and STOPPING as datagrams to ``$NOTIFY_SOCKET``.

Under a unit with ``Type=notify`` the service is started only once it says READY=1, and with
``WatchdogSec=`` it is restarted when it stops saying WATCHDOG=1 within that time
(``$WATCHDOG_USEC``). Outside systemd (no ``$NOTIFY_SOCKET``) every call does nothing.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier"]


class Notifier:
    """Notifications to the service manager, from the environment it set.

    Parameters
    ----------
    environ : where ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` are read
        (default ``os.environ``).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET") or None
        if addr is not None and addr.startswith("@"):
            addr = "\0" + addr[1:]  # an abstract socket
        self._addr = addr
        self._sock: socket.socket | None = None
        self.errors = 0
        self.sent = 0
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        self.watchdog_s: float | None = None
        try:
            if usec and (not pid or int(pid) == os.getpid()) and int(usec) > 0:
                self.watchdog_s = int(usec) / 1e6
        except ValueError:
            self.watchdog_s = None

    @property
    def enabled(self) -> bool:
        """True under a service manager that listens."""
        return self._addr is not None

    def notify(self, *states: str) -> bool:
        """Send ``KEY=VALUE`` lines; False when there is nobody to tell or the send failed
        (counted in ``errors``; the service goes on)."""
        if self._addr is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto("\n".join(states).encode("utf-8"), self._addr)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *((f"STATUS={status}",) if status else ()))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
