"""MAVLink transports: a small :class:`Link` protocol, its implementations, and framing.

A :class:`Link` moves opaque datagrams (``send``, ``recv``, ``close``); it knows
nothing of MAVLink. Implementations:

- :class:`UdpLink` (asyncio datagram endpoint), opened from a MAVLink URL:
  ``udpin://HOST:PORT`` binds and replies to whoever spoke last,
  ``udpout://HOST:PORT`` sends to that address from an ephemeral or given
  local port, ``udp://HOST:PORT`` means ``udpin`` (as MAVSDK and mavutil read
  it; an empty host binds every interface);
- :class:`SerialLink` for ``serial:///dev/ttyX:BAUD``, through pyserial when it
  is installed (it is not a dependency of pymavlink; without it opening a
  serial URL raises :class:`LinkError` naming the package);
- :func:`memory_pair`: two connected in-memory links for tests without sockets.

:class:`MavlinkEndpoint` frames MAVLink 2 over any link with the dialect's own
``MAVLink`` object: sequence numbers, several frames bundled per datagram, and
parsing that never raises on malformed input (bad frames are counted).

Exceptions::

    ValueError          a malformed URL (the message names it)
    LinkError           a link cannot be opened (missing package, bind failure)
     +-- LinkClosed     recv() on a closed link
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hashlib
import logging
import os
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from pymavlink.dialects.v20 import common as mavlink

from aftc_companion.io.hot_frames import HotMessage, frame_crc, split_frame
from aftc_companion.io.urls import LinkAddress, parse_url

__all__ = [
    "Signing",
    "signing_timestamp_now",
    "Link",
    "LinkError",
    "LinkClosed",
    "LinkAddress",
    "LinkStats",
    "udp_kernel_drops",
    "FrameStats",
    "parse_url",
    "open_link",
    "UdpLink",
    "SerialLink",
    "MemoryLink",
    "memory_pair",
    "MavlinkEndpoint",
    "MAX_DATAGRAM_BYTES",
]

log = logging.getLogger(__name__)

#: Largest datagram the endpoint builds when bundling frames (below a 1500-byte MTU).
MAX_DATAGRAM_BYTES = 1400
#: Datagrams a link buffers for a slow reader before it drops new ones.
DEFAULT_QUEUE_DATAGRAMS = 8192
#: UDP receive buffer asked for (bytes): about 3 s of the 1 kHz sample stream (the default,
#: 208 KiB, held about 0.2 s; measured: a daemon that stalled 0.3 s lost 130-280 samples).
RECEIVE_BUFFER_BYTES = 2 * 1024 * 1024


def udp_kernel_drops(inode: int) -> int | None:
    """Datagrams the kernel dropped for the UDP socket with this inode (``os.fstat(fd).st_ino``)
    because its receive buffer was full: Linux's ``/proc/net/udp`` and ``udp6``, about 0.1 ms;
    None where there is no such table or no such socket."""
    key = str(inode)
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table, encoding="ascii") as fh:
                next(fh, None)
                for line in fh:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] == key:
                        return int(cols[12])
        except (OSError, ValueError):
            continue
    return None


class LinkError(Exception):
    """A link cannot be opened or used."""


class LinkClosed(LinkError):
    """The link was closed; no more datagrams will come."""


@runtime_checkable
class Link(Protocol):
    """A datagram transport: what :class:`MavlinkEndpoint` needs of a link.

    Datagrams come in one of two ways: pulled by ``await recv()`` from a bounded queue, or,
    after :meth:`set_receiver`, pushed to a callback from the transport's own callback, with
    no queue, future or task switch between the socket and the handler (the daemon's way: an
    answer leaves within the datagram's callback).
    """

    def send_nowait(self, data: bytes) -> None:
        """Send one datagram (a chunk of bytes for a stream link) now; never blocks for long."""

    async def send(self, data: bytes) -> None:
        """:meth:`send_nowait`, for callers in a coroutine."""

    async def recv(self) -> bytes:
        """The next datagram received; raises :class:`LinkClosed` once closed."""

    def set_receiver(self, on_datagram: Callable[[bytes], None] | None, on_close: Callable[[], None] | None = None) -> None:
        """Push every datagram to ``on_datagram`` as it arrives (what is queued goes first);
        ``on_close`` is called once when the link closes. None returns to :meth:`recv`."""

    def close(self) -> None:
        """Release the transport; idempotent."""


@dataclass
class LinkStats:
    """Counters of one link (datagrams and bytes each way, and what was lost)."""

    datagrams_in: int = 0
    datagrams_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    dropped_in: int = 0  # reader too slow: the receive queue was full
    dropped_out: int = 0  # nowhere to send yet (udpin before anyone spoke) or peer gone
    errors: int = 0  # socket errors reported by the OS (e.g. ICMP port unreachable)
    kernel_drops: int | None = None  # UDP: datagrams the kernel dropped, its receive buffer full (Linux; None: unknown)
    receive_buffer_bytes: int | None = None  # UDP: the socket's receive buffer, as the kernel sized it


async def open_link(url: str | LinkAddress, *, local_host: str | None = None, local_port: int | None = None) -> Link:
    """Open the link a URL describes.

    ``local_host``/``local_port`` bind a ``udpout`` link's own end (default: the
    destination's host and an ephemeral port); they are ignored otherwise.
    """
    addr = url if isinstance(url, LinkAddress) else parse_url(url)
    if addr.scheme == "udpin":
        return await UdpLink.open_udpin(addr.host, addr.port)
    if addr.scheme == "udpout":
        return await UdpLink.open_udpout(addr.host, addr.port, local_host=local_host, local_port=local_port)
    return await SerialLink.open(addr.device, addr.baud)


# --- a receive queue shared by the implementations ----------------------------

class _Inbox:
    """Bounded FIFO of datagrams with one awaiting reader, or a receiver callback that gets
    each datagram at once; close wakes the reader (or tells the receiver)."""

    def __init__(self, stats: LinkStats, maxlen: int) -> None:
        self._items: collections.deque[bytes] = collections.deque()
        self._maxlen = maxlen
        self._stats = stats
        self._waiter: asyncio.Future | None = None
        self._receiver: Callable[[bytes], None] | None = None
        self._on_close: Callable[[], None] | None = None
        self.closed = False

    def set_receiver(self, on_datagram: Callable[[bytes], None] | None, on_close: Callable[[], None] | None = None) -> None:
        self._receiver, self._on_close = on_datagram, (on_close if on_datagram is not None else None)
        if on_datagram is not None:
            while self._items:
                self._deliver(self._items.popleft())
            if self.closed:
                self._closed_now()

    def put(self, data: bytes) -> None:
        if self.closed:
            return
        st = self._stats
        if self._receiver is not None:
            st.datagrams_in += 1
            st.bytes_in += len(data)
            self._deliver(data)
            return
        if len(self._items) >= self._maxlen:
            st.dropped_in += 1
            return
        self._items.append(data)
        st.datagrams_in += 1
        st.bytes_in += len(data)
        self._wake()

    def _deliver(self, data: bytes) -> None:
        try:
            self._receiver(data)  # type: ignore[misc]
        except Exception:  # the receiver's bug must not end the transport
            self._stats.errors += 1
            log.exception("link receiver failed on a datagram of %d bytes", len(data))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._wake()
        self._closed_now()

    def _closed_now(self) -> None:
        cb, self._on_close = self._on_close, None
        if cb is not None:
            cb()

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    async def get(self) -> bytes:
        while True:
            if self._items:
                return self._items.popleft()
            if self.closed:
                raise LinkClosed("link closed")
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None


# --- UDP ----------------------------------------------------------------------------

class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr) -> None:
        self._link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._link.stats.errors += 1
        log.debug("udp %s: %s", self._link.local_address, exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._inbox.close()


class UdpLink:
    """A UDP MAVLink link (use :meth:`open_udpin` / :meth:`open_udpout`).

    ``udpin`` replies to the address of the last datagram received and drops
    what it is asked to send before anyone spoke (``stats.dropped_out``);
    ``udpout`` always sends to its fixed destination and accepts datagrams
    from anyone.
    """

    def __init__(self, *, peer: tuple[str, int] | None, follow_peer: bool, queue_datagrams: int = DEFAULT_QUEUE_DATAGRAMS) -> None:
        self.stats = LinkStats()
        self._inbox = _Inbox(self.stats, queue_datagrams)
        self._peer = peer
        self._follow_peer = follow_peer
        self._transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def open_udpin(cls, host: str, port: int) -> UdpLink:
        """Bind ``host:port``; send to whoever spoke last."""
        link = cls(peer=None, follow_peer=True)
        await link._bind(host, port)
        return link

    @classmethod
    async def open_udpout(cls, host: str, port: int, *, local_host: str | None = None, local_port: int | None = None) -> UdpLink:
        """Send to ``host:port`` from ``local_host:local_port`` (default: same host, ephemeral port)."""
        link = cls(peer=(host, port), follow_peer=False)
        await link._bind(host if local_host is None else local_host, 0 if local_port is None else local_port)
        return link

    async def _bind(self, host: str, port: int) -> None:
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), local_addr=(host, port))
        except OSError as exc:
            raise LinkError(f"cannot bind UDP {host}:{port}: {exc.strerror or exc}") from exc
        self._transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        self._inode = None
        if sock is not None:
            # a stall of the reader (a slow decision, the scheduler) must not cost datagrams: ask
            # for RECEIVE_BUFFER_BYTES (Linux caps it at net.core.rmem_max and doubles it)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            with contextlib.suppress(OSError):
                self.stats.receive_buffer_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            with contextlib.suppress(OSError):
                self._inode = os.fstat(sock.fileno()).st_ino
        self.update_kernel_drops()

    def update_kernel_drops(self) -> int | None:
        """Read the kernel's count of datagrams it dropped for this socket (its receive buffer
        full) into ``stats.kernel_drops`` (:func:`udp_kernel_drops`); None elsewhere than Linux."""
        inode = getattr(self, "_inode", None)
        if inode is None:
            return None
        drops = udp_kernel_drops(inode)
        if drops is not None:
            self.stats.kernel_drops = drops
        return drops

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) this link is bound to."""
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    @property
    def peer(self) -> tuple[str, int] | None:
        """Where :meth:`send` goes: the fixed destination, or the last speaker."""
        return self._peer

    def _on_datagram(self, data: bytes, addr) -> None:
        if self._follow_peer:
            self._peer = addr[:2]
        self._inbox.put(data)

    def send_nowait(self, data: bytes) -> None:
        t = self._transport
        if t is None or self._peer is None or t.is_closing():
            self.stats.dropped_out += 1
            return
        t.sendto(data, self._peer)
        self.stats.datagrams_out += 1
        self.stats.bytes_out += len(data)

    async def send(self, data: bytes) -> None:
        self.send_nowait(data)

    async def recv(self) -> bytes:
        return await self._inbox.get()

    def set_receiver(self, on_datagram: Callable[[bytes], None] | None, on_close: Callable[[], None] | None = None) -> None:
        self._inbox.set_receiver(on_datagram, on_close)

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
        self._inbox.close()


# --- serial ---------------------------------------------------------------------------

class SerialLink:
    """A serial MAVLink link through pyserial (POSIX; chunks of a byte stream)."""

    def __init__(self, port, loop: asyncio.AbstractEventLoop) -> None:
        self.stats = LinkStats()
        self._inbox = _Inbox(self.stats, DEFAULT_QUEUE_DATAGRAMS)
        self._port = port
        self._loop = loop
        self._fd = port.fileno()
        loop.add_reader(self._fd, self._on_readable)

    @classmethod
    async def open(cls, device: str, baud: int) -> SerialLink:
        """Open ``device`` at ``baud``; LinkError when pyserial is missing or the device fails."""
        try:
            import serial  # pyserial
        except ImportError:
            raise LinkError(f"serial://{device}:{baud}: serial links need the 'pyserial' package (pip install pyserial), which is not installed") from None
        try:
            port = serial.Serial(device, baud, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot open serial {device} at {baud} baud: {exc}") from exc
        return cls(port, asyncio.get_running_loop())

    def _on_readable(self) -> None:
        try:
            data = self._port.read(self._port.in_waiting or 1)
        except Exception as exc:  # device gone: stop reading, end the stream
            log.warning("serial %s: %s", self._port.port, exc)
            self.close()
            return
        if data:
            self._inbox.put(bytes(data))

    def send_nowait(self, data: bytes) -> None:
        if self._inbox.closed:
            self.stats.dropped_out += 1
            return
        try:
            self._port.write(data)
        except Exception as exc:
            self.stats.errors += 1
            log.warning("serial %s: write failed: %s", self._port.port, exc)
            return
        self.stats.datagrams_out += 1
        self.stats.bytes_out += len(data)

    async def send(self, data: bytes) -> None:
        self.send_nowait(data)

    async def recv(self) -> bytes:
        return await self._inbox.get()

    def set_receiver(self, on_datagram: Callable[[bytes], None] | None, on_close: Callable[[], None] | None = None) -> None:
        self._inbox.set_receiver(on_datagram, on_close)

    def close(self) -> None:
        if not self._inbox.closed:
            self._loop.remove_reader(self._fd)
            self._port.close()
        self._inbox.close()


# --- in memory ---------------------------------------------------------------------------

class MemoryLink:
    """One end of an in-memory datagram pipe (see :func:`memory_pair`)."""

    def __init__(self, queue_datagrams: int = DEFAULT_QUEUE_DATAGRAMS) -> None:
        self.stats = LinkStats()
        self._inbox = _Inbox(self.stats, queue_datagrams)
        self._peer: MemoryLink | None = None

    def send_nowait(self, data: bytes) -> None:
        peer = self._peer
        if self._inbox.closed or peer is None or peer._inbox.closed:
            self.stats.dropped_out += 1
            return
        self.stats.datagrams_out += 1
        self.stats.bytes_out += len(data)
        if peer._inbox._receiver is None:
            peer._inbox.put(bytes(data))
        else:  # a receiver runs from the event loop, as a socket's would: never inside this call
            asyncio.get_running_loop().call_soon(peer._inbox.put, bytes(data))

    async def send(self, data: bytes) -> None:
        self.send_nowait(data)

    async def recv(self) -> bytes:
        return await self._inbox.get()

    def set_receiver(self, on_datagram: Callable[[bytes], None] | None, on_close: Callable[[], None] | None = None) -> None:
        self._inbox.set_receiver(on_datagram, on_close)

    def close(self) -> None:
        self._inbox.close()


def memory_pair(queue_datagrams: int = DEFAULT_QUEUE_DATAGRAMS) -> tuple[MemoryLink, MemoryLink]:
    """Two connected in-memory links: what one sends, the other receives."""
    a, b = MemoryLink(queue_datagrams), MemoryLink(queue_datagrams)
    a._peer, b._peer = b, a
    return a, b


# --- MAVLink framing -------------------------------------------------------------------

@dataclass
class FrameStats:
    """MAVLink frame counters of one endpoint."""

    frames_in: int = 0
    frames_out: int = 0
    bad_frames: int = 0  # bad CRC, bad length, bad prefix, truncated frame; refused signatures too
    unknown_frames: int = 0  # message ids not in common.xml (dropped, as PX4 does)
    by_type: collections.Counter = field(default_factory=collections.Counter)
    signed_ok: int = 0  # signed frames whose signature and timestamp held (signing on)
    bad_signature: int = 0  # signed frames refused: wrong signature, or a timestamp not newer than the stream's
    unsigned_refused: int = 0  # unsigned frames refused (signing on, accept_unsigned off)
    unsigned_accepted: int = 0  # unsigned frames taken (accept_unsigned on)


#: MAVLink 2 signing's epoch: 2015-01-01 00:00 UTC (s of the Unix clock).
SIGNING_EPOCH_S = 1420070400


def signing_timestamp_now() -> int:
    """The spec's signing timestamp of now: 10 us units since 2015-01-01."""
    return int((time.time() - SIGNING_EPOCH_S) * 1e5)


@dataclass(frozen=True)
class Signing:
    """MAVLink 2 message signing on one endpoint: a 32-byte secret key shared by both ends.

    Outgoing frames are signed with ``link_id`` and a timestamp that never falls behind the
    wall clock (10 us units since 2015-01-01, one more per frame). Incoming frames must carry
    a valid signature and, per (link, system, component) stream, a timestamp newer than the
    last one accepted; a stream first seen may be at most one minute behind this end's own
    timestamp (the spec's rules). Unsigned frames are refused unless ``accept_unsigned``.
    """

    key: bytes
    link_id: int = 0
    accept_unsigned: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.key, bytes) or len(self.key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"link_id must be 0..255, got {self.link_id}")

    @classmethod
    def from_file(cls, path, **kw) -> Signing:
        """The key from a file: 32 raw bytes, or 64 hexadecimal digits (whitespace ignored)."""
        from pathlib import Path

        data = Path(path).read_bytes()
        if len(data) != 32:
            text = data.decode("ascii", errors="replace").strip()
            try:
                data = bytes.fromhex(text)
            except ValueError:
                raise ValueError(f"signing key {path}: neither 32 bytes nor 64 hexadecimal digits") from None
            if len(data) != 32:
                raise ValueError(f"signing key {path}: {len(data)} bytes, a key is 32")
        return cls(data, **kw)


_V2_HEADER = struct.Struct("<BBBBBBBHB")  # pymavlink's MAVLink_header, MAVLink 2
_V2_CRC = struct.Struct("<H")
_SIGN_TAIL = struct.Struct("<BQ")  # the signature's link id and 48-bit timestamp (the first 7 bytes)
_CRC_EXTRA_BYTES: dict[type, bytes] = {}


def _crc_extra_byte(msg_class: type) -> bytes:
    b = _CRC_EXTRA_BYTES.get(msg_class)
    if b is None:
        b = _CRC_EXTRA_BYTES[msg_class] = bytes((msg_class.crc_extra,))
    return b


def _check_signature(mav: mavlink.MAVLink, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's check with the signature verified first: pymavlink records a stream's
    timestamp before it compares the signature, so one forged frame with a far-future timestamp
    would lock the genuine sender out for good."""
    sg = mav.signing
    h = hashlib.sha256()
    h.update(sg.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = mav.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    key = (msgbuf[-13], src_system, src_component)
    last = sg.stream_timestamps.get(key)
    if last is not None:
        if timestamp <= last:
            return False
    elif timestamp + 6000 * 1000 < sg.timestamp:  # a new stream more than a minute old
        return False
    sg.stream_timestamps[key] = timestamp
    sg.timestamp = max(sg.timestamp, timestamp)
    return True


class _MAVLink(mavlink.MAVLink):
    def check_signature(self, msgbuf, srcSystem, srcComponent):  # noqa: N803 - pymavlink's names
        ok = _check_signature(self, msgbuf, srcSystem, srcComponent)
        self._signature_failed = not ok
        return ok


class MavlinkEndpoint:
    """MAVLink 2 framing over a :class:`Link` as one (system, component).

    Outgoing frames are packed with this endpoint's sequence numbers and may
    be queued (:meth:`queue`, :meth:`queue_raw`) and sent together by
    :meth:`flush`, several to a datagram up to ``max_datagram`` bytes.
    Incoming bytes go through the dialect's ``parse_buffer`` in robust mode:
    bad frames and unknown ids are counted and skipped, never raised; the four sample
    messages of a datagram are decoded by :mod:`.hot_frames` instead (the same messages and
    counters, in half the time; ``fast_decode=False`` turns it off). With
    ``datagrams=True`` (UDP, memory) a frame cut off at the end of a datagram
    is discarded; with False (serial) the parser carries it over.
    """

    def __init__(
        self,
        link: Link,
        system_id: int,
        component_id: int,
        *,
        datagrams: bool = True,
        max_datagram: int = MAX_DATAGRAM_BYTES,
        signing: Signing | None = None,
        fast_decode: bool = True,
    ) -> None:
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"system id must be 1..255 and component id 0..255, got {system_id}/{component_id}")
        self.link = link
        self.system_id = system_id
        self.component_id = component_id
        self.datagrams = datagrams
        self.max_datagram = max_datagram
        self.signing = signing
        #: the sample messages decoded by :mod:`.hot_frames` (False: pymavlink parses everything;
        #: the tests' reference)
        self.fast_decode = fast_decode
        self.stats = FrameStats()
        self._tx = _MAVLink(None, system_id, component_id)
        self._rx_signing: mavlink.MAVLinkSigning | None = None
        if signing is not None:
            sg = self._tx.signing
            sg.secret_key, sg.link_id, sg.sign_outgoing = signing.key, signing.link_id, True
            sg.timestamp = signing_timestamp_now()
            # one signing state for every parser this endpoint makes: the streams' last
            # timestamps (the replay protection) must survive a parser reset
            rs = self._rx_signing = mavlink.MAVLinkSigning()
            rs.secret_key = signing.key
            rs.timestamp = signing_timestamp_now()
            accept = signing.accept_unsigned

            def unsigned_ok(mav: mavlink.MAVLink, msg_id: int) -> bool:
                # pymavlink asks this for a frame whose signature failed too: never take those
                failed = getattr(mav, "_signature_failed", False)
                mav._signature_failed = False
                return accept and not failed

            rs.allow_unsigned_callback = unsigned_ok
        self._rx = self._new_parser()
        self._out: list[bytes] = []

    def _new_parser(self) -> mavlink.MAVLink:
        mav = _MAVLink(None, 0, 0)
        mav.robust_parsing = True
        if self._rx_signing is not None:
            mav.signing = self._rx_signing
        return mav

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """Frame ``msg`` as this endpoint, taking the next sequence number (signed, with
        signing on: the timestamp kept at or ahead of the wall clock)."""
        if self.signing is not None:
            self._signing_clock_to_now()
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        self.stats.frames_out += 1
        return buf

    def _signing_clock_to_now(self) -> mavlink.MAVLinkSigning:
        """The outgoing signing state, its timestamp moved up to the wall clock where it fell behind."""
        sg = self._tx.signing
        now = signing_timestamp_now()
        if sg.timestamp < now:
            sg.timestamp = now
        return sg

    def frame(self, msg_class: type[mavlink.MAVLink_message], payload: bytes) -> bytes:
        """``payload`` (a ``msg_class``'s fields packed in wire order, as ``msg_class.unpacker``
        packs them) framed as this endpoint, byte for byte as :meth:`pack` frames the message:
        trailing zeros trimmed, the next sequence number, the CRC, and with signing on the
        signature (link id, timestamp, the first 6 bytes of SHA-256 over the key and the frame),
        the timestamp kept at or ahead of the wall clock and one more per frame. Without
        pymavlink's message object, its header object and its copies."""
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:  # MAVLink 2 trims trailing zeros, as pymavlink does
            n -= 1
        if n < len(payload):
            payload = payload[:n]
        mid = msg_class.id
        seq, src_system, src_component, incompat = self.take_header()
        body = _V2_HEADER.pack(mavlink.PROTOCOL_MARKER_V2, n, incompat, 0, seq, src_system, src_component, mid & 0xFFFF, mid >> 16) + payload
        return self.signed(body + _V2_CRC.pack(frame_crc(body[1:], _crc_extra_byte(msg_class))))

    def take_header(self) -> tuple[int, int, int, int]:
        """The header fields of the next frame this endpoint sends, the sequence number taken and
        the frame counted: (seq, system id, component id, incompat flags: signed or 0). For a
        frame built elsewhere (:class:`~aftc_companion.io.mavlink_codec.CorrectionFramer`), then
        passed through :meth:`signed`."""
        tx = self._tx
        seq = tx.seq
        tx.seq = (seq + 1) % 256
        self.stats.frames_out += 1
        return seq, tx.srcSystem, tx.srcComponent, mavlink.MAVLINK_IFLAG_SIGNED if self.signing is not None else 0

    def signed(self, frame: bytes) -> bytes:
        """A frame whose header came from :meth:`take_header`, CRC included: as it is without
        signing; with signing, its signature appended as pymavlink's
        ``MAVLink_message.sign_packet`` appends it (link id, timestamp, the first 6 bytes of
        SHA-256 over the key and the frame), the timestamp kept at or ahead of the wall clock and
        one more per frame."""
        if self.signing is None:
            return frame
        sg = self._signing_clock_to_now()
        frame += _SIGN_TAIL.pack(sg.link_id, sg.timestamp)[:7]
        sg.timestamp += 1
        return frame + hashlib.sha256(sg.secret_key + frame).digest()[:6]

    def queue(self, msg: mavlink.MAVLink_message) -> None:
        """Pack ``msg`` and keep it for the next :meth:`flush`."""
        self._out.append(self.pack(msg))

    def queue_raw(self, frame: bytes) -> None:
        """Keep an already framed message (forwarding) for the next :meth:`flush`."""
        self._out.append(bytes(frame))

    @property
    def parser_idle(self) -> bool:
        """No frame of an earlier chunk waits in pymavlink's parser (always, on a datagram link:
        a datagram's cut frame is dropped): a datagram can be walked from its first byte."""
        return self._rx.buf_len() == 0

    @property
    def pending(self) -> bool:
        """True when frames wait for :meth:`flush`."""
        return bool(self._out)

    def flush_nowait(self) -> None:
        """Send the queued frames now, bundled into as few datagrams as fit."""
        if not self._out:
            return
        frames, self._out = self._out, []
        send = self.link.send_nowait
        if not self.datagrams or len(frames) == 1:
            send(frames[0] if len(frames) == 1 else b"".join(frames))
            return
        chunk: list[bytes] = []
        size = 0
        for f in frames:
            if chunk and size + len(f) > self.max_datagram:
                send(b"".join(chunk))
                chunk, size = [], 0
            chunk.append(f)
            size += len(f)
        if chunk:
            send(b"".join(chunk))

    async def flush(self) -> None:
        """:meth:`flush_nowait`, for callers in a coroutine."""
        self.flush_nowait()

    async def send(self, *msgs: mavlink.MAVLink_message) -> None:
        """Pack and send ``msgs`` now (with anything already queued)."""
        for m in msgs:
            self.queue(m)
        await self.flush()

    def _pymavlink(self, data: bytes) -> list | None:
        try:
            return self._rx.parse_buffer(data) or []
        except Exception as exc:  # robust mode should not raise; never let it escape
            log.debug("parser error: %s", exc)
            self.stats.bad_frames += 1
            self._rx = self._new_parser()
            return None

    def _fast_signature(self, frame: bytes, system: int, component: int) -> bool:
        mav = self._rx
        if not _check_signature(mav, frame, system, component):
            return False
        mav.signing.sig_count += 1  # as pymavlink counts a signed frame it takes
        mav.signing.goodsig_count += 1
        return True

    def _split(self, data: bytes) -> list | None:
        """The frames of one datagram: the sample messages decoded by :mod:`.hot_frames`,
        every other frame (and whatever cannot be framed) by pymavlink's parser."""
        check = self._fast_signature if self._rx_signing is not None else None
        msgs: list = []
        pos, n = 0, len(data)
        while pos < n:
            msg, end = split_frame(data, pos, check)
            if msg is not None:
                msgs.append(msg)
            else:
                more = self._pymavlink(data[pos:] if end < 0 else data[pos:end])
                if more is None:
                    return None
                msgs += more
                if end < 0:
                    break
            pos = end
        return msgs

    def parse(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """Messages in ``data``; malformed bytes are counted in ``stats``, never raised."""
        if self.fast_decode and self.datagrams and self._rx.buf_len() == 0:
            msgs = self._split(data)
        else:
            msgs = self._pymavlink(data)
        if msgs is None:
            return []
        st = self.stats
        by_type = st.by_type
        out = []
        for m in msgs:
            if isinstance(m, HotMessage):  # decoded by hot_frames: a well-formed frame
                out.append(m)
                by_type[m.msgname] += 1
            elif isinstance(m, mavlink.MAVLink_bad_data):
                st.bad_frames += 1
            elif isinstance(m, mavlink.MAVLink_unknown):
                st.unknown_frames += 1
            else:
                out.append(m)
                by_type[m.get_type()] += 1
        if self.datagrams and self._rx.buf_len() > 0:
            st.bad_frames += 1  # a frame cut off by the end of the datagram
            self._rx = self._new_parser()
        sg = self._rx_signing
        if sg is not None:
            st.signed_ok, st.bad_signature, st.unsigned_accepted = sg.goodsig_count, sg.badsig_count, sg.unsigned_count
            st.unsigned_refused = sg.reject_count - sg.badsig_count  # every bad signature is also a reject
        st.frames_in += len(out)
        return out

    async def recv(self) -> list[mavlink.MAVLink_message]:
        """Messages of the next datagram (possibly none); raises :class:`LinkClosed`."""
        return self.parse(await self.link.recv())

    def close(self) -> None:
        """Close the underlying link."""
        self.link.close()
