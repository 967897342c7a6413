"""Typed samples between the vehicle and the companion core, and their wire precision.

The core consumes one :class:`ImuSample` per firmware step and answers with a
compensated pitch. Over MAVLink every value travels as float32 (ATTITUDE,
HIGHRES_IMU, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET) and the correction as
a float32 quaternion (ODOMETRY). :func:`quantize_sample` and
:func:`correction_roundtrip` apply exactly that precision, so an in-process
run that uses them sees the very numbers a MAVLink run sees: lockstep over UDP
and in process agree bit for bit.

Frames and units follow PX4 (FRD body, NED world, radians, seconds).
"""

from __future__ import annotations

import functools
import math
import operator
import struct
from dataclasses import dataclass, fields

import numpy as np

__all__ = [
    "ImuSample",
    "quantize_sample",
    "pitch_to_quaternion",
    "quaternion_to_euler",
    "quaternion_pitch",
    "correction_roundtrip",
    "PITCH_MOMENT_SCALE_NM",
    "REQUIRED_FIELDS",
    "PLAUSIBLE_LIMITS",
]

#: Fields every sample carries; the others may be NaN, "not streamed".
REQUIRED_FIELDS = frozenset({"time_s", "pitch_rad", "roll_rad", "yaw_rad", "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s"})

#: Physical bounds of each field: a value beyond them is no measurement (a MEMS gyro saturates
#: at 2000 deg/s = 35 rad/s, an accelerometer at 16 g); the diagnoser refuses such a sample.
PLAUSIBLE_LIMITS: dict[str, float] = {
    "time_s": 1e9,
    "pitch_rad": math.pi / 2 + 1e-6,
    "roll_rad": math.pi + 1e-6,
    "yaw_rad": 2 * math.pi + 1e-6,
    "gyro_x_rad_s": 35.0,
    "gyro_y_rad_s": 35.0,
    "gyro_z_rad_s": 35.0,
    "accel_x_m_s2": 160.0,
    "accel_y_m_s2": 160.0,
    "accel_z_m_s2": 160.0,
    "reference_pitch_rad": math.pi / 2 + 1e-6,
    "u_pitch_nm": 100.0,
    "reference_roll_rad": math.pi + 1e-6,
}

#: Full-scale pitch moment of ACTUATOR_CONTROL_TARGET.controls[1] (N m). The
#: shim publishes u / scale in [-1, 1]; the companion multiplies back.
#: 4 rotors at ~1100 rad/s give ~0.9 N m about the pitch axis on the assumed
#: frame, so 1 N m covers the whole authority.
PITCH_MOMENT_SCALE_NM = 1.0


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One firmware step as the companion sees it.

    Attributes
    ----------
    time_s : sample time since boot (s); the firmware step k is at k dt.
    pitch_rad, roll_rad, yaw_rad : measured attitude (ATTITUDE); the pitch may be faulty.
    gyro_x_rad_s, gyro_y_rad_s, gyro_z_rad_s : body rates (HIGHRES_IMU), FRD.
    accel_x_m_s2, accel_y_m_s2, accel_z_m_s2 : specific force (HIGHRES_IMU), FRD.
    reference_pitch_rad : attitude setpoint pitch (ATTITUDE_TARGET), the raw reference r.
    u_pitch_nm : pitch moment the firmware's LESO takes as applied (ACTUATOR_CONTROL_TARGET).
    reference_roll_rad : attitude setpoint roll (ATTITUDE_TARGET), NaN when not streamed.

    The time, the angles and the gyro are always there. The accelerometer, the reference
    and the applied moment are NaN when the autopilot does not stream them (PX4 1.14 and
    later stream no applied control; a log may lack the setpoint): :attr:`has_control`,
    :attr:`has_reference`, :attr:`has_accel` tell.
    """

    time_s: float
    pitch_rad: float
    roll_rad: float
    yaw_rad: float
    gyro_x_rad_s: float
    gyro_y_rad_s: float
    gyro_z_rad_s: float
    accel_x_m_s2: float
    accel_y_m_s2: float
    accel_z_m_s2: float
    reference_pitch_rad: float
    u_pitch_nm: float
    reference_roll_rad: float = math.nan

    def is_finite(self) -> bool:
        """True when every field is a finite number."""
        return all(math.isfinite(getattr(self, f.name)) for f in fields(self))

    def is_valid(self) -> bool:
        """True when the fields always present are finite and the optional ones are finite or
        NaN (not streamed); an infinity anywhere is invalid."""
        return self.refusal() is None

    def refusal(self) -> str | None:
        """Why the sample is no measurement, or None: ``not finite`` (a required field not
        finite, or an infinity anywhere), or ``<field> beyond its physical bound``
        (:data:`PLAUSIBLE_LIMITS`). One pass over the fields."""
        # fast path, one C-level pass: no field beyond its bound (an infinity is) and the
        # required ones (the first seven) not NaN: the loop below would find nothing either
        v = _GET_ALL(self)
        if not any(map(_GT, map(abs, v), _LIMIT_VALUES)):
            req = v[0] + v[1] + v[2] + v[3] + v[4] + v[5] + v[6]
            if req == req:
                return None
        for name, required, limit in _FIELD_KINDS:
            v = getattr(self, name)
            if v - v == 0.0:  # finite (inf - inf and nan - nan are nan)
                if abs(v) > limit:
                    return f"{name} beyond its physical bound"
            elif required or v == v:  # a required field, or an infinity
                return "not finite"
        return None

    def implausible(self) -> str | None:
        """The first field beyond its physical bound (:data:`PLAUSIBLE_LIMITS`), or None."""
        for name, limit in _LIMITS:
            if abs(getattr(self, name)) > limit:  # False for NaN
                return name
        return None

    @property
    def has_control(self) -> bool:
        """The applied pitch moment was streamed."""
        return math.isfinite(self.u_pitch_nm)

    @property
    def has_reference(self) -> bool:
        """The attitude setpoint was streamed."""
        return math.isfinite(self.reference_pitch_rad)

    @property
    def has_accel(self) -> bool:
        """The accelerometer was streamed."""
        return math.isfinite(self.accel_x_m_s2) and math.isfinite(self.accel_y_m_s2) and math.isfinite(self.accel_z_m_s2)


_F32_FORMATS: dict[int, struct.Struct] = {}
_FIELD_KINDS = tuple((f.name, f.name in REQUIRED_FIELDS, PLAUSIBLE_LIMITS[f.name]) for f in fields(ImuSample))
_LIMITS = tuple((f.name, PLAUSIBLE_LIMITS[f.name]) for f in fields(ImuSample))
_GET_ALL = operator.attrgetter(*(f.name for f in fields(ImuSample)))
_LIMIT_VALUES = tuple(PLAUSIBLE_LIMITS[f.name] for f in fields(ImuSample))
_GT = operator.gt
assert tuple(f.name for f in fields(ImuSample))[:7] == ("time_s", "pitch_rad", "roll_rad", "yaw_rad", "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s")
assert {f.name for f in fields(ImuSample)[:7]} == REQUIRED_FIELDS


def quantize_sample(s: ImuSample) -> ImuSample:
    """The sample as MAVLink carries it: float32 values, time in whole microseconds.

    The reference goes through its ATTITUDE_TARGET quaternion, the pitch
    moment through its normalised float32 field.
    """
    t_us = round(s.time_s * 1e6)
    v = _float32((s.pitch_rad, s.roll_rad, s.yaw_rad, s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s, s.accel_x_m_s2, s.accel_y_m_s2, s.accel_z_m_s2, s.u_pitch_nm / PITCH_MOMENT_SCALE_NM))
    ref = s.reference_pitch_rad
    if math.isfinite(ref):  # ATTITUDE_TARGET carries both (a roll not given is 0 on the wire)
        roll = s.reference_roll_rad
        reference, reference_roll = _wire_reference(ref, roll if math.isfinite(roll) else 0.0)
    else:
        reference = reference_roll = math.nan
    return ImuSample(t_us * 1e-6, *v[:9], reference, v[9] * PITCH_MOMENT_SCALE_NM, reference_roll)


@functools.lru_cache(maxsize=256)
def _wire_reference(reference_pitch_rad: float, reference_roll_rad: float = 0.0) -> tuple[float, float]:
    """The setpoint's pitch and roll through its float32 ATTITUDE_TARGET quaternion (a pure
    function of them, kept for the few setpoints a flight holds: the closed loop asks every step)."""
    roll, pitch, _ = quaternion_to_euler(pitch_to_quaternion(reference_pitch_rad, reference_roll_rad))
    return pitch, roll


def _float32(values: tuple[float, ...]) -> tuple[float, ...]:
    """Each value rounded to float32 (round to nearest even), as MAVLink carries it; a
    finite value beyond float32's range becomes an infinity, as numpy makes it."""
    fmt = _F32_FORMATS.get(len(values)) or _F32_FORMATS.setdefault(len(values), struct.Struct(f"<{len(values)}f"))
    try:
        return fmt.unpack(fmt.pack(*values))
    except OverflowError:
        return tuple(np.array(values, dtype=np.float32).tolist())


def pitch_to_quaternion(pitch_rad: float, roll_rad: float = 0.0, yaw_rad: float = 0.0) -> tuple[float, float, float, float]:
    """ZYX Euler angles to a float32 quaternion (w, x, y, z), as MAVLink stores it."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    q = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    return _float32(q)  # type: ignore[return-value]


def _unit(q) -> tuple[float, float, float, float]:
    """(w, x, y, z) as float64, divided by its norm; ValueError for a zero or non-finite one."""
    w, x, y, z = q
    w, x, y, z = float(w), float(x), float(y), float(z)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0 and math.isfinite(n)):
        raise ValueError("quaternion must be finite and non-zero")
    return w / n, x / n, y / n, z / n


def quaternion_to_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(w, x, y, z) to ZYX Euler angles (roll, pitch, yaw) in radians, in float64."""
    w, x, y, z = _unit(q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sinp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_pitch(q) -> float:
    """The pitch of :func:`quaternion_to_euler` alone (the same arithmetic, bit for bit), for
    the per-sample path, which needs no roll or yaw of the setpoint."""
    w, x, y, z = _unit(q)
    return math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))


def correction_roundtrip(pitch_rad: float, roll_rad: float = 0.0, yaw_rad: float = 0.0) -> float:
    """The compensated pitch as the firmware decodes it from the ODOMETRY quaternion."""
    return quaternion_pitch(pitch_to_quaternion(pitch_rad, roll_rad, yaw_rad))
