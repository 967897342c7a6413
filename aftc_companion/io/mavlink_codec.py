"""Mapping between MAVLink ``common.xml`` messages and the project's samples.

Pure functions and one small assembler; no sockets, no clock, no ``mavutil``.
The message classes come from pymavlink's generated MAVLink 2 dialect
(``pymavlink.dialects.v20.common``, generated when pymavlink is built, never
vendored here). See ``docs/mavlink.md`` for the whole protocol.

Per firmware step k the vehicle publishes, all stamped with the sample time
``t_k`` (``time_usec``, or ``time_boot_ms = time_usec // 1000``):

==========================  ===================================================
message                     content
==========================  ===================================================
ATTITUDE (#30)              roll/pitch/yaw = measured angles (the pitch may be
                            faulty); rollspeed/pitchspeed/yawspeed = gyro
HIGHRES_IMU (#105)          acc = specific force (m/s^2, FRD), gyro (rad/s, FRD);
                            pressure altitude and ISA pressure from the altitude
                            estimate; fixed magnetic field and temperature
                            (their ``fields_updated`` bits stay clear)
ATTITUDE_TARGET (#83)       q = the pitch reference r and the roll setpoint (yaw 0)
ACTUATOR_CONTROL_TARGET     group 0, controls[1] = u_pitch / PITCH_MOMENT_SCALE_NM,
(#140)                      the pitch control the firmware's LESO takes as
                            applied; the other channels NaN (not published)
ACTUATOR_OUTPUT_STATUS      the four rotor speed commands in rad/s (actuator[0..3],
(#375)                      X layout 1 front-right, 2 front-left, 3 rear-left,
                            4 rear-right), stamped with the step that computed them
==========================  ===================================================

The companion's correction is one ODOMETRY (#331) per sample, from component
191: ``time_usec`` = the sample's own ``time_usec`` (what it refers to, not when
it was sent), ``q`` = ``pitch_to_quaternion(theta_aftc, roll, yaw)`` with the
sample's measured roll and yaw, position and velocity NaN, covariances unknown
(first element NaN), ``estimator_type`` = MAV_ESTIMATOR_TYPE_NAIVE (a corrected
measurement, no covariance behind it), ``quality`` as MAVLink defines it:
-1 failed (do not use), 0 unknown, 1 worst .. 100 best; the companion sends 100
while it trusts its compensated pitch. The vehicle reads the pitch back with
``quaternion_to_euler(q)[1]``.

Exactness: every float travels as float32 and the time in whole microseconds,
so ``SampleAssembler`` rebuilds exactly ``quantize_sample(vehicle.sample())`` (the body
rates from ATTITUDE, the accelerometer from HIGHRES_IMU, both the same float32 gyro).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from aftc_companion.core.samples import PITCH_MOMENT_SCALE_NM, ImuSample, pitch_to_quaternion, quaternion_to_euler
from aftc_companion.io import sample_lane as lane
from aftc_companion.io.hot_frames import HotMessage

__all__ = [
    "mavlink",
    "COMPANION_COMPONENT_ID",
    "SAMPLE_MESSAGE_IDS",
    "REQUIRED_MESSAGE_IDS",
    "CORRECTION_QUALITY_TRUSTED",
    "time_usec_of",
    "float32_or_nan",
    "int32_bytewise",
    "bytewise_int32",
    "attitude_message",
    "highres_imu_message",
    "scaled_imu_message",
    "SCALED_IMU_IDS",
    "attitude_target_message",
    "actuator_control_target_message",
    "actuator_output_status_message",
    "sample_messages",
    "Correction",
    "correction_message",
    "correction_payload",
    "CorrectionFramer",
    "scaled_imu_units",
    "scaled_imu_si",
    "ImuGroups",
    "decode_correction",
    "SampleAssembler",
    "message_values",
    "FlightPhase",
]

#: MAV_COMP_ID_ONBOARD_COMPUTER: the component id the companion speaks as.
COMPANION_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER

#: The messages that make one :class:`ImuSample`, in the order the simulated vehicle sends
#: them within a step: ATTITUDE, which drives the assembler, last.
SAMPLE_MESSAGE_IDS = (
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
)
assert SAMPLE_MESSAGE_IDS == lane.KIND_IDS  # the compiled assembler's kinds, in this order
#: Of those, the messages a sample cannot be made without.
REQUIRED_MESSAGE_IDS = (mavlink.MAVLINK_MSG_ID_ATTITUDE,)

#: ODOMETRY.quality of a compensated pitch the companion trusts.
CORRECTION_QUALITY_TRUSTED = 100

_FLT_MAX = 3.4028234663852886e38
_NAN = float("nan")
_ACC_GYRO_BITS = (
    mavlink.HIGHRES_IMU_UPDATED_XACC
    | mavlink.HIGHRES_IMU_UPDATED_YACC
    | mavlink.HIGHRES_IMU_UPDATED_ZACC
    | mavlink.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink.HIGHRES_IMU_UPDATED_ZGYRO
)
_BARO_BITS = mavlink.HIGHRES_IMU_UPDATED_ABS_PRESSURE | mavlink.HIGHRES_IMU_UPDATED_PRESSURE_ALT
#: Fixed Earth field in body axes (gauss), about mid-latitude Europe, nose north.
_MAG_GAUSS = (0.21, 0.0, 0.43)
_TEMPERATURE_DEGC = 25.0
_SEA_LEVEL_HPA = 1013.25
#: ATTITUDE_TARGET: body rates and throttle not given, attitude given.
_TARGET_TYPE_MASK = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
)
_UNKNOWN_COVARIANCE = (_NAN,) + (0.0,) * 20


def _wire(x: float) -> float:
    """A float that packs as float32: finite values beyond float32 range become +-inf."""
    x = float(x)
    if math.isfinite(x) and abs(x) > _FLT_MAX:
        return math.copysign(math.inf, x)
    return x


def float32_or_nan(x: float) -> float:
    """``x`` for a float32 field that reports a value (NAMED_VALUE_FLOAT), NaN where float32
    cannot hold it (infinite, or beyond 3.4e38: packing raised OverflowError, found by the
    million-case fuzz); unlike :func:`_wire`, which keeps a sample's sign as +-inf."""
    x = float(x)
    return x if abs(x) <= _FLT_MAX or math.isnan(x) else math.nan


def int32_bytewise(v: int) -> float:
    """An INT32 parameter's value as PX4 encodes it in PARAM_VALUE / PARAM_SET (bytewise): the
    float whose four bytes are the int32's."""
    return struct.unpack("<f", struct.pack("<i", v))[0]


def bytewise_int32(x: float) -> int:
    """The int32 whose bytes a bytewise-encoded float field carries (PX4 copies the four bytes)."""
    return struct.unpack("<i", struct.pack("<f", x))[0]


def time_usec_of(sample: ImuSample) -> int:
    """The sample time in whole microseconds since boot, as every message carries it."""
    return round(sample.time_s * 1e6)


def attitude_message(sample: ImuSample) -> mavlink.MAVLink_attitude_message:
    """ATTITUDE: measured angles (rad) and body rates (rad/s) of the sample."""
    return mavlink.MAVLink_attitude_message(
        time_usec_of(sample) // 1000,
        _wire(sample.roll_rad),
        _wire(sample.pitch_rad),
        _wire(sample.yaw_rad),
        _wire(sample.gyro_x_rad_s),
        _wire(sample.gyro_y_rad_s),
        _wire(sample.gyro_z_rad_s),
    )


def highres_imu_message(sample: ImuSample, altitude_m: float | None = None, imu_id: int = 0) -> mavlink.MAVLink_highres_imu_message:
    """HIGHRES_IMU: accelerometer and gyro of the sample, baro from ``altitude_m``, ``id`` the IMU.

    With ``altitude_m`` the pressure altitude is that value and the absolute
    pressure follows the ISA troposphere (hPa); without it both are sea-level
    constants and their ``fields_updated`` bits stay clear. Magnetic field and
    temperature are fixed values with clear bits. (PX4, v1.12 to v1.16, leaves ``id`` at 0
    whatever IMU it streams: a companion must not rely on it.)
    """
    bits = _ACC_GYRO_BITS
    if altitude_m is None or not math.isfinite(altitude_m):
        alt, pressure = 0.0, _SEA_LEVEL_HPA
    else:
        alt = float(altitude_m)
        pressure = _SEA_LEVEL_HPA * max(0.0, 1.0 - 2.25577e-5 * alt) ** 5.25588  # ISA, h < 11 km
        bits |= _BARO_BITS
    return mavlink.MAVLink_highres_imu_message(
        time_usec_of(sample),
        _wire(sample.accel_x_m_s2),
        _wire(sample.accel_y_m_s2),
        _wire(sample.accel_z_m_s2),
        _wire(sample.gyro_x_rad_s),
        _wire(sample.gyro_y_rad_s),
        _wire(sample.gyro_z_rad_s),
        *_MAG_GAUSS,
        _wire(pressure),
        0.0,
        _wire(alt),
        _TEMPERATURE_DEGC,
        bits,
        int(imu_id),
    )


#: SCALED_IMU, SCALED_IMU2, SCALED_IMU3: IMU 0, 1, 2 (PX4's vehicle_imu instances).
SCALED_IMU_IDS = (mavlink.MAVLINK_MSG_ID_SCALED_IMU, mavlink.MAVLINK_MSG_ID_SCALED_IMU2, mavlink.MAVLINK_MSG_ID_SCALED_IMU3)
assert SAMPLE_MESSAGE_IDS + SCALED_IMU_IDS == lane.LANE_IDS  # the sample lane's kinds, in this order
_SCALED_IMU_CLASSES = (mavlink.MAVLink_scaled_imu_message, mavlink.MAVLink_scaled_imu2_message, mavlink.MAVLink_scaled_imu3_message)
_G = 9.80665  # PX4's CONSTANTS_ONE_G


def _int16(x: float) -> int:
    """A value as PX4's implicit float-to-int16 conversion gives it (truncated), clamped to int16's range."""
    return int(max(-32768.0, min(32767.0, x))) if math.isfinite(x) else 0


def scaled_imu_message(instance: int, time_s: float, gyro_rad_s, accel_m_s2) -> mavlink.MAVLink_message:
    """SCALED_IMU (instance 0), SCALED_IMU2 (1) or SCALED_IMU3 (2): one IMU's integrated sample, as PX4 streams it.

    Accelerometer in mG, gyro in mrad/s (int16, truncated as PX4's conversion does), no
    magnetometer (0), the temperature in cdegC; ``time_boot_ms`` the sample's time.
    """
    cls = _SCALED_IMU_CLASSES[instance]
    acc, gyr = scaled_imu_units(gyro_rad_s, accel_m_s2)
    return cls(int(time_s * 1000.0), *acc, *gyr, 0, 0, 0, int(_TEMPERATURE_DEGC * 100))


def scaled_imu_units(gyro_rad_s, accel_m_s2) -> tuple[list[int], list[int]]:
    """An IMU sample in SCALED_IMU's units: (accelerometer in mG, gyro in mrad/s), int16 as PX4
    converts them (truncated, clamped)."""
    return [_int16(a * 1000.0 / _G) for a in accel_m_s2], [_int16(g * 1000.0) for g in gyro_rad_s]


#: SCALED_IMU's units in SI: a mrad/s in rad/s, a mG in m/s^2 (one product each: the IMU join,
#: sample_lane.imu_join, scales by the same factors, so in process and over MAVLink the vote
#: reads the same floats)
_MRAD_S = lane.MRAD_S
_MG_M_S2 = lane.MG_M_S2
assert _MG_M_S2 == 1e-3 * _G


def scaled_imu_si(accel_mg, gyro_mrad_s) -> tuple[list[float], list[float]]:
    """SCALED_IMU's fields back in SI units: (gyro in rad/s, accelerometer in m/s^2)."""
    return [g * _MRAD_S for g in gyro_mrad_s], [a * _MG_M_S2 for a in accel_mg]


class ImuGroups:
    """SCALED_IMU, SCALED_IMU2 and SCALED_IMU3 joined into one sample of every IMU, by their
    ``time_boot_ms`` (PX4 stamps the IMUs of one step alike; the shim does).

    The IMUs are those heard within ``settle_s`` of the first one (``instances``, e.g. (0, 1,
    2)); after that, :meth:`add` of each message returns ``(t_s, gyros, accels)`` when the last
    IMU of a time has come, else None: (n, 3) arrays in rad/s and m/s^2, a row per instance in
    the order of ``instances``, views of one buffer that the next message overwrites. A time that
    another overtakes before it is whole is dropped (``incomplete``); an instance that joins
    later is ignored (``unexpected``); a time that goes back by more than a second starts
    afresh (``restarts``: the autopilot rebooted), and so does a second without a whole group
    while messages come (``relearns``: an IMU fell silent, disabled or dead; the IMUs left are
    learnt again).

    The arithmetic is :func:`~aftc_companion.io.sample_lane.imu_join`'s, on this object's arrays
    (``state``, ``x``, ``raw``), which the daemon's sample lane shares: a SCALED_IMU that the
    lane takes and one that the Python path hands to :meth:`add` go into the same join.
    """

    def __init__(self, settle_s: float = 1.0) -> None:
        self.settle_s = settle_s
        self.state = lane.new_imu_join(settle_s)
        self.x = np.zeros((lane.MAX_IMUS, 6))
        self.raw = np.zeros(6, dtype=np.int64)

    def add(self, instance: int, time_ms: int, accel_mg, gyro_mrad_s) -> tuple[float, np.ndarray, np.ndarray] | None:
        raw = self.raw
        raw[0], raw[1], raw[2] = accel_mg
        raw[3], raw[4], raw[5] = gyro_mrad_s
        if lane.imu_join(self.state, self.x, int(instance), int(time_ms), raw) != 1:
            return None
        return self.joined()

    def joined(self) -> tuple[float, np.ndarray, np.ndarray]:
        """The group that the join (or the lane) just completed: ``(t_s, gyros, accels)``."""
        t_s, x = self.joined_array()
        return t_s, x[:, :3], x[:, 3:]

    def joined_array(self) -> tuple[float, np.ndarray]:
        """:meth:`joined` as ``(t_s, x)``, x (n, 6) C-contiguous: each IMU's gyro, then its
        accelerometer (what ``Diagnoser.update_imu_array`` takes)."""
        js = self.state
        return float(js[lane.J_LAST_MS]) * 1e-3, self.x[: int(js[lane.J_N])]

    @property
    def instances(self) -> tuple[int, ...] | None:
        """The IMUs joined, by instance (None while settling)."""
        js = self.state
        if js[lane.J_N] == 0:
            return None
        seen = int(js[lane.J_SEEN])
        return tuple(i for i in range(lane.MAX_IMUS) if seen >> i & 1)

    @property
    def groups(self) -> int:
        return int(self.state[lane.J_GROUPS])

    @property
    def incomplete(self) -> int:
        return int(self.state[lane.J_INCOMPLETE])

    @property
    def unexpected(self) -> int:
        return int(self.state[lane.J_UNEXPECTED])

    @property
    def restarts(self) -> int:
        return int(self.state[lane.J_RESTARTS])

    @property
    def relearns(self) -> int:
        return int(self.state[lane.J_RELEARNS])


def attitude_target_message(sample: ImuSample) -> mavlink.MAVLink_attitude_target_message:
    """ATTITUDE_TARGET: the raw pitch reference r and the roll setpoint (0 when the sample has none) as a quaternion (yaw 0)."""
    roll = sample.reference_roll_rad
    return mavlink.MAVLink_attitude_target_message(
        time_usec_of(sample) // 1000,
        _TARGET_TYPE_MASK,
        pitch_to_quaternion(sample.reference_pitch_rad, roll if math.isfinite(roll) else 0.0),
        _NAN,
        _NAN,
        _NAN,
        _NAN,
    )


def actuator_control_target_message(sample: ImuSample) -> mavlink.MAVLink_actuator_control_target_message:
    """ACTUATOR_CONTROL_TARGET group 0: controls[1] = u_pitch / PITCH_MOMENT_SCALE_NM."""
    controls = [_NAN] * 8
    controls[1] = _wire(sample.u_pitch_nm / PITCH_MOMENT_SCALE_NM)
    return mavlink.MAVLink_actuator_control_target_message(time_usec_of(sample), 0, controls)


def actuator_output_status_message(time_usec: int, rotor_cmd_rad_s) -> mavlink.MAVLink_actuator_output_status_message:
    """ACTUATOR_OUTPUT_STATUS: rotor speed commands (rad/s) in actuator[0..3]."""
    cmds = [_wire(v) for v in rotor_cmd_rad_s]
    if not 1 <= len(cmds) <= 32:
        raise ValueError(f"between 1 and 32 actuator outputs, got {len(cmds)}")
    return mavlink.MAVLink_actuator_output_status_message(int(time_usec), (1 << len(cmds)) - 1, cmds + [0.0] * (32 - len(cmds)))


def sample_messages(sample: ImuSample, altitude_m: float | None = None) -> list[mavlink.MAVLink_message]:
    """The messages of one step, in the order the vehicle sends them (ATTITUDE last); the
    setpoint and the applied control only when the sample has them."""
    msgs: list[mavlink.MAVLink_message] = [highres_imu_message(sample, altitude_m)]
    if sample.has_reference:
        msgs.append(attitude_target_message(sample))
    if sample.has_control:
        msgs.append(actuator_control_target_message(sample))
    msgs.append(attitude_message(sample))
    return msgs


@dataclass(frozen=True, slots=True)
class Correction:
    """The companion's compensated pitch for one sample, as the vehicle decodes it.

    Attributes
    ----------
    time_usec : time of the sample it refers to (us since boot).
    pitch_rad : compensated pitch theta_AFTC, ``quaternion_to_euler(q)[1]``.
    quality : ODOMETRY.quality, -1 failed, 0 unknown, 1..100 worst..best.
    """

    time_usec: int
    pitch_rad: float
    quality: int

    @property
    def stamp_s(self) -> float:
        """Sample time in seconds, exactly as :func:`quantize_sample` gives it."""
        return self.time_usec * 1e-6

    @property
    def usable(self) -> bool:
        """False when the companion marked the estimate as failed (quality -1)."""
        return self.quality >= 0


def correction_message(
    time_usec: int,
    pitch_rad: float,
    roll_rad: float = 0.0,
    yaw_rad: float = 0.0,
    quality: int = CORRECTION_QUALITY_TRUSTED,
) -> mavlink.MAVLink_odometry_message:
    """ODOMETRY carrying the compensated pitch for the sample at ``time_usec``.

    ``roll_rad`` and ``yaw_rad`` should be the sample's measured roll and yaw,
    so that the quaternion is the full corrected attitude.
    """
    _check_correction(time_usec, pitch_rad, roll_rad, yaw_rad, quality)
    return mavlink.MAVLink_odometry_message(
        time_usec,
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        _NAN,
        _NAN,
        _NAN,
        pitch_to_quaternion(pitch_rad, roll_rad, yaw_rad),
        _NAN,
        _NAN,
        _NAN,
        _NAN,
        _NAN,
        _NAN,
        _UNKNOWN_COVARIANCE,
        _UNKNOWN_COVARIANCE,
        0,
        mavlink.MAV_ESTIMATOR_TYPE_NAIVE,
        int(quality),
    )


def _check_correction(time_usec: int, pitch_rad: float, roll_rad: float, yaw_rad: float, quality: int) -> None:
    if not (isinstance(time_usec, int) and 0 <= time_usec < 2**64):
        raise ValueError(f"time_usec must be a whole number of microseconds >= 0, got {time_usec!r}")
    if not -1 <= int(quality) <= 100:
        raise ValueError(f"quality must be within [-1, 100], got {quality}")
    if not (math.isfinite(pitch_rad) and math.isfinite(roll_rad) and math.isfinite(yaw_rad)):
        raise ValueError("correction angles must be finite")


_ODOMETRY = mavlink.MAVLink_odometry_message
# the ODOMETRY payload in wire order (_ODOMETRY.unpacker's "<Qfff4fffffff21f21fBBBBb"): what
# changes per correction (time, position NaN, q), what never does (velocities and rates NaN,
# the covariances unknown, the frames, reset counter, estimator), the quality
_CORRECTION_HEAD = struct.Struct("<Qfff4f")
_CORRECTION_CONSTANT = struct.pack("<6f21f21fBBBB", *(_NAN,) * 6, *_UNKNOWN_COVARIANCE, *_UNKNOWN_COVARIANCE,
                                   mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE)
_QUALITY = struct.Struct("<b")
assert _CORRECTION_HEAD.size + len(_CORRECTION_CONSTANT) + _QUALITY.size == _ODOMETRY.unpacker.size


def correction_payload(
    time_usec: int,
    pitch_rad: float,
    roll_rad: float = 0.0,
    yaw_rad: float = 0.0,
    quality: int = CORRECTION_QUALITY_TRUSTED,
) -> bytes:
    """The payload of :func:`correction_message`'s ODOMETRY, packed as pymavlink packs it (the
    same checks, the same bytes), without building the message: frame it with
    ``MavlinkEndpoint.frame(mavlink.MAVLink_odometry_message, payload)``."""
    _check_correction(time_usec, pitch_rad, roll_rad, yaw_rad, quality)
    q = pitch_to_quaternion(pitch_rad, roll_rad, yaw_rad)
    return _CORRECTION_HEAD.pack(time_usec, _NAN, _NAN, _NAN, q[0], q[1], q[2], q[3]) + _CORRECTION_CONSTANT + _QUALITY.pack(int(quality))


class CorrectionFramer:
    """The daemon's answers framed for ``endpoint`` (a ``MavlinkEndpoint``) in one compiled call
    (:func:`~aftc_companion.io.sample_lane.correction_frame`): ``framer(time_usec, pitch_rad,
    roll_rad, yaw_rad, quality)`` is ``endpoint.frame(MAVLink_odometry_message,
    correction_payload(...))``, byte for byte, the same sequence number taken and the same
    signature, and refuses what it refuses with the same ValueError."""

    def __init__(self, endpoint) -> None:
        self._endpoint = endpoint
        size = _ODOMETRY.unpacker.size
        self._pay = np.zeros(256, dtype=np.uint8)  # 8-aligned: its float32 and uint64 views
        self._pay[:size] = np.frombuffer(correction_payload(0, 0.0), dtype=np.uint8)  # the constant fields
        self._views = (self._pay, self._pay.view(np.float32), self._pay.view(np.uint64), size)
        self._frame = np.zeros(lane.N_FRAME_BYTES, dtype=np.uint8)
        self._msg = (_ODOMETRY.id, _ODOMETRY.crc_extra)

    def __call__(self, time_usec: int, pitch_rad: float, roll_rad: float = 0.0, yaw_rad: float = 0.0, quality: int = CORRECTION_QUALITY_TRUSTED) -> bytes:
        ep = self._endpoint
        if not (
            type(time_usec) is int and 0 <= time_usec < _TIME_LIMIT and type(quality) is int and -1 <= quality <= 100
            and pitch_rad - pitch_rad == 0.0 and roll_rad - roll_rad == 0.0 and yaw_rad - yaw_rad == 0.0  # finite
        ):  # refused there as correction_payload refuses it, or framed there (a time from 2**63 on)
            return ep.frame(_ODOMETRY, correction_payload(time_usec, pitch_rad, roll_rad, yaw_rad, quality))
        n = lane.correction_frame(*self._views, self._frame, time_usec, float(pitch_rad), float(roll_rad), float(yaw_rad), quality, *ep.take_header(), *self._msg)
        if n < 0:  # the checks above are the kernel's: never
            raise RuntimeError("correction_frame refused a correction that correction_payload takes")
        return ep.signed(self._frame[:n].tobytes())


_TIME_LIMIT = 2**63  # the kernel's time is an int64


def decode_correction(msg: mavlink.MAVLink_odometry_message) -> Correction:
    """The vehicle's reading of an ODOMETRY correction; ValueError if it is unusable."""
    if msg.get_msgId() != mavlink.MAVLINK_MSG_ID_ODOMETRY:
        raise ValueError(f"expected ODOMETRY, got {msg.get_type()}")
    q = tuple(msg.q)
    if len(q) != 4 or not all(math.isfinite(v) for v in q):
        raise ValueError("ODOMETRY.q must be four finite numbers")
    pitch = quaternion_to_euler(q)[1]  # raises ValueError for a zero quaternion
    return Correction(time_usec=int(msg.time_usec), pitch_rad=pitch, quality=int(msg.quality))


def _field_index(msg_class: type[mavlink.MAVLink_message]) -> dict[str, int]:
    """Each field's position in the message's flat value tuple (its payload's unpack order; an
    array field's first element)."""
    index, i = {}, 0
    for name, n in zip(msg_class.ordered_fieldnames, msg_class.lengths):
        index[name] = i
        i += n
    return index


_ID_IMU, _ID_TARGET, _ID_CONTROL, _ID_ATTITUDE = SAMPLE_MESSAGE_IDS
#: each sample message's kind in the compiled assembler (its ids' order is SAMPLE_MESSAGE_IDS')
_KIND = {_ID_IMU: lane.K_IMU, _ID_TARGET: lane.K_TARGET, _ID_CONTROL: lane.K_CONTROL, _ID_ATTITUDE: lane.K_ATTITUDE}
_IMU_FIELDS = _field_index(mavlink.MAVLink_highres_imu_message)
_IMU_TIME, _IMU_ACC, _IMU_GYRO = _IMU_FIELDS["time_usec"], _IMU_FIELDS["xacc"], _IMU_FIELDS["xgyro"]
_ATT_FIELDS = _field_index(mavlink.MAVLink_attitude_message)
_ATT_TIME, _ATT_ANGLES, _ATT_RATES = _ATT_FIELDS["time_boot_ms"], _ATT_FIELDS["roll"], _ATT_FIELDS["rollspeed"]
_TGT_Q = _field_index(mavlink.MAVLink_attitude_target_message)["q"]
_CTL_FIELDS = _field_index(mavlink.MAVLink_actuator_control_target_message)
_CTL_CONTROLS, _CTL_GROUP = _CTL_FIELDS["controls"], _CTL_FIELDS["group_mlx"]
assert (_IMU_FIELDS["yacc"], _IMU_FIELDS["zacc"], _IMU_FIELDS["ygyro"], _IMU_FIELDS["zgyro"]) == (_IMU_ACC + 1, _IMU_ACC + 2, _IMU_GYRO + 1, _IMU_GYRO + 2)
assert (_ATT_FIELDS["pitch"], _ATT_FIELDS["yaw"], _ATT_FIELDS["pitchspeed"], _ATT_FIELDS["yawspeed"]) == (_ATT_ANGLES + 1, _ATT_ANGLES + 2, _ATT_RATES + 1, _ATT_RATES + 2)


def message_values(msg: mavlink.MAVLink_message) -> tuple:
    """A message's fields as the flat tuple its payload unpacks to (in the order of the class's
    ``ordered_fieldnames``, arrays spread out): what :mod:`.hot_frames` decodes a frame into, and
    what :meth:`SampleAssembler.add_values` takes."""
    if isinstance(msg, HotMessage):
        return msg.values
    out: list = []
    for name, n in zip(msg.ordered_fieldnames, msg.lengths):
        x = getattr(msg, name)
        if n > 1:
            out.extend(x)
        else:
            out.append(x)
    return tuple(out)


class SampleAssembler:
    """Companion side: one :class:`ImuSample` per ATTITUDE, joined causally with the latest
    HIGHRES_IMU, ATTITUDE_TARGET and ACTUATOR_CONTROL_TARGET.

    The attitude drives: every new ATTITUDE makes a sample of its angles and body rates
    (PX4 fills them from its attitude estimate and the angular velocity it flies on),
    joined with the newest value of each other stream received so far, if that value is
    not older than the stream's ``max_age_s`` against the attitude's time:

    - HIGHRES_IMU gives the accelerometer; when it is within one millisecond of the
      attitude's ``time_boot_ms`` (the estimate of that IMU sample; ATTITUDE carries whole
      milliseconds only) its ``time_usec`` becomes the sample time and its raw gyro the body
      rates (PX4 fills ATTITUDE's rates from a filtered angular velocity; measured on the
      real logs, the witness follows the estimate four to eighteen times closer on the raw
      gyro), else the body rates are ATTITUDE's;
    - ATTITUDE_TARGET gives the reference pitch, ACTUATOR_CONTROL_TARGET (group 0) the
      applied pitch moment;
    - a stream that is missing or too old leaves its fields NaN ("not streamed") and is
      counted in ``unjoined``.

    Nothing waits for a message that may never come (PX4 1.14 and later stream no
    ACTUATOR_CONTROL_TARGET), nothing needs the streams aligned (PX4 stamps the actuator
    topic 50-480 us after the gyro) or at one rate. The simulated vehicle sends ATTITUDE
    after the other messages of its step, so a lockstep run joins exactly its own step.

    Time is checked against the stream's own time line: a sample not newer than the last is
    counted in ``late`` and dropped; one more than ``restart_jump_s`` older (the autopilot's
    boot clock began again) or newer (a gap) than the last is off the time line, and is taken
    only once ``confirm_samples`` consecutive such samples agree with each other (each within
    ``restart_jump_s`` after the one before, with no sample of the old time line between
    them): then the assembler goes on from the new time and counts a ``restarts`` (back) or a
    ``jumps`` (ahead). Until then they are dropped and counted in ``off_timeline``: one forged
    or corrupted time stamp is an outlier, never a restart.

    Parameters
    ----------
    system_id, component_id : accept only messages from this source (None: any).
    imu_max_age_s, target_max_age_s, control_max_age_s : how old a joined value may be (s).
    restart_jump_s : how far the sample time must jump, back or ahead, to leave the time line (s).
    confirm_samples : consecutive samples that make a new time line (a restart or a jump).
    """

    def __init__(
        self,
        system_id: int | None = None,
        component_id: int | None = None,
        *,
        imu_max_age_s: float = 0.05,
        target_max_age_s: float = 0.25,
        control_max_age_s: float = 0.02,
        restart_jump_s: float = 1.0,
        confirm_samples: int = 3,
    ) -> None:
        for name, v in (("imu_max_age_s", imu_max_age_s), ("target_max_age_s", target_max_age_s), ("control_max_age_s", control_max_age_s), ("restart_jump_s", restart_jump_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        self.system_id = system_id
        self.component_id = component_id
        if not (isinstance(confirm_samples, int) and confirm_samples >= 1):
            raise ValueError(f"confirm_samples must be a whole number >= 1, got {confirm_samples!r}")
        self.restart_jump_s = restart_jump_s
        self.confirm_samples = confirm_samples
        #: the time (us) of the attitude just dropped as off the time line (its sender may await
        #: an answer for it), else None
        self.dropped_time_usec: int | None = None
        # the arithmetic is sample_lane.assemble's, on these arrays (the daemon's lane shares them)
        self.params = np.array([imu_max_age_s, target_max_age_s, control_max_age_s, restart_jump_s, float(confirm_samples), PITCH_MOMENT_SCALE_NM])
        self.counts = np.zeros(lane.N_COUNTS, dtype=np.int64)
        self.state = lane.new_state()
        self._v = np.zeros(8)
        #: what the compiled assembler left: a sample's fields (ImuSample's order), or a dropped attitude's
        self.out = np.zeros(lane.N_OUT)

    @property
    def samples(self) -> int:
        """Samples made."""
        return int(self.counts[lane.C_SAMPLES])

    @property
    def late(self) -> int:
        """Attitudes not newer than the last sample (dropped)."""
        return int(self.counts[lane.C_LATE])

    @property
    def restarts(self) -> int:
        """New time lines that began earlier (the autopilot's clock went back)."""
        return int(self.counts[lane.C_RESTARTS])

    @property
    def jumps(self) -> int:
        """New time lines that began later (the stream resumed after a gap)."""
        return int(self.counts[lane.C_JUMPS])

    @property
    def off_timeline(self) -> int:
        """Attitudes off the time line, not (yet) confirmed by the next ones (dropped)."""
        return int(self.counts[lane.C_OFF_TIMELINE])

    @property
    def unjoined(self) -> dict[str, int]:
        """Samples that lacked a stream (message name -> count), by the stream joined."""
        c = self.counts
        return {"HIGHRES_IMU": int(c[lane.C_UNJ_IMU]), "ATTITUDE_TARGET": int(c[lane.C_UNJ_TARGET]), "ACTUATOR_CONTROL_TARGET": int(c[lane.C_UNJ_CONTROL])}

    def add(self, msg: mavlink.MAVLink_message) -> ImuSample | None:
        """Take one message; returns the sample an ATTITUDE completes, or None."""
        self.dropped_time_usec = None
        mid = msg.get_msgId()
        if mid not in SAMPLE_MESSAGE_IDS:
            return None
        if self.system_id is not None and msg.get_srcSystem() != self.system_id:
            return None
        if self.component_id is not None and msg.get_srcComponent() != self.component_id:
            return None
        return self.add_values(mid, message_values(msg))

    def add_values(self, mid: int, v: tuple) -> ImuSample | None:
        """:meth:`add` of a sample message (``mid`` one of SAMPLE_MESSAGE_IDS) from the configured
        source, given as its flat field values (:func:`message_values`): the daemon's path, which
        has checked both already and holds the values as the frame unpacked them."""
        self.dropped_time_usec = None
        kind = _KIND[mid]
        x = self._v
        if kind == lane.K_ATTITUDE:
            x[:7] = v[_ATT_TIME], v[_ATT_ANGLES], v[_ATT_ANGLES + 1], v[_ATT_ANGLES + 2], v[_ATT_RATES], v[_ATT_RATES + 1], v[_ATT_RATES + 2]
        elif kind == lane.K_IMU:
            x[:7] = v[_IMU_TIME], v[_IMU_ACC], v[_IMU_ACC + 1], v[_IMU_ACC + 2], v[_IMU_GYRO], v[_IMU_GYRO + 1], v[_IMU_GYRO + 2]
        elif kind == lane.K_TARGET:
            x[:5] = v[0], v[_TGT_Q], v[_TGT_Q + 1], v[_TGT_Q + 2], v[_TGT_Q + 3]
        else:
            x[:3] = v[0], v[_CTL_GROUP], v[_CTL_CONTROLS + 1]
        return self.taken(lane.assemble(self.state, self.counts, self.params, kind, x, self.out))

    def taken(self, code: int) -> ImuSample | None:
        """What :func:`~aftc_companion.io.sample_lane.assemble` (or the lane) left in ``out``
        for its code: the sample made, or the time of the attitude dropped off the time line."""
        if code == lane.A_SAMPLE:
            return ImuSample(*self.out.tolist())
        if code == lane.A_DROPPED:
            t_s = float(self.out[0])
            self.dropped_time_usec = round(t_s * 1e6) if 0.0 <= t_s < 1.8e13 else None
        return None


class FlightPhase:
    """What the autopilot says of the flight: armed (HEARTBEAT ``base_mode``) and airborne
    (EXTENDED_SYS_STATE ``landed_state``); None while it has not said.

    Feed it every message from the autopilot; :meth:`add` returns True when the phase changed.
    """

    _AIRBORNE = {
        mavlink.MAV_LANDED_STATE_ON_GROUND: False,
        mavlink.MAV_LANDED_STATE_IN_AIR: True,
        mavlink.MAV_LANDED_STATE_TAKEOFF: True,
        mavlink.MAV_LANDED_STATE_LANDING: True,
    }

    def __init__(self, system_id: int | None = None, component_id: int | None = None) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.armed: bool | None = None
        self.airborne: bool | None = None

    def add(self, msg: mavlink.MAVLink_message) -> bool:
        mid = msg.get_msgId()
        if mid not in (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
            return False
        if self.system_id is not None and msg.get_srcSystem() != self.system_id:
            return False
        if self.component_id is not None and msg.get_srcComponent() != self.component_id:
            return False
        before = (self.armed, self.airborne)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        else:
            self.airborne = self._AIRBORNE.get(int(msg.landed_state))
        return (self.armed, self.airborne) != before
