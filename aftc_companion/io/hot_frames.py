"""The four sample messages decoded in one pass per frame, beside pymavlink's parser.

At 1 kHz the companion receives four frames a step (HIGHRES_IMU, ATTITUDE_TARGET,
ACTUATOR_CONTROL_TARGET, ATTITUDE), and ACTUATOR_OUTPUT_STATUS at 50 Hz. pymavlink's ``parse_buffer`` walks each frame byte by byte
through a state machine in Python, builds a header object and a message object, and cost
75-100 us per datagram inside the daemon (cold caches), about a fifth of its CPU. A well-formed
MAVLink 2 frame of one of these ids needs none of that: its length is in its header.
:func:`split_frame` reads the header, checks the CRC (pymavlink's own ``x25crc``, fastcrc's C
code when installed) and unpacks the payload with the message class's own ``struct`` format
into a :class:`HotMessage` with the same fields, values and accessors: 8 instead of 32 us for
a datagram of four, 15 instead of 40 signed (in a loop here; the daemon's caches are colder).

Anything else is not decoded here: another message id, a MAVLink 1 frame, a signed frame
when the endpoint has no key (or an unsigned one when it has), a bad CRC, a bad signature, a
frame cut off, a bad prefix. Those go to pymavlink's parser, which counts and refuses them as
before (``MavlinkEndpoint.parse``); a test holds both paths equal on random and mutated
datagrams (``tests/test_hot_frames.py``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["HOT_MESSAGE_IDS", "HotMessage", "hot_message_class", "split_frame", "frame_crc"]

#: The messages decoded here: every sample's four, and the vehicle's 50 Hz actuator outputs
#: (which pymavlink's parser took 25-30 us a frame to decode, for a daemon that only counts them).
HOT_MESSAGE_IDS = (
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
    mavlink.MAVLINK_MSG_ID_SCALED_IMU,  # each IMU's own sample, for the IMU vote (two or three a step)
    mavlink.MAVLINK_MSG_ID_SCALED_IMU2,
    mavlink.MAVLINK_MSG_ID_SCALED_IMU3,
)

_HEADER = 10  # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (3)
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_CRC = struct.Struct("<H")
_mcrf4xx = getattr(mavlink, "mcrf4xx", None)


def frame_crc(checked: bytes, extra_byte: bytes) -> int:
    """The MAVLink CRC of a frame: over ``checked`` (the frame from its length byte to the end
    of the payload), then the message's CRC-extra byte; pymavlink's ``x25crc``, through
    fastcrc's C function when pymavlink has it."""
    if _mcrf4xx is not None:
        return _mcrf4xx(extra_byte, _mcrf4xx(checked, 0xFFFF))
    x = mavlink.x25crc(checked)
    x.accumulate(extra_byte)
    return x.crc


class HotMessage:
    """A decoded sample message: its fields as attributes (arrays as lists, as pymavlink gives
    them) and the accessors of ``pymavlink.MAVLink_message`` that receivers use."""

    __slots__ = ("_msgbuf", "values")
    #: the payload's fields as unpacked, in the class's wire order (an array's elements spread
    #: out): what the sample assembler reads (``mavlink_codec.message_values``)
    values: tuple
    msg_id: int  # (HIGHRES_IMU has a field named ``id``)
    msgname: str
    fieldnames: tuple[str, ...]

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's names
        return self.msg_id

    def get_type(self) -> str:
        return self.msgname

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._msgbuf[5]

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._msgbuf[6]

    def get_seq(self) -> int:
        return self._msgbuf[4]

    def get_signed(self) -> bool:
        return bool(self._msgbuf[2] & mavlink.MAVLINK_IFLAG_SIGNED)

    def get_msgbuf(self) -> bytes:
        """The whole frame as received (signature included): what a tlog records."""
        return self._msgbuf

    def to_dict(self) -> dict:
        return {"mavpackettype": self.msgname, **{f: getattr(self, f) for f in self.fieldnames}}

    def __repr__(self) -> str:
        return f"{self.msgname} {{{', '.join(f'{f} : {getattr(self, f)}' for f in self.fieldnames)}}}"


def _field(i: int, n: int) -> property:
    if n:
        return property(lambda m: list(m.values[i : i + n]), doc=f"values {i}..{i + n - 1} of the payload")
    return property(lambda m: m.values[i], doc=f"value {i} of the payload")


class _Plan:
    """How one message id is decoded: CRC extra, payload format, where each field lies. A
    message keeps the unpacked tuple; its fields are properties reading it (building one costs
    an unpack and one object, not a setattr per field)."""

    def __init__(self, msg_class: type) -> None:
        self.crc_extra: int = msg_class.crc_extra
        self.extra_byte = bytes((msg_class.crc_extra,))
        self.unpacker: struct.Struct = msg_class.unpacker
        self.size: int = msg_class.unpacker.size
        props: dict[str, property] = {}
        i = 0
        for name, n in zip(msg_class.ordered_fieldnames, msg_class.lengths):
            props[name] = _field(i, n if n > 1 else 0)
            i += n
        self.cls = type(
            f"Hot_{msg_class.msgname}",
            (HotMessage,),
            {"__slots__": (), "msg_id": msg_class.id, "msgname": msg_class.msgname, "fieldnames": tuple(msg_class.fieldnames), **props},
        )

    def build(self, frame: bytes, length: int) -> HotMessage:
        if length < self.size:  # MAVLink 2 trims trailing zeros
            values = self.unpacker.unpack(frame[_HEADER : _HEADER + length] + bytes(self.size - length))
        else:
            values = self.unpacker.unpack_from(frame, _HEADER)
        m = self.cls.__new__(self.cls)
        m.values = values
        m._msgbuf = frame
        return m


_PLANS: dict[int, _Plan] = {mid: _Plan(mavlink.mavlink_map[mid]) for mid in HOT_MESSAGE_IDS}


def hot_message_class(msg_id: int) -> type[HotMessage]:
    """The :class:`HotMessage` subclass that a frame of ``msg_id`` (one of HOT_MESSAGE_IDS) decodes to."""
    return _PLANS[msg_id].cls


def split_frame(
    data: bytes,
    pos: int,
    check_signature: Callable[[bytes, int, int], bool] | None,
) -> tuple[HotMessage | None, int]:
    """The frame of ``data`` at ``pos``: ``(message, end)`` when it is a well-formed MAVLink 2
    frame of a hot id that this endpoint takes (decoded), ``(None, end)`` when it is a complete
    MAVLink 2 frame of anything else that ends at ``end`` (for pymavlink to parse and judge),
    and ``(None, -1)`` when its boundaries cannot be trusted (not a MAVLink 2 start, unknown
    incompatibility flags, cut off): pymavlink takes the rest of the datagram.

    ``check_signature(frame, system, component)`` is the endpoint's signature check (None: no
    key); a signed frame is decoded here only when it passes it, an unsigned one only without
    a key. Everything refused, pymavlink refuses and counts.
    """
    n = len(data)
    if n - pos < _HEADER + 2 or data[pos] != mavlink.PROTOCOL_MARKER_V2:
        return None, -1
    length, incompat = data[pos + 1], data[pos + 2]
    if incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
        return None, -1
    signed = incompat & mavlink.MAVLINK_IFLAG_SIGNED
    end = pos + _HEADER + length + 2 + (_SIGNATURE if signed else 0)
    if end > n:
        return None, -1
    mid = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
    plan = _PLANS.get(mid)
    if plan is None or (check_signature is None) == bool(signed) or length > plan.size:
        return None, end
    body_end = pos + _HEADER + length
    if frame_crc(data[pos + 1 : body_end], plan.extra_byte) != _CRC.unpack_from(data, body_end)[0]:
        return None, end
    frame = bytes(data[pos:end])
    if signed and not check_signature(frame, data[pos + 5], data[pos + 6]):
        return None, end
    return plan.build(frame, length), end
