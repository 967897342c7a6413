"""The daemon's answers packed from their payload: byte for byte pymavlink's frames."""

from __future__ import annotations

import math
import random

import pytest

from aftc_companion.io import mavlink_codec as codec
from aftc_companion.io.link import MavlinkEndpoint, Signing, memory_pair
from aftc_companion.io.mavlink_codec import mavlink

ODOMETRY = mavlink.MAVLink_odometry_message


def _angles(rng: random.Random) -> tuple[float, float, float]:
    pick = [0.0, -0.0, math.pi, -math.pi, 1e-30, 3.0e38, -3.0e38]  # a float32's edges too
    return tuple(rng.choice(pick) if rng.random() < 0.1 else rng.uniform(-4.0, 4.0) for _ in range(3))  # type: ignore[return-value]


def test_correction_frames_equal_pymavlink_frames_over_many_answers():
    rng = random.Random(11)
    link_a, link_b = memory_pair()
    fast, ref = MavlinkEndpoint(link_a, 7, 191), MavlinkEndpoint(link_b, 7, 191)
    qualities = [-1, 0, 1, 50, 99, 100]
    for i in range(3000):  # past the sequence number's wrap, a dozen times
        t_us = rng.choice([0, 1, 2**64 - 1, rng.randrange(2**40)])
        pitch, roll, yaw = _angles(rng)
        quality = rng.choice(qualities)
        want = ref.pack(codec.correction_message(t_us, pitch, roll, yaw, quality))
        got = fast.frame(ODOMETRY, codec.correction_payload(t_us, pitch, roll, yaw, quality))
        assert got == want, (i, t_us, pitch, roll, yaw, quality)
    assert fast.stats.frames_out == ref.stats.frames_out == 3000
    assert fast._tx.seq == ref._tx.seq


def test_frame_trims_trailing_zeros_as_pymavlink_does_and_parses_back():
    link_a, link_b = memory_pair()
    fast, ref = MavlinkEndpoint(link_a, 1, 191), MavlinkEndpoint(link_b, 1, 191)
    for payload_msg in (
        mavlink.MAVLink_system_time_message(0, 5),  # zeros after the first bytes
        mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0),  # zeros to the mavlink version byte
        mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3),
    ):
        values = [getattr(payload_msg, f) for f in payload_msg.ordered_fieldnames]
        payload = type(payload_msg).unpacker.pack(*values)
        assert fast.frame(type(payload_msg), payload) == ref.pack(payload_msg)
    zeros = fast.frame(mavlink.MAVLink_heartbeat_message, bytes(mavlink.MAVLink_heartbeat_message.unpacker.size))
    assert len(zeros) == 10 + 1 + 2  # one payload byte is kept
    reader = MavlinkEndpoint(memory_pair()[0], 2, 2)
    (msg,) = reader.parse(zeros)
    assert msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 191


def test_the_values_refused_are_refused_alike():
    for args in ((-1, 0.1), (1.5, 0.1), (1, math.nan), (1, 0.1, math.inf), (1, 0.1, 0.0, -math.inf), (1, 0.1, 0.0, 0.0, 101), (1, 0.1, 0.0, 0.0, -2)):
        with pytest.raises(ValueError) as slow:
            codec.correction_message(*args)
        with pytest.raises(ValueError) as fast:
            codec.correction_payload(*args)
        assert str(fast.value) == str(slow.value)


def test_signed_frames_equal_pymavlink_signed_frames_and_the_receiver_takes_them():
    """With signing on, frame() signs as pymavlink's pack() does (link id, timestamp, SHA-256), byte for byte."""
    key = bytes(range(32))
    rng = random.Random(5)
    link_a, link_b = memory_pair()
    fast = MavlinkEndpoint(link_a, 7, 191, signing=Signing(key, link_id=3))
    ref = MavlinkEndpoint(link_b, 7, 191, signing=Signing(key, link_id=3))
    ahead = fast._tx.signing.timestamp + 10**9  # both clocks ahead of the wall clock: the same timestamps
    fast._tx.signing.timestamp = ref._tx.signing.timestamp = ahead
    receiver = MavlinkEndpoint(memory_pair()[0], 1, 1, signing=Signing(key))
    for i in range(500):
        t_us = rng.randrange(2**40)
        pitch, roll, yaw = _angles(rng)
        want = ref.pack(codec.correction_message(t_us, pitch, roll, yaw, 100))
        got = fast.frame(ODOMETRY, codec.correction_payload(t_us, pitch, roll, yaw, 100))
        assert got == want, i
        assert [m.get_type() for m in receiver.parse(got)] == ["ODOMETRY"]
    assert receiver.stats.signed_ok == 500 and receiver.stats.bad_signature == 0
    assert fast._tx.signing.timestamp == ahead + 500
    assert receiver.parse(got) == [] and receiver.stats.bad_signature == 1  # a replay is still refused


@pytest.mark.parametrize("signed", [False, True])
def test_the_compiled_correction_frames_equal_the_framed_payloads(signed):
    """CorrectionFramer (one compiled call) frames what frame(correction_payload(...)) frames, byte
    for byte, signed too, past the sequence number's wrap; what that refuses it refuses alike,
    taking no sequence number."""
    key = bytes(range(32))
    rng = random.Random(23)
    link_a, link_b = memory_pair()
    fast = MavlinkEndpoint(link_a, 7, 191, signing=Signing(key, link_id=3) if signed else None)
    ref = MavlinkEndpoint(link_b, 7, 191, signing=Signing(key, link_id=3) if signed else None)
    if signed:
        fast._tx.signing.timestamp = ref._tx.signing.timestamp = fast._tx.signing.timestamp + 10**9
    framer = codec.CorrectionFramer(fast)
    for i in range(3000):
        t_us = rng.choice([0, 1, 2**63 - 1, 2**63, 2**64 - 1, rng.randrange(2**40)])
        pitch, roll, yaw = _angles(rng)
        quality = rng.choice([-1, 0, 1, 50, 99, 100])
        want = ref.frame(ODOMETRY, codec.correction_payload(t_us, pitch, roll, yaw, quality))
        assert framer(t_us, pitch, roll, yaw, quality) == want, (i, t_us, pitch, roll, yaw, quality)
    for args in ((-1, 0.1), (1.5, 0.1), (1, math.nan), (1, 0.1, math.inf), (1, 0.1, 0.0, -math.inf), (1, 0.1, 0.0, 0.0, 101), (1, 0.1, 0.0, 0.0, -2)):
        with pytest.raises(ValueError) as slow:
            codec.correction_payload(*args)
        with pytest.raises(ValueError) as quick:
            framer(*args)
        assert str(quick.value) == str(slow.value)
    assert fast.stats.frames_out == ref.stats.frames_out == 3000
    assert fast._tx.seq == ref._tx.seq
    receiver = MavlinkEndpoint(memory_pair()[0], 1, 1, signing=Signing(key) if signed else None)
    (msg,) = receiver.parse(framer(123456, 0.2, -0.1, 1.0, 100))
    assert codec.decode_correction(msg).time_usec == 123456
