"""MAVLink connection URLs (``udpin://``, ``udpout://``, ``udp://``, ``serial://``), parsed
without importing any transport: the settings and the command line validate them."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

__all__ = ["LinkAddress", "parse_url"]


@dataclass(frozen=True)
class LinkAddress:
    """A parsed MAVLink URL."""

    scheme: Literal["udpin", "udpout", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def url(self) -> str:
        """Canonical URL of this address."""
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"


_UDP_RE = re.compile(r"^(udpin|udpout|udp)://(\[[0-9A-Fa-f:.]+\]|[^:/\[\]\s]*):(\d{1,5})$")
_SERIAL_RE = re.compile(r"^serial://(/?[^\s:]+):(\d+)$")
_URL_FORMS = "udpin://HOST:PORT, udpout://HOST:PORT, udp://HOST:PORT or serial:///dev/DEVICE:BAUD"


def parse_url(url: str) -> LinkAddress:
    """Parse a MAVLink connection URL; ValueError naming the URL when it is malformed."""
    if not isinstance(url, str):
        raise ValueError(f"MAVLink URL must be a string, got {url!r}")
    text = url.strip()
    m = _UDP_RE.match(text)
    if m:
        scheme, host, port_s = m.groups()
        scheme = "udpin" if scheme == "udp" else scheme
        host = host[1:-1] if host.startswith("[") else host
        port = int(port_s)
        if scheme == "udpin":
            host = host or "0.0.0.0"
            if port > 65535:
                raise ValueError(f"MAVLink URL {url!r}: port must be within [0, 65535]")
        else:
            if not host:
                raise ValueError(f"MAVLink URL {url!r}: udpout needs a host to send to")
            if not 1 <= port <= 65535:
                raise ValueError(f"MAVLink URL {url!r}: port must be within [1, 65535]")
        return LinkAddress(scheme=scheme, host=host, port=port)
    m = _SERIAL_RE.match(text)
    if m:
        device, baud_s = m.groups()
        baud = int(baud_s)
        if baud <= 0:
            raise ValueError(f"MAVLink URL {url!r}: baud rate must be positive")
        return LinkAddress(scheme="serial", device=device, baud=baud)
    raise ValueError(f"MAVLink URL {url!r} is not one of {_URL_FORMS}")
