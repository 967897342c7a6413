"""The compiled sample assembler, the IMU join and the daemon's lane: the very samples, drops and
counters of the assembler as it was written in Python (``tests.assembler_oracle``), message for
message, on streams with every stream missing now and then, ages at their bounds, clocks going
back and jumping, forged times, non-finite fields and degenerate setpoints; the very IMU groups
and counters of the Python join on SCALED_IMU streams with IMUs missing, late, joining late and
rebooting; and the lane's frames as the endpoint, the assembler and the join take them, on
well-formed, mutated, foreign and signed datagrams."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.io import mavlink_codec as codec
from aftc_companion.io import sample_lane as lane
from aftc_companion.io.hot_frames import HotMessage
from aftc_companion.io.link import MavlinkEndpoint, memory_pair
from aftc_companion.io.mavlink_codec import SAMPLE_MESSAGE_IDS, SampleAssembler, mavlink

from aftc_companion.io.mavlink_codec import SCALED_IMU_IDS, ImuGroups

from tests.assembler_oracle import PythonImuGroups, PythonSampleAssembler

N_MESSAGES = 6000
SEEDS = range(4)


def _stream(rng: np.random.Generator, n: int) -> list:
    """Sample messages from 1/1 as an autopilot streams them, with the faults of a bad link."""
    msgs = []
    t_us = 1_000_000
    for _ in range(n // 4):
        r = rng.random()
        if r < 0.01:
            t_us -= int(rng.integers(1_000_000, 5_000_000))  # the clock went back
        elif r < 0.02:
            t_us += int(rng.integers(1_000_000, 5_000_000))  # a gap
        elif r < 0.025:
            t_us = int(rng.integers(0, 2**40))  # a forged time
        else:
            t_us += int(rng.choice([1000, 4000, 20_000, 60_000, 300_000], p=[0.6, 0.2, 0.1, 0.05, 0.05]))
        t_us = max(t_us, 0)
        ms = t_us // 1000
        if rng.random() < 0.9:
            imu_t = t_us + int(rng.choice([0, -300, 1500, -60_000], p=[0.85, 0.05, 0.05, 0.05]))
            gyro = [float(np.float32(x)) for x in rng.normal(0, 0.2, 3)]
            if rng.random() < 0.01:
                gyro[1] = math.nan
            acc = rng.normal(0, 1, 3).astype(np.float32).tolist()
            msgs.append(mavlink.MAVLink_highres_imu_message(time_usec=max(imu_t, 0), xacc=acc[0], yacc=acc[1], zacc=acc[2], xgyro=gyro[0], ygyro=gyro[1], zgyro=gyro[2],
                                                            xmag=0, ymag=0, zmag=0, abs_pressure=0, diff_pressure=0, pressure_alt=0, temperature=0, fields_updated=0, id=0))
        if rng.random() < 0.7:
            q = [1.0, float(np.float32(rng.normal(0, 0.05))), float(np.float32(rng.normal(0, 0.1))), 0.0]  # a roll setpoint too
            if rng.random() < 0.02:
                q = [0.0, 0.0, 0.0, 0.0] if rng.random() < 0.5 else [math.inf, 0.0, 0.0, 0.0]
            msgs.append(mavlink.MAVLink_attitude_target_message(time_boot_ms=max(ms + int(rng.choice([0, -100, -300, 2])), 0), type_mask=0, q=q, body_roll_rate=0.0, body_pitch_rate=0.0, body_yaw_rate=0.0, thrust=0.5))
        if rng.random() < 0.7:
            controls = [0.0] * 8
            controls[1] = float(np.float32(rng.normal(0, 0.1))) if rng.random() > 0.02 else math.nan
            group = 0 if rng.random() > 0.05 else 1
            msgs.append(mavlink.MAVLink_actuator_control_target_message(time_usec=max(t_us + int(rng.choice([0, -30_000, 500])), 0), group_mlx=group, controls=controls))
        msgs += _scaled_imus(rng, ms)
        angles = rng.normal(0, 0.2, 6).astype(np.float32).tolist()
        if rng.random() < 0.01:
            angles[1] = math.inf
        msgs.append(mavlink.MAVLink_attitude_message(time_boot_ms=ms, roll=angles[0], pitch=angles[1], yaw=angles[2], rollspeed=angles[3], pitchspeed=angles[4], yawspeed=angles[5]))
    return msgs


def _scaled_imus(rng: np.random.Generator, ms: int) -> list:
    """The SCALED_IMU/2/3 of one step at ``time_boot_ms`` ``ms``: IMUs 0, 1 and 2, IMU 2
    more often missing, one missing or late now and then, int16 values to their limits."""
    msgs = []
    for instance in range(3):
        if (instance == 2 and rng.random() < 0.15) or rng.random() < 0.05:
            continue
        t = ms if rng.random() > 0.03 else max(ms - int(rng.integers(1, 2000)), 0)
        acc = rng.integers(-32768, 32768, 3) if rng.random() < 0.02 else rng.normal([0, 0, -1000], 50).astype(int)
        gyro = rng.normal(0, 200, 3).astype(int)
        cls = codec._SCALED_IMU_CLASSES[instance]
        msgs.append(cls(time_boot_ms=t, xacc=int(acc[0]), yacc=int(acc[1]), zacc=int(acc[2]), xgyro=int(gyro[0]), ygyro=int(gyro[1]), zgyro=int(gyro[2]), xmag=0, ymag=0, zmag=0, temperature=0))
    if rng.random() < 0.5:
        rng.shuffle(msgs)
    return msgs


def _group(joined) -> tuple:
    t, gyros, accels = joined
    return ("imus", t, gyros.tolist(), accels.tolist())


def _join_counters(g) -> tuple:
    return (g.groups, g.incomplete, g.unexpected, g.restarts, g.relearns, g.instances)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_compiled_imu_join_is_the_python_one_message_for_message(seed):
    rng = np.random.default_rng(200 + seed)
    ours, oracle = ImuGroups(settle_s=0.5), PythonImuGroups(settle_s=0.5)
    made = 0
    for m in _stream(rng, N_MESSAGES):
        if m.get_msgId() not in SCALED_IMU_IDS:
            continue
        args = (SCALED_IMU_IDS.index(m.get_msgId()), m.time_boot_ms, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro))
        a, b = ours.add(*args), oracle.add(*args)
        assert (a is None) == (b is None), (m, a, b)
        if a is not None:
            assert _group(a) == _group(b)  # the very floats
            made += 1
        assert _join_counters(ours) == _join_counters(oracle)
    assert made > 150 and ours.incomplete > 0 and ours.restarts > 0 and ours.relearns > 0


def _counters(asm) -> tuple:
    return (asm.samples, asm.late, asm.restarts, asm.jumps, asm.off_timeline, dict(asm.unjoined))


def _same_sample(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(_fields(a), _fields(b)))


def _fields(s) -> tuple:
    return tuple(getattr(s, f) for f in s.__dataclass_fields__)


def _key(s) -> tuple:
    """A sample's fields, comparable with NaN among them."""
    return tuple("nan" if isinstance(x, float) and math.isnan(x) else x for x in _fields(s))


@pytest.mark.parametrize("seed", SEEDS)
def test_the_compiled_assembler_is_the_python_one_message_for_message(seed):
    rng = np.random.default_rng(seed)
    ours, oracle = SampleAssembler(), PythonSampleAssembler()  # from any source
    made = 0
    for m in _stream(rng, N_MESSAGES):
        a, b = ours.add(m), oracle.add(m)
        assert _same_sample(a, b), (m, a, b)
        assert ours.dropped_time_usec == oracle.dropped_time_usec
        made += a is not None
    assert _counters(ours) == _counters(oracle)
    assert made > 500 and ours.restarts + ours.jumps > 0 and ours.off_timeline > 0 and ours.late > 0
    assert all(v > 0 for v in ours.unjoined.values())


def _datagrams(rng: np.random.Generator, n: int) -> list[bytes]:
    a, _ = memory_pair()
    autopilot, other = MavlinkEndpoint(a, 1, 1), MavlinkEndpoint(a, 2, 1)
    msgs = _stream(rng, n)
    out, i = [], 0
    while i < len(msgs):
        k = int(rng.integers(1, 6))
        frames = [autopilot.pack(m) for m in msgs[i : i + k]]
        i += k
        if rng.random() < 0.1:
            frames.insert(int(rng.integers(0, len(frames) + 1)), autopilot.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))
        if rng.random() < 0.05:
            frames.append(other.pack(mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0)))  # spoofed
        data = bytearray(b"".join(frames))
        r = rng.random()
        if r < 0.05:
            data[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))
        elif r < 0.08:
            del data[int(rng.integers(1, len(data))) :]
        out.append(bytes(data))
    a.close()
    return out


def _general(endpoint: MavlinkEndpoint, asm, data: bytes, imus) -> list:
    """What the daemon did before the lane: the endpoint's messages, the autopilot's sample
    messages into the assembler and its SCALED_IMUs into the join; (kind, payload) of each
    sample, drop and IMU group, in order."""
    events = []
    for m in endpoint.parse(data):
        if m.get_msgId() in SCALED_IMU_IDS and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
            joined = imus.add(SCALED_IMU_IDS.index(m.get_msgId()), m.time_boot_ms, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro))
            if joined is not None:
                events.append(_group(joined))
        elif m.get_msgId() in SAMPLE_MESSAGE_IDS and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
            s = asm.add_values(m.get_msgId(), codec.message_values(m)) if isinstance(m, HotMessage) else asm.add(m)
            if s is not None:
                events.append(("sample", _key(s)))
            elif asm.dropped_time_usec is not None:
                events.append(("dropped", asm.dropped_time_usec))
        else:
            events.append(("other", m.get_type(), m.get_srcSystem()))
    return events


def _through_lane(endpoint: MavlinkEndpoint, asm: SampleAssembler, link: np.ndarray, imus: ImuGroups, data: bytes) -> list:
    """The lane's walk of a datagram, its foreign frames to the endpoint (as the daemon does)."""
    events = []
    for code, start, end in lane.Walk(asm, link, 1, 1, imus).stops(data):
        if code == lane.L_IMUS:
            events.append(_group(imus.joined()))
        elif code in (lane.L_SAMPLE, lane.L_DROPPED):
            s = asm.taken(code)
            if s is not None:
                events.append(("sample", _key(s)))
            elif asm.dropped_time_usec is not None:
                events.append(("dropped", asm.dropped_time_usec))
        else:
            events += _general(endpoint, asm, data[start:end], imus)
    return events


@pytest.mark.parametrize("seed", SEEDS)
def test_the_lane_takes_a_datagram_as_the_endpoint_and_the_assembler_do(seed):
    rng = np.random.default_rng(100 + seed)
    datagrams = _datagrams(rng, N_MESSAGES)
    a, _ = memory_pair()
    ref_ep, ref_asm = MavlinkEndpoint(a, 1, 191), PythonSampleAssembler(1, 1)
    ref_imus, lane_imus = PythonImuGroups(settle_s=0.5), ImuGroups(settle_s=0.5)
    lane_ep, lane_asm = MavlinkEndpoint(a, 1, 191), SampleAssembler(1, 1)
    link = lane.new_link()
    for data in datagrams:
        assert _through_lane(lane_ep, lane_asm, link, lane_imus, data) == _general(ref_ep, ref_asm, data, ref_imus)
    assert _counters(lane_asm) == _counters(ref_asm)
    assert _join_counters(lane_imus) == _join_counters(ref_imus) and lane_imus.groups > 100
    assert int(link[lane.L_BY_KIND + lane.K_SCALED_IMU]) > 0  # the lane took SCALED_IMUs itself
    # every frame counted once: the lane's and the endpoint's together are the reference's
    assert lane_ep.stats.frames_in + int(link[lane.L_FRAMES_IN]) == ref_ep.stats.frames_in
    assert lane_ep.stats.bad_frames == ref_ep.stats.bad_frames
    a.close()
