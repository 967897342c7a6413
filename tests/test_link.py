"""Links (URL parsing, UDP, serial, in memory) and MAVLink framing over them."""

from __future__ import annotations

import asyncio
import os
import sys

import numpy as np
import pytest

from aftc_companion.io.link import (
    LinkAddress,
    LinkClosed,
    LinkError,
    MavlinkEndpoint,
    SerialLink,
    Signing,
    UdpLink,
    memory_pair,
    open_link,
    parse_url,
)
from aftc_companion.io.mavlink_codec import mavlink

from tests.mavlink_peers import LOCALHOST

SEED = 5
TIMEOUT_S = 2.0


def _heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10.0))


@pytest.mark.parametrize(
    "url, expected",
    [
        ("udpin://127.0.0.1:14540", LinkAddress("udpin", "127.0.0.1", 14540)),
        ("udp://:14540", LinkAddress("udpin", "0.0.0.0", 14540)),
        ("udp://127.0.0.1:0", LinkAddress("udpin", "127.0.0.1", 0)),
        ("udpout://127.0.0.1:14550", LinkAddress("udpout", "127.0.0.1", 14550)),
        ("udpout://[::1]:14550", LinkAddress("udpout", "::1", 14550)),
        ("serial:///dev/ttyUSB0:57600", LinkAddress("serial", device="/dev/ttyUSB0", baud=57600)),
    ],
)
def test_parse_url(url, expected):
    assert parse_url(url) == expected
    assert parse_url(expected.url) == expected


@pytest.mark.parametrize(
    "url",
    ["tcp://127.0.0.1:5760", "udpin://127.0.0.1", "udpin://127.0.0.1:99999", "udpout://:14550", "udpout://127.0.0.1:0", "serial:///dev/ttyUSB0", "serial:///dev/ttyUSB0:0", "", "udp://a b:1"],
)
def test_bad_urls_raise_value_error_naming_the_url(url):
    with pytest.raises(ValueError, match="MAVLink URL") as err:
        parse_url(url)
    assert repr(url) in str(err.value)


def test_serial_without_pyserial_names_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial -> ImportError
    with pytest.raises(LinkError, match="pyserial"):
        _run(open_link("serial:///dev/ttyUSB0:57600"))


def test_serial_link_over_a_pty():
    pytest.importorskip("serial")
    master, slave = os.openpty()

    async def main():
        link = await SerialLink.open(os.ttyname(slave), 57600)
        ep = MavlinkEndpoint(link, 1, 191, datagrams=False)
        frame = ep.pack(_heartbeat())
        os.write(master, frame[:5])  # a stream may cut a frame anywhere
        os.write(master, frame[5:])
        msgs = []
        while not msgs:
            msgs += await ep.recv()
        await ep.send(_heartbeat())
        got = os.read(master, 1024)
        link.close()
        return msgs, got

    try:
        msgs, got = _run(main())
    finally:
        os.close(master)
        os.close(slave)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert got[0] == mavlink.PROTOCOL_MARKER_V2


def test_udpin_replies_to_whoever_spoke_last():
    async def main():
        server = await UdpLink.open_udpin(LOCALHOST, 0)
        await server.send(b"lost")  # nobody spoke yet
        port = server.local_address[1]
        a = await UdpLink.open_udpout(LOCALHOST, port)
        b = await UdpLink.open_udpout(LOCALHOST, port)
        await a.send(b"from a")
        assert await server.recv() == b"from a"
        await server.send(b"to a")
        assert await a.recv() == b"to a"
        await b.send(b"from b")
        assert await server.recv() == b"from b"
        await server.send(b"to b")
        assert await b.recv() == b"to b"
        stats = server.stats
        for link in (server, a, b):
            link.close()
        return stats

    stats = _run(main())
    assert stats.dropped_out == 1 and stats.datagrams_in == 2 and stats.datagrams_out == 2


def test_udpout_binds_the_given_local_port():
    async def main():
        server = await UdpLink.open_udpin(LOCALHOST, 0)
        client = await UdpLink.open_udpout(LOCALHOST, server.local_address[1], local_port=0)
        await client.send(b"x")
        await server.recv()
        peer = server.peer
        local = client.local_address
        server.close()
        client.close()
        return peer, local

    peer, local = _run(main())
    assert peer == local


def test_binding_a_used_port_is_a_link_error():
    async def main():
        first = await UdpLink.open_udpin(LOCALHOST, 0)
        try:
            with pytest.raises(LinkError, match="cannot bind"):
                await UdpLink.open_udpin(LOCALHOST, first.local_address[1])
        finally:
            first.close()

    _run(main())


def test_closed_link_ends_recv():
    async def main():
        a, b = memory_pair()
        waiter = asyncio.ensure_future(a.recv())
        await asyncio.sleep(0)  # one loop turn so the reader blocks; nothing is waited for
        a.close()
        with pytest.raises(LinkClosed):
            await waiter
        await b.send(b"after close")
        assert b.stats.dropped_out == 1

    _run(main())


def test_memory_pair_bounded_queue_counts_drops():
    async def main():
        a, b = memory_pair(queue_datagrams=2)
        for i in range(3):
            await a.send(bytes([i]))
        assert [await b.recv(), await b.recv()] == [b"\x00", b"\x01"]
        return b.stats

    assert _run(main()).dropped_in == 1


def test_a_receiver_gets_each_udp_datagram_in_the_transports_callback():
    """Push mode: what was queued first, then every datagram as it arrives, no recv(); the
    receiver's own failure is counted, never fatal; close is told once."""

    async def main():
        server = await UdpLink.open_udpin(LOCALHOST, 0)
        client = await UdpLink.open_udpout(LOCALHOST, server.local_address[1])
        client.send_nowait(b"queued")
        while server.stats.datagrams_in < 1:
            await asyncio.sleep(0.001)
        got, closes = [], []

        def receive(data: bytes) -> None:
            got.append(data)
            if data == b"bad":
                raise RuntimeError("a receiver's bug")
            server.send_nowait(b"re: " + data)  # answered inside the callback

        server.set_receiver(receive, lambda: closes.append(1))
        assert got == [b"queued"]
        for d in (b"one", b"bad", b"two"):
            client.send_nowait(d)
        replies = [await asyncio.wait_for(client.recv(), 5.0) for _ in range(3)]
        server.close()
        server.close()
        client.close()
        return got, replies, closes, server.stats

    got, replies, closes, stats = _run(main())
    assert got == [b"queued", b"one", b"bad", b"two"]
    assert replies == [b"re: queued", b"re: one", b"re: two"]
    assert closes == [1] and stats.errors == 1 and stats.datagrams_in == 4


def test_a_memory_receiver_runs_from_the_loop_not_inside_send():
    async def main():
        a, b = memory_pair()
        got = []
        b.set_receiver(got.append)
        a.send_nowait(b"x")
        inside = list(got)  # a socket's callback never runs inside the sender's call
        await asyncio.sleep(0)
        b.set_receiver(None)
        a.send_nowait(b"y")  # back to the queue
        return inside, got, await b.recv()

    inside, got, queued = _run(main())
    assert inside == [] and got == [b"x"] and queued == b"y"


def test_endpoint_bundles_frames_up_to_the_datagram_limit():
    async def main():
        a, b = memory_pair()
        tx = MavlinkEndpoint(a, 1, 1, max_datagram=100)
        rx = MavlinkEndpoint(b, 255, 190)
        for _ in range(10):
            tx.queue(_heartbeat())  # 21 bytes each: 4 per datagram
        await tx.flush()
        batches = [len(await rx.recv()) for _ in range(3)]
        return batches, tx, rx

    batches, tx, rx = _run(main())
    assert batches == [4, 4, 2]
    assert tx.stats.frames_out == 10 and rx.stats.frames_in == 10


def test_sequence_numbers_increase_per_endpoint():
    a, _ = memory_pair()
    ep = MavlinkEndpoint(a, 1, 1)
    rx = MavlinkEndpoint(a, 2, 2)
    seqs = [rx.parse(ep.pack(_heartbeat()))[0].get_seq() for _ in range(300)]
    assert seqs == [i % 256 for i in range(300)]


def test_garbage_never_raises_and_is_counted():
    rng = np.random.default_rng(SEED)
    a, _ = memory_pair()
    tx = MavlinkEndpoint(a, 1, 1)
    rx = MavlinkEndpoint(a, 255, 190)
    good = tx.pack(_heartbeat())
    survived = 0
    for _ in range(2000):
        junk = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        if rng.random() < 0.3:  # frame markers make the parser try harder
            junk = bytes([mavlink.PROTOCOL_MARKER_V2]) + junk
        rx.parse(junk)
        # the next datagram starts clean: a valid frame still parses
        survived += len(rx.parse(good)) == 1
    assert survived == 2000
    assert rx.stats.bad_frames > 0


def test_corrupted_frames_are_bad_and_truncated_frames_are_discarded():
    a, _ = memory_pair()
    tx = MavlinkEndpoint(a, 1, 1)
    rx = MavlinkEndpoint(a, 255, 190)
    frame = bytearray(tx.pack(_heartbeat()))
    frame[-1] ^= 0xFF  # CRC
    assert rx.parse(bytes(frame)) == []
    assert rx.parse(tx.pack(_heartbeat())[:-3]) == []
    assert rx.stats.bad_frames == 2
    assert len(rx.parse(tx.pack(_heartbeat()))) == 1


def test_unknown_message_ids_are_counted_and_dropped():
    a, _ = memory_pair()
    tx = MavlinkEndpoint(a, 1, 1)
    rx = MavlinkEndpoint(a, 255, 190)
    frame = bytearray(tx.pack(_heartbeat()))
    frame[7:10] = (60000).to_bytes(3, "little")  # an id common.xml does not have
    assert rx.parse(bytes(frame)) == []
    assert rx.stats.unknown_frames == 1


def test_endpoint_rejects_bad_ids():
    a, _ = memory_pair()
    with pytest.raises(ValueError, match="system id"):
        MavlinkEndpoint(a, 0, 1)


# --- MAVLink 2 signing ----------------------------------------------------------------

def _signed_pair(accept_unsigned=False, key=bytes(range(32))):
    a_link, b_link = memory_pair()
    a = MavlinkEndpoint(a_link, 1, 1, signing=Signing(key))
    b = MavlinkEndpoint(b_link, 1, 191, signing=Signing(key, accept_unsigned=accept_unsigned))
    return a, b


def _hb():
    return mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)


def test_signed_frames_pass_and_everything_else_is_refused_and_counted():
    a, b = _signed_pair()
    good = a.pack(_hb())
    assert [m.get_type() for m in b.parse(good)] == ["HEARTBEAT"] and b.stats.signed_ok == 1
    assert b.parse(good) == [] and b.stats.bad_signature == 1  # a replay: its timestamp is not newer
    unsigned = _hb().pack(mavlink.MAVLink(None, 1, 1))
    assert b.parse(unsigned) == [] and b.stats.unsigned_refused == 1
    wrong_key = MavlinkEndpoint(memory_pair()[0], 1, 1, signing=Signing(bytes(32)))
    assert b.parse(wrong_key.pack(_hb())) == [] and b.stats.bad_signature == 2
    assert [m.get_type() for m in b.parse(a.pack(_hb()))] == ["HEARTBEAT"] and b.stats.signed_ok == 2


def test_a_forged_frame_with_a_far_future_timestamp_does_not_lock_the_sender_out():
    """pymavlink records a stream's timestamp before it checks the signature: one forged frame
    stamped in the far future would make every genuine frame after it 'old'."""
    a, b = _signed_pair()
    frame = bytearray(a.pack(_hb()))
    frame[-12:-6] = (2**47).to_bytes(6, "little")  # the timestamp, the signature left as it was
    assert b.parse(bytes(frame)) == [] and b.stats.bad_signature == 1
    assert [m.get_type() for m in b.parse(a.pack(_hb()))] == ["HEARTBEAT"]


def test_accept_unsigned_takes_unsigned_frames_but_never_a_bad_signature():
    a, b = _signed_pair(accept_unsigned=True)
    assert len(b.parse(_hb().pack(mavlink.MAVLink(None, 1, 1)))) == 1 and b.stats.unsigned_accepted == 1
    frame = bytearray(a.pack(_hb()))
    frame[-1] ^= 0xFF
    assert b.parse(bytes(frame)) == [] and b.stats.bad_signature == 1


def test_a_signing_key_file_holds_32_bytes_or_64_hex_digits(tmp_path):
    raw, hexed, bad = tmp_path / "raw.key", tmp_path / "hex.key", tmp_path / "bad.key"
    raw.write_bytes(bytes(range(32)))
    hexed.write_text(bytes(range(32)).hex() + "\n", encoding="ascii")
    bad.write_text("not a key", encoding="ascii")
    assert Signing.from_file(raw).key == Signing.from_file(hexed).key == bytes(range(32))
    with pytest.raises(ValueError, match="neither 32 bytes nor 64 hexadecimal digits"):
        Signing.from_file(bad)


@pytest.mark.skipif(not os.path.exists("/proc/net/udp"), reason="the kernel's drop counter is Linux's /proc/net/udp")
def test_udp_links_size_their_receive_buffer_and_read_the_kernels_drops():
    """A reader that stalls: the kernel drops what its buffer cannot hold, and the link reads
    how many (no counter of ours could see them)."""
    import socket

    async def scenario():
        link = await UdpLink.open_udpin(LOCALHOST, 0)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            assert link.stats.receive_buffer_bytes >= 212992 and link.update_kernel_drops() == 0
            for _ in range(20000):  # ~24 MB of kernel bookkeeping: more than any buffer allowed here
                tx.sendto(b"x" * 200, link.local_address)
            return link.update_kernel_drops(), link.stats.kernel_drops
        finally:
            tx.close()
            link.close()

    drops, counted = asyncio.run(scenario())
    assert drops > 0 and counted == drops
