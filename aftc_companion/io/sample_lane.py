"""The sample assembler's arithmetic, compiled, and the daemon's lane from a datagram to a sample.

Five kernels, built ahead of time with the core's (:mod:`aftc_companion.io.kernels`):

:func:`assemble`
    One sample message into the assembler's state: the newest HIGHRES_IMU, ATTITUDE_TARGET
    and ACTUATOR_CONTROL_TARGET kept, and an ATTITUDE joined with them into a sample, on the
    stream's time line (:class:`~aftc_companion.io.mavlink_codec.SampleAssembler` is its Python
    face and documents the rules; this is the one implementation of them).
:func:`imu_join`
    One IMU's SCALED_IMU, SCALED_IMU2 or SCALED_IMU3 into the join of every IMU's sample of one
    time (:class:`~aftc_companion.io.mavlink_codec.ImuGroups` is its Python face and documents
    the rules), in SI units, for the IMU vote.
:func:`lane_step`
    The daemon's datagram, frame by frame: a well-formed unsigned frame of a sample message
    or of a SCALED_IMU from the autopilot, its CRC checked, is decoded and assembled (joined)
    here; the walk stops at each completed sample, at each attitude off the time line (both to
    be answered), at each whole group of IMU samples (for the vote), and at any other frame,
    which the daemon's Python handles as before (pymavlink, the counters). At 1 kHz the four
    sample frames of a step had cost about 35 us of Python a sample between the socket and the
    diagnoser; here it is one call. (The two or three SCALED_IMU frames of a px4 step had cost
    about 100 us of Python through pymavlink and the Python join, measured 2026-12-22.)
:func:`sequence_gap`
    The frames lost before one of the autopilot's, from its sequence number: the lane's count,
    and the daemon's for the frames its Python handles (signed ones, a tlog's).
:func:`correction_frame`
    The answer: a sample's ODOMETRY correction framed (payload, header, CRC) in one call, byte
    for byte as ``MavlinkEndpoint.frame`` frames ``correction_payload`` (about 14 us of Python a
    sample, cold, before).

The state, counters and parameters are arrays whose layout the constants below name.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from aftc_companion.core.kernels import kernel

__all__ = [
    "assemble",
    "imu_join",
    "lane_step",
    "sequence_gap",
    "correction_frame",
    "Walk",
    "new_state",
    "new_link",
    "new_imu_join",
    "KIND_IDS",
    "LANE_IDS",
    "N_STATE",
    "N_COUNTS",
    "N_LINK",
    "N_OUT",
    "N_FRAME_BYTES",
]

# message kinds (the assembler's input) and the sample ids they come from, in this order
K_IMU, K_TARGET, K_CONTROL, K_ATTITUDE = range(4)
#: MAVLink's ids of the kinds: HIGHRES_IMU, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET, ATTITUDE
#: (mavlink_codec.SAMPLE_MESSAGE_IDS, in its order)
KIND_IDS = (105, 83, 140, 30)
#: the lane's kinds: the sample messages', then SCALED_IMU, SCALED_IMU2, SCALED_IMU3 (IMU 0, 1, 2;
#: mavlink_codec.SCALED_IMU_IDS, in its order)
K_SCALED_IMU = 4
LANE_IDS = KIND_IDS + (26, 116, 129)
N_KINDS = len(LANE_IDS)
#: assemble's codes: nothing to answer, a sample in ``out``, an attitude off the time line (its
#: time in out[0], its pitch, roll, yaw in out[1:4]), a late attitude (dropped, not answered)
A_NONE, A_SAMPLE, A_DROPPED, A_LATE = range(4)
#: lane_step's codes: the datagram's end; a sample in ``out``; an attitude off the time line
#: (as assemble's); a frame for the daemon's Python (its start and end returned); the rest of
#: the datagram, from the start returned, for pymavlink (its boundaries cannot be trusted); a
#: whole group of IMU samples in the join's ``x`` (its time in the join's state, J_LAST_MS)
L_END, L_SAMPLE, L_DROPPED, L_FRAME, L_REST, L_IMUS = range(6)

# the state: the newest of each joined stream (has, its time in s, its fields), then the time line
(S_IMU_HAS, S_IMU_T, S_IMU_USEC, S_IMU_AX, S_IMU_AY, S_IMU_AZ, S_IMU_GX, S_IMU_GY, S_IMU_GZ,
 S_TGT_HAS, S_TGT_T, S_TGT_Q0, S_TGT_Q1, S_TGT_Q2, S_TGT_Q3,
 S_CTL_HAS, S_CTL_T, S_CTL_GROUP, S_CTL_U,
 S_LAST_T, S_CHAIN_T, S_CHAIN_N) = range(22)
N_STATE = 22
# the counters
(C_SAMPLES, C_LATE, C_RESTARTS, C_JUMPS, C_OFF_TIMELINE, C_UNJ_IMU, C_UNJ_TARGET, C_UNJ_CONTROL) = range(8)
N_COUNTS = 8
# the parameters: the joined streams' ages, the time line's jump, the samples that confirm one,
# the applied moment's full scale
(P_IMU_AGE, P_TGT_AGE, P_CTL_AGE, P_JUMP, P_CONFIRM, P_MOMENT_SCALE) = range(6)
N_PARAMS = 6
# the link's own state for the lane: the autopilot's last sequence number (-1: none yet), frames
# lost, frames taken, a mask of the sample kinds seen in this datagram, frames taken by kind
(L_AP_SEQ, L_FRAMES_LOST, L_FRAMES_IN, L_SEEN, L_BY_KIND) = range(5)
N_LINK = L_BY_KIND + N_KINDS
# the IMU join's state: the IMUs known (0 while settling), those heard while settling (a mask),
# the first time heard (ms; -1 none), the time being joined (-1 none) and the rows it has (a
# mask), the last whole time (-1 none), the settling (ms), the counters, the last whole time or
# the settling's end (ms), and each instance's row (-1: none)
(J_N, J_SEEN, J_T0_MS, J_T_MS, J_HAVE, J_LAST_MS, J_SETTLE_MS, J_GROUPS, J_INCOMPLETE, J_UNEXPECTED, J_RESTARTS,
 J_RELEARNS, J_WHOLE_MS, J_ROW) = range(14)
#: no whole group for this long (ms of the IMUs' time) while messages come: an IMU fell silent
#: (PX4 stopped it, or it died), and which IMUs are there is learnt again
SILENT_MS = 1000.0
MAX_IMUS = 3
N_JOIN = J_ROW + MAX_IMUS
#: SCALED_IMU's units in SI: a mrad/s in rad/s, a mG in m/s^2 (one product each, the same as
#: mavlink_codec.scaled_imu_si's: in process and over MAVLink the vote reads the same floats)
MRAD_S = 1e-3
MG_M_S2 = 1e-3 * 9.80665
#: out: a sample's thirteen fields in ImuSample's order
N_OUT = 13
#: a MAVLink 2 frame's largest size without its signature (header, payload, CRC)
N_FRAME_BYTES = 10 + 255 + 2

_HEADER = 10
_SIGNATURE = 13
_MARKER_V2 = 0xFD


def new_link() -> np.ndarray:
    """A fresh link state for the lane: no sequence number seen, nothing counted."""
    link = np.zeros(N_LINK, dtype=np.int64)
    link[L_AP_SEQ] = -1
    return link


def new_imu_join(settle_s: float) -> np.ndarray:
    """A fresh IMU join: no IMU known, nothing counted; the IMUs are those heard within
    ``settle_s`` of the first."""
    js = np.zeros(N_JOIN)
    js[[J_T0_MS, J_T_MS, J_LAST_MS, J_WHOLE_MS]] = -1.0  # as _join_start leaves them
    js[J_ROW : J_ROW + MAX_IMUS] = -1.0
    js[J_SETTLE_MS] = 1000.0 * settle_s
    return js


def new_state() -> np.ndarray:
    """A fresh assembler state: nothing joined yet, no time line."""
    st = np.zeros(N_STATE)
    st[S_LAST_T] = -np.inf
    return st


@kernel()
def _joined(st, has, t_index, age, t_att):  # pragma: no cover - compiled
    """Whether the stream kept at ``has``/``t_index`` is recent enough for an attitude at ``t_att``."""
    if st[has] == 0.0:
        return False
    t = st[t_index]
    return not (t_att - t > age or t - t_att > 1e-3)


@kernel("(f8[::1], i8[::1], f8[::1], i8, f8[::1], f8[::1]) -> i8")
def assemble(st, cnt, prm, kind, v, out):  # pragma: no cover - compiled
    """One sample message (``kind``; its fields in ``v``: IMU time_usec, xacc, yacc, zacc, xgyro,
    ygyro, zgyro; TARGET time_boot_ms, q0..q3; CONTROL time_usec, group_mlx, controls[1];
    ATTITUDE time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed) into the state;
    returns an A_* code, the sample (or the dropped attitude) in ``out``."""
    if kind == K_IMU:
        st[S_IMU_HAS] = 1.0
        st[S_IMU_T] = v[0] * 1e-6
        st[S_IMU_USEC] = v[0]
        for i in range(6):
            st[S_IMU_AX + i] = v[1 + i]
        return A_NONE
    if kind == K_TARGET:
        st[S_TGT_HAS] = 1.0
        st[S_TGT_T] = v[0] * 1e-3
        for i in range(4):
            st[S_TGT_Q0 + i] = v[1 + i]
        return A_NONE
    if kind == K_CONTROL:
        st[S_CTL_HAS] = 1.0
        st[S_CTL_T] = v[0] * 1e-6
        st[S_CTL_GROUP] = v[1]
        st[S_CTL_U] = v[2]
        return A_NONE
    t_att = v[0] * 1e-3
    imu = _joined(st, S_IMU_HAS, S_IMU_T, prm[P_IMU_AGE], t_att)
    t_s = t_att
    if imu and abs(st[S_IMU_T] - t_att) < 1e-3:
        # the estimate of this very IMU sample: its time to the microsecond, and its raw gyro
        t_s = math.floor(st[S_IMU_USEC]) * 1e-6
        gx, gy, gz = st[S_IMU_GX], st[S_IMU_GY], st[S_IMU_GZ]
    else:
        gx, gy, gz = v[4], v[5], v[6]
    # the stream's time line (SampleAssembler._on_timeline)
    last = st[S_LAST_T]
    jump = prm[P_JUMP]
    if (last < t_s and t_s <= last + jump) or last == -np.inf:
        st[S_CHAIN_N] = 0.0  # the old time line goes on: whatever was off it was an outlier
    elif last - jump <= t_s and t_s <= last:
        cnt[C_LATE] += 1
        return A_LATE
    else:
        ct = st[S_CHAIN_T]
        n = st[S_CHAIN_N] + 1.0 if (st[S_CHAIN_N] > 0.0 and ct < t_s and t_s <= ct + jump) else 1.0
        if n < prm[P_CONFIRM]:
            st[S_CHAIN_T] = t_s
            st[S_CHAIN_N] = n
            cnt[C_OFF_TIMELINE] += 1
            out[0] = t_s
            out[1] = v[2]
            out[2] = v[1]
            out[3] = v[3]
            return A_DROPPED
        st[S_CHAIN_N] = 0.0
        if t_s < last:
            cnt[C_RESTARTS] += 1
        else:
            cnt[C_JUMPS] += 1
    st[S_LAST_T] = t_s
    target = _joined(st, S_TGT_HAS, S_TGT_T, prm[P_TGT_AGE], t_att)
    control = _joined(st, S_CTL_HAS, S_CTL_T, prm[P_CTL_AGE], t_att)
    if control and (st[S_CTL_GROUP] != 0.0 or not math.isfinite(st[S_CTL_U])):
        control = False
    reference = np.nan
    reference_roll = np.nan
    if target:  # the setpoint's pitch and roll (samples.quaternion_to_euler, the same arithmetic)
        w, x, y, z = st[S_TGT_Q0], st[S_TGT_Q1], st[S_TGT_Q2], st[S_TGT_Q3]
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if not (norm > 0 and math.isfinite(norm)):
            target = False
        else:
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
            sinp = 2 * (w * y - z * x)
            sinp = sinp if sinp < 1.0 else 1.0  # Python's min(1.0, sinp)
            sinp = sinp if sinp > -1.0 else -1.0  # and max(-1.0, it)
            reference = math.asin(sinp)
            reference_roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    if not imu:
        cnt[C_UNJ_IMU] += 1
    if not target:
        cnt[C_UNJ_TARGET] += 1
    if not control:
        cnt[C_UNJ_CONTROL] += 1
    cnt[C_SAMPLES] += 1
    out[0] = t_s
    out[1] = v[2]
    out[2] = v[1]
    out[3] = v[3]
    out[4] = gx
    out[5] = gy
    out[6] = gz
    if imu:
        out[7] = st[S_IMU_AX]
        out[8] = st[S_IMU_AY]
        out[9] = st[S_IMU_AZ]
    else:
        out[7] = out[8] = out[9] = np.nan
    out[10] = reference
    out[11] = st[S_CTL_U] * prm[P_MOMENT_SCALE] if control else np.nan
    out[12] = reference_roll
    return A_SAMPLE


@kernel()
def _join_start(js):  # pragma: no cover - compiled
    """A new time line: which IMUs are there is learnt again (the counters kept)."""
    js[J_N] = 0.0
    js[J_SEEN] = 0.0
    js[J_T0_MS] = -1.0
    js[J_T_MS] = -1.0
    js[J_HAVE] = 0.0
    js[J_LAST_MS] = -1.0
    js[J_WHOLE_MS] = -1.0
    for i in range(MAX_IMUS):
        js[J_ROW + i] = -1.0


@kernel("(f8[::1], f8[:, ::1], i8, i8, i8[::1]) -> i8")
def imu_join(js, x, instance, time_ms, raw):  # pragma: no cover - compiled
    """IMU ``instance``'s (0-2) SCALED_IMU at ``time_ms``, ``raw`` its xacc yacc zacc (mG) and
    xgyro ygyro zgyro (mrad/s), into the join ``js``: returns 1 when the last IMU of the time
    came (row r of ``x``: that IMU's gyro x y z in rad/s, accelerometer x y z in m/s^2, the rows
    in the instances' order), else 0. ImuGroups documents the rules."""
    last = js[J_LAST_MS]
    if last >= 0.0 and time_ms < last - 1000.0:  # the time went back: the autopilot rebooted
        js[J_RESTARTS] += 1.0
        _join_start(js)
    elif js[J_N] > 0.0 and time_ms - js[J_WHOLE_MS] > SILENT_MS:  # an IMU fell silent
        js[J_RELEARNS] += 1.0
        _join_start(js)
    if js[J_N] == 0.0:  # settling: which IMUs are there
        if js[J_T0_MS] < 0.0:
            js[J_T0_MS] = time_ms
        js[J_SEEN] = np.float64(np.int64(js[J_SEEN]) | (1 << instance))
        if time_ms - js[J_T0_MS] < js[J_SETTLE_MS]:
            return 0
        n = 0
        seen = np.int64(js[J_SEEN])
        for i in range(MAX_IMUS):
            if (seen >> i) & 1:
                js[J_ROW + i] = n
                n += 1
        js[J_N] = n
        js[J_WHOLE_MS] = time_ms
    row = np.int64(js[J_ROW + instance])
    if row < 0:
        js[J_UNEXPECTED] += 1.0  # joined after the settling
        return 0
    if js[J_T_MS] != time_ms:
        if js[J_T_MS] >= 0.0 and time_ms < js[J_T_MS]:
            return 0  # late: its time was given up already
        if js[J_HAVE] != 0.0:
            js[J_INCOMPLETE] += 1.0  # the last time never became whole
        js[J_T_MS] = time_ms
        js[J_HAVE] = 0.0
    for i in range(3):
        x[row, i] = np.float64(raw[3 + i]) * MRAD_S
        x[row, 3 + i] = np.float64(raw[i]) * MG_M_S2
    have = np.int64(js[J_HAVE]) | (1 << row)
    if have != (1 << np.int64(js[J_N])) - 1:
        js[J_HAVE] = have
        return 0
    js[J_HAVE] = 0.0
    js[J_LAST_MS] = time_ms
    js[J_WHOLE_MS] = time_ms
    js[J_GROUPS] += 1.0
    return 1


@kernel("(i8[::1], i8) -> i8")
def sequence_gap(link, seq):  # pragma: no cover - compiled
    """The autopilot's frame numbered ``seq`` into ``link``: the frames lost on the way since the
    last one it numbered (0 for the first, for a duplicate and for a reordered frame)."""
    last = link[L_AP_SEQ]
    link[L_AP_SEQ] = seq
    if last < 0:
        return 0
    skipped = (seq - last - 1) & 0xFF
    return skipped if skipped < 128 else 0  # more is a duplicate or a reordered frame, not a loss


@kernel("(u1[::1], f4[::1], u8[::1], i8, u1[::1], i8, f8, f8, f8, i8, i8, i8, i8, i8, i8, u1) -> i8")
def correction_frame(pay, pay_f4, pay_u8, n_pay, frame, time_usec, pitch, roll, yaw, quality, seq, sysid, compid, incompat, msgid, crc_extra):  # pragma: no cover - compiled
    """The daemon's answer framed in one call: into ``pay`` (8-aligned, its first ``n_pay`` bytes
    an ODOMETRY payload whose constant fields are filled, ``pay_f4``/``pay_u8`` its views) the
    time, the float32 quaternion of ZYX ``roll``/``pitch``/``yaw`` (``pitch_to_quaternion``'s
    arithmetic) and the quality (the last byte); into ``frame`` the MAVLink 2 frame of it: the
    header (``seq``, ``sysid``, ``compid``, ``incompat``), the payload with its trailing zeros
    trimmed, the CRC (MCRF4XX with ``crc_extra``). Returns the frame's length (no signature), or
    -1 for what ``correction_payload`` refuses (a negative time, an angle not finite, a quality
    outside -1..100; nothing written then)."""
    if time_usec < 0 or quality < -1 or quality > 100:
        return -1
    if not (math.isfinite(pitch) and math.isfinite(roll) and math.isfinite(yaw)):
        return -1
    cr = math.cos(roll / 2)
    sr = math.sin(roll / 2)
    cp = math.cos(pitch / 2)
    sp = math.sin(pitch / 2)
    cy = math.cos(yaw / 2)
    sy = math.sin(yaw / 2)
    pay_u8[0] = np.uint64(time_usec)
    pay_f4[5] = np.float32(cr * cp * cy + sr * sp * sy)
    pay_f4[6] = np.float32(sr * cp * cy - cr * sp * sy)
    pay_f4[7] = np.float32(cr * sp * cy + sr * cp * sy)
    pay_f4[8] = np.float32(cr * cp * sy - sr * sp * cy)
    pay[n_pay - 1] = np.uint8(quality & 0xFF)
    n = n_pay
    while n > 1 and pay[n - 1] == 0:  # MAVLink 2 trims trailing zeros
        n -= 1
    frame[0] = _MARKER_V2
    frame[1] = n
    frame[2] = incompat
    frame[3] = 0
    frame[4] = seq & 0xFF
    frame[5] = sysid
    frame[6] = compid
    frame[7] = msgid & 0xFF
    frame[8] = (msgid >> 8) & 0xFF
    frame[9] = (msgid >> 16) & 0xFF
    for i in range(n):
        frame[_HEADER + i] = pay[i]
    crc = 0xFFFF
    for i in range(1, _HEADER + n + 1):
        b = np.int64(frame[i]) if i < _HEADER + n else np.int64(crc_extra)
        tmp = (b ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    frame[_HEADER + n] = crc & 0xFF
    frame[_HEADER + n + 1] = crc >> 8
    return _HEADER + n + 2


@kernel("(u1[::1], i8, i8, i8, i8[::1], u1[::1], i8[::1], u1[::1], f4[::1], u4[::1], u8[::1], f8[::1], f8[::1], i8[::1], f8[::1], i8[::1], f8[::1], f8[::1], f8[:, ::1], i8[::1]) -> (i8, i8, i8)")
def lane_step(buf, pos, sysid, compid, ids, extras, sizes, pay, pay_f4, pay_u4, pay_u8, v, st, cnt, prm, link, out, js, imu_x, imu_raw):  # pragma: no cover - compiled
    """Walk ``buf`` from ``pos`` (see the module docstring); returns (an L_* code, the start of the
    frame it stopped at, where the walk goes on: after that frame; for L_REST the datagram's end).
    ``ids``, ``extras``, ``sizes``: the lane's ids in kind order (LANE_IDS), their CRC extras and
    payload sizes; ``pay`` a 256-byte scratch (``pay_f4``, ``pay_u4``, ``pay_u8`` its views) and
    ``v`` one for the fields; ``js``, ``imu_x``, ``imu_raw``: the IMU join (:func:`imu_join`)."""
    n = buf.shape[0]
    while pos < n:
        start = pos
        if n - pos < _HEADER + 2 or buf[pos] != _MARKER_V2:
            return L_REST, start, n
        length = buf[pos + 1]
        incompat = buf[pos + 2]
        if incompat != 0:  # signed, or flags unknown: not the lane's
            if incompat & 0xFE:
                return L_REST, start, n
            end = pos + _HEADER + length + 2 + _SIGNATURE
            return (L_FRAME, start, end) if end <= n else (L_REST, start, n)
        end = pos + _HEADER + length + 2
        if end > n:
            return L_REST, start, n
        mid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
        kind = -1
        for i in range(N_KINDS):
            if ids[i] == mid:
                kind = i
        if kind < 0 or buf[pos + 5] != sysid or buf[pos + 6] != compid or length > sizes[kind]:
            return L_FRAME, start, end
        body_end = pos + _HEADER + length
        crc = 0xFFFF
        for i in range(pos + 1, body_end + 1):
            b = buf[i] if i < body_end else extras[kind]  # the checked bytes, then the CRC extra
            tmp = (b ^ (crc & 0xFF)) & 0xFF
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
        if crc != (buf[body_end] | (buf[body_end + 1] << 8)):
            return L_FRAME, start, end  # pymavlink counts it bad
        # the frame is the lane's: its sequence, its counters, its payload (zeros trimmed by
        # MAVLink 2 put back) and its fields
        link[L_FRAMES_LOST] += sequence_gap(link, np.int64(buf[pos + 4]))
        link[L_FRAMES_IN] += 1
        link[L_BY_KIND + kind] += 1
        link[L_SEEN] |= 1 << kind
        size = sizes[kind]
        for i in range(size):
            pay[i] = buf[pos + _HEADER + i] if i < length else 0
        if kind >= K_SCALED_IMU:  # SCALED_IMU/2/3: time_boot_ms, xacc yacc zacc xgyro ygyro zgyro (int16)
            for i in range(6):
                b = np.int64(pay[4 + 2 * i]) | (np.int64(pay[5 + 2 * i]) << 8)
                imu_raw[i] = b - 65536 if b >= 32768 else b
            pos = end
            if imu_join(js, imu_x, kind - K_SCALED_IMU, np.int64(pay_u4[0]), imu_raw) == 1:
                return L_IMUS, start, pos
            continue
        if kind == 0:  # HIGHRES_IMU: time_usec, xacc yacc zacc, xgyro ygyro zgyro
            v[0] = np.float64(pay_u8[0])
            for i in range(6):
                v[1 + i] = np.float64(pay_f4[2 + i])
        elif kind == 1:  # ATTITUDE_TARGET: time_boot_ms, q
            v[0] = np.float64(pay_u4[0])
            for i in range(4):
                v[1 + i] = np.float64(pay_f4[1 + i])
        elif kind == 2:  # ACTUATOR_CONTROL_TARGET: time_usec, group_mlx, controls[1]
            v[0] = np.float64(pay_u8[0])
            v[1] = np.float64(pay[40])
            v[2] = np.float64(pay_f4[3])
        else:  # ATTITUDE: time_boot_ms, roll pitch yaw, rollspeed pitchspeed yawspeed
            v[0] = np.float64(pay_u4[0])
            for i in range(6):
                v[1 + i] = np.float64(pay_f4[1 + i])
        code = assemble(st, cnt, prm, kind, v, out)  # the kinds are the ids' order
        pos = end
        if code == A_SAMPLE:
            return L_SAMPLE, start, pos
        if code == A_DROPPED:
            return L_DROPPED, start, pos
    return L_END, n, n


assert (L_SAMPLE, L_DROPPED) == (A_SAMPLE, A_DROPPED)  # a lane's code is the assembler's for these two


class Walk:
    """:func:`lane_step` for one assembler (its arrays: state, counters, parameters, ``out``), one
    link state (:func:`new_link`) and one IMU join (``imus``, an
    :class:`~aftc_companion.io.mavlink_codec.ImuGroups`: its arrays ``state``, ``x``, ``raw``),
    taking the sample messages and the SCALED_IMUs of ``system_id``/``component_id``.

    ``step(buf, pos)`` returns lane_step's (code, the frame's start, where to go on), and
    ``stops(data)`` walks a whole datagram; for L_SAMPLE and L_DROPPED the assembler's
    ``taken(code)`` reads what it left, for L_IMUS the join's ``joined()``.
    """

    def __init__(self, assembler, link: np.ndarray, system_id: int, component_id: int, imus) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        classes = [mavlink.mavlink_map[m] for m in LANE_IDS]
        self._ids = np.array(LANE_IDS, dtype=np.int64)
        self._extras = np.array([c.crc_extra for c in classes], dtype=np.uint8)
        self._sizes = np.array([c.unpacker.size for c in classes], dtype=np.int64)
        self._pay = np.zeros(256, dtype=np.uint8)
        self._v = np.zeros(8)
        self._fixed = (system_id, component_id, self._ids, self._extras, self._sizes, self._pay, self._pay.view(np.float32), self._pay.view(np.uint32), self._pay.view(np.uint64), self._v)
        self._arrays = (assembler.state, assembler.counts, assembler.params, link, assembler.out, imus.state, imus.x, imus.raw)

    def step(self, buf: np.ndarray, pos: int) -> tuple[int, int, int]:
        return lane_step(buf, pos, *self._fixed, *self._arrays)

    def stops(self, data: bytes) -> Iterator[tuple[int, int, int]]:
        """The walk of one datagram: each stop of :meth:`step` as (code, start, end), the frame
        or the rest of the datagram being ``data[start:end]``; it ends at L_END (not yielded)
        and after L_REST."""
        buf = np.frombuffer(data, dtype=np.uint8)
        pos = 0
        while True:
            code, start, pos = lane_step(buf, pos, *self._fixed, *self._arrays)
            if code == L_END:
                return
            yield code, start, pos
            if code == L_REST:
                return
