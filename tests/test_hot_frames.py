"""The sample messages' fast decoder equals pymavlink's parser: the same messages, fields,
accessors and counters, on well-formed, signed, truncated, mutated and foreign datagrams."""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from aftc_companion.io.hot_frames import HOT_MESSAGE_IDS, HotMessage
from aftc_companion.io.link import MavlinkEndpoint, Signing, memory_pair

KEY = bytes(range(32))
STAT_FIELDS = ("frames_in", "bad_frames", "unknown_frames", "signed_ok", "bad_signature", "unsigned_refused", "unsigned_accepted")


def _random_value(rng: np.random.Generator, fmt: str):
    """A value for one struct code; zeros often (MAVLink 2 trims a payload's trailing zeros)."""
    if rng.random() < 0.25:
        return 0.0 if fmt in "fd" else 0
    if fmt == "f":
        special = rng.random()
        if special < 0.05:
            return math.nan
        if special < 0.1:
            return math.inf if rng.random() < 0.5 else -math.inf
        return float(np.float32(rng.normal(0, 10.0 ** rng.integers(-3, 6))))
    bits = struct.calcsize(fmt) * 8
    return int(rng.integers(0, 2**bits - 1, dtype=np.uint64)) if fmt in "BHIQ" else int(rng.integers(-(2 ** (bits - 1)), 2 ** (bits - 1) - 1))


def _random_message(rng: np.random.Generator, mid: int) -> mavlink.MAVLink_message:
    cls = mavlink.mavlink_map[mid]
    fmt = cls.unpacker.format.lstrip("<")
    codes = [c for c in fmt if not c.isdigit()]
    counts = []  # struct codes with repeat counts: "4f" -> f x4
    i = 0
    while i < len(fmt):
        j = i
        while fmt[j].isdigit():
            j += 1
        counts.append((int(fmt[i:j]) if j > i else 1, fmt[j]))
        i = j + 1
    assert len(counts) == len(codes) == len(cls.ordered_fieldnames)
    values = {}
    for name, (n, code) in zip(cls.ordered_fieldnames, counts):
        values[name] = [_random_value(rng, code) for _ in range(n)] if n > 1 else _random_value(rng, code)
    return cls(**values)


def _datagrams(rng: np.random.Generator, signing: Signing | None, n: int) -> list[bytes]:
    """Datagrams as a vehicle sends them: sample sets, now and then other messages between."""
    a, _ = memory_pair()
    tx = MavlinkEndpoint(a, 1, 1, signing=signing)
    other = MavlinkEndpoint(a, 1, 191, signing=signing)
    out = []
    for _ in range(n):
        msgs = [_random_message(rng, mid) for mid in rng.permutation(HOT_MESSAGE_IDS)[: rng.integers(1, 5)]]
        if rng.random() < 0.3:
            msgs.insert(int(rng.integers(0, len(msgs) + 1)), mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        frames = [tx.pack(m) for m in msgs]  # packed in the datagram's order: signing timestamps rise
        if rng.random() < 0.1:
            frames.append(other.pack(mavlink.MAVLink_statustext_message(4, b"hello", 0, 0)))
        out.append(b"".join(frames))
    a.close()
    return out


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    what = rng.integers(0, 4)
    if what == 0:  # flip bytes
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(0, len(b))] ^= 1 << int(rng.integers(0, 8))
    elif what == 1:  # cut the end off
        del b[rng.integers(1, len(b)) :]
    elif what == 2:  # garbage in front
        b[0:0] = rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes()
    else:  # a frame's length byte changed
        b[1] = int(rng.integers(0, 256))
    return bytes(b)


def _fields(m) -> tuple:
    def canon(v):
        if isinstance(v, list):
            return tuple(canon(x) for x in v)
        if isinstance(v, float):
            return struct.pack("<d", v)  # NaN == NaN, -0.0 != 0.0: bit for bit
        return v

    names = m.fieldnames
    return (m.get_msgId(), m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(), bytes(m.get_msgbuf()), tuple(canon(getattr(m, f)) for f in names))


def _pair(signing: Signing | None):
    _, b = memory_pair()
    make = lambda fast: MavlinkEndpoint(b, 191, 191, signing=signing, fast_decode=fast)  # noqa: E731
    return make(True), make(False)


def _same(fast: MavlinkEndpoint, ref: MavlinkEndpoint, datagrams) -> int:
    hot = 0
    for d in datagrams:
        got, want = fast.parse(d), ref.parse(d)
        assert [_fields(m) for m in got] == [_fields(m) for m in want]
        hot += sum(isinstance(m, HotMessage) for m in got)
        for f in STAT_FIELDS:
            assert getattr(fast.stats, f) == getattr(ref.stats, f), f
        assert fast.stats.by_type == ref.stats.by_type
    return hot


@pytest.mark.parametrize("signed", [False, True])
def test_well_formed_datagrams_decode_as_pymavlink_does(signed):
    rng = np.random.default_rng(1 + signed)
    signing = Signing(KEY) if signed else None
    fast, ref = _pair(signing)
    datagrams = _datagrams(rng, signing, 400)
    hot = _same(fast, ref, datagrams)
    assert hot > 800  # the fast path did the work
    assert fast.stats.bad_frames == 0 and fast.stats.frames_in > hot


@pytest.mark.parametrize(("tx_key", "rx_key", "accept_unsigned"), [
    (None, KEY, False),  # unsigned frames refused
    (None, KEY, True),  # unsigned frames taken (counted)
    (os.urandom(32), KEY, False),  # signed with another key: refused
    (KEY, None, False),  # signed frames to an endpoint without a key: taken unchecked
])
def test_signing_mismatches_are_counted_as_pymavlink_counts_them(tx_key, rx_key, accept_unsigned):
    rng = np.random.default_rng(7)
    fast, ref = _pair(Signing(rx_key, accept_unsigned=accept_unsigned) if rx_key else None)
    datagrams = _datagrams(rng, Signing(tx_key) if tx_key else None, 150)
    _same(fast, ref, datagrams)


def test_replayed_signed_frames_are_refused_on_both_paths():
    rng = np.random.default_rng(3)
    fast, ref = _pair(Signing(KEY))
    datagrams = _datagrams(rng, Signing(KEY), 50)
    _same(fast, ref, datagrams + datagrams[:10])  # the second time: stale timestamps
    assert fast.stats.bad_signature > 0


@pytest.mark.parametrize("signed", [False, True])
def test_mutated_datagrams_give_the_same_messages_and_counters(signed):
    rng = np.random.default_rng(11 + signed)
    signing = Signing(KEY) if signed else None
    fast, ref = _pair(signing)
    datagrams = [_mutate(rng, d) if rng.random() < 0.7 else d for d in _datagrams(rng, signing, 1500)]
    _same(fast, ref, datagrams)
    assert fast.stats.bad_frames > 100


def test_hot_message_has_the_fields_and_accessors_receivers_use():
    a, b = memory_pair()
    tx, rx = MavlinkEndpoint(a, 1, 1), MavlinkEndpoint(b, 191, 191)
    frame = tx.pack(mavlink.MAVLink_attitude_target_message(1234, 7, [1.0, 0.0, 0.5, 0.0], 0.1, 0.2, 0.3, 0.4))
    (m,) = rx.parse(frame)
    assert isinstance(m, HotMessage) and m.get_type() == "ATTITUDE_TARGET"
    assert m.time_boot_ms == 1234 and m.type_mask == 7 and m.q == [1.0, 0.0, 0.5, 0.0]
    assert m.get_msgbuf() == frame and m.get_srcSystem() == 1 and m.get_srcComponent() == 1
    assert m.to_dict()["q"] == [1.0, 0.0, 0.5, 0.0] and "ATTITUDE_TARGET" in repr(m)
    imu = tx.pack(mavlink.MAVLink_highres_imu_message(5, *([0.0] * 13), 0, 3))
    (h,) = rx.parse(imu)
    assert h.get_msgId() == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU and h.id == 3  # the field named id
    a.close()


def test_without_fastcrc_the_crc_is_pymavlinks_python_one(monkeypatch):
    import aftc_companion.io.hot_frames as hot

    monkeypatch.setattr(hot, "_mcrf4xx", None)
    rng = np.random.default_rng(5)
    fast, ref = _pair(None)
    datagrams = [_mutate(rng, d) if rng.random() < 0.5 else d for d in _datagrams(rng, None, 200)]
    assert _same(fast, ref, datagrams) > 100
