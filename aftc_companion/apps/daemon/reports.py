"""What the daemon tells the ground: STATUSTEXT of detections, NAMED_VALUE series, fault commands."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import sensor_words
from aftc_companion.io.mavlink_codec import mavlink

if TYPE_CHECKING:  # the reports need no diagnoser at import time (aftc --help stays light)
    from aftc_companion.core.diagnosis import Detection

__all__ = [
    "CORRECTION_QUALITY_FAILED",
    "IMU_SEVERITY",
    "NAME_CONF",
    "NAME_CORR",
    "NAME_IMU",
    "NAME_KIND",
    "NAME_MEAS",
    "NAME_SIZE",
    "ON_FAULT_COMMANDS",
    "RESTORED_SEVERITY",
    "STATUSTEXT_SEVERITY",
    "WITHDRAWN_SEVERITY",
    "detection_severity",
    "detection_text",
    "fault_command",
    "imu_fault_bit",
    "imu_fault_names",
    "statustext_messages",
]

#: ODOMETRY.quality of an answer the companion cannot stand behind: "fly on your own measurement".
CORRECTION_QUALITY_FAILED = -1

#: STATUSTEXT severity of a confirmed detection, by fault kind, chosen for what ground stations
#: surface: QGroundControl pops up EMERGENCY..ERROR (0-3) and only lists WARNING and below;
#: MAVProxy prints CRITICAL and above white on red, ERROR and WARNING on orange, NOTICE on
#: yellow, INFO on green. A confirmed fault that changes what the vehicle flies on is at least
#: ERROR (docs/mavlink.md, "Reporting to the ground", says why for each).
STATUSTEXT_SEVERITY: dict[FaultKind, int] = {
    FaultKind.STUCK: mavlink.MAV_SEVERITY_CRITICAL,  # a dead sensor: the pitch is now the gyro's alone, until it recovers
    FaultKind.HARD_OVER: mavlink.MAV_SEVERITY_ERROR,  # the vehicle now flies on a corrected pitch
    FaultKind.SLOW_VARYING: mavlink.MAV_SEVERITY_ERROR,  # the same, a gain
    FaultKind.OUTLIER: mavlink.MAV_SEVERITY_WARNING,  # a glitch, gated and gone: nothing changes after it
    FaultKind.NORMAL: mavlink.MAV_SEVERITY_NOTICE,  # back to normal: the vehicle flies on its own sensor again
    FaultKind.UNKNOWN: mavlink.MAV_SEVERITY_WARNING,  # something outside the fault model: look, nothing compensated
}
#: A confirmed fault withdrawn (identification found noise): the correction is undone, the
#: vehicle is back on its own sensor; listed, not popped up (it ends an ERROR already shown).
WITHDRAWN_SEVERITY = mavlink.MAV_SEVERITY_WARNING
#: A confirmed fault withdrawn before any correction for it was sent (a daemon that only
#: reports, or one withdrawn while the vehicle still flew on its measurement): nothing changed.
WITHDRAWN_UNFLOWN_SEVERITY = mavlink.MAV_SEVERITY_INFO
#: A compensation taken back after a restart in flight: the vehicle flies on a corrected pitch.
RESTORED_SEVERITY = mavlink.MAV_SEVERITY_ERROR

#: ``on_fault_command`` choices -> (command, params 1-7). ``hold`` uses PX4's custom
#: modes (main mode AUTO = 4, sub mode LOITER = 3), as QGroundControl sends it.
ON_FAULT_COMMANDS: dict[str, tuple[int, tuple[float, ...]] | None] = {
    "none": None,
    "land": (mavlink.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)),
    "rtl": (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0.0,) * 7),
    "hold": (mavlink.MAV_CMD_DO_SET_MODE, (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 3.0, 0.0, 0.0, 0.0, 0.0)),
}

_STATUSTEXT_CHUNK = 50
_NAMED_VALUE_NAME_MAX = 10


#: STATUSTEXT severity of an IMU channel's fault (the IMU vote): a failed gyro is what the rate
#: loop flies on, CRITICAL; an accelerometer's, ERROR (the estimator's tilt drifts); a glitch
#: or more noise, WARNING.
IMU_SEVERITY: dict[tuple[bool, FaultKind], int] = {
    **{(True, k): mavlink.MAV_SEVERITY_CRITICAL for k in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.STUCK, FaultKind.DRIFT)},
    **{(False, k): mavlink.MAV_SEVERITY_ERROR for k in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.STUCK, FaultKind.DRIFT)},
    **{(g, k): mavlink.MAV_SEVERITY_WARNING for g in (True, False) for k in (FaultKind.OUTLIER, FaultKind.NOISE, FaultKind.UNKNOWN)},
    **{(g, FaultKind.NORMAL): mavlink.MAV_SEVERITY_NOTICE for g in (True, False)},  # a failed channel back, as the pitch's "back to normal"
}


def _imu_text(det: Detection) -> str:
    """``AFTC: imu0 gyro_y hard_over 3.1 deg/s @12.007s`` (``imu? gyro_y`` where the vote cannot tell which IMU)."""
    who = sensor_words(det.sensor, det.imu)
    if det.kind is FaultKind.NORMAL:  # a failed channel recovered (the vote watches it again)
        return f"AFTC: {who} back to normal @{det.t_s:.3f}s"
    unit = "deg/s" if det.sensor.startswith("gyro") else "m/s^2"
    size, kind = det.size_est, det.kind
    if size is None or not math.isfinite(size):
        what = ""
    elif kind in (FaultKind.SLOW_VARYING, FaultKind.NOISE):
        what = f" x{size:.3g}"
    elif kind is FaultKind.DRIFT:
        what = f" {size:.3g} {unit}/s"
    else:
        what = f" {size:.3g} {unit}"
    return f"AFTC: {who} {kind.label}{what} @{det.t_s:.3f}s"


def detection_text(det: Detection) -> str:
    """The STATUSTEXT of a confirmed detection, e.g. ``AFTC: hard_over 2.04 deg @1.519s``, or of an
    IMU channel's, ``AFTC: imu0 gyro_y hard_over 3.1 deg/s @12.007s``."""
    if det.imu is not None or det.sensor not in ("pitch", "roll", "yaw"):
        return _imu_text(det)
    kind = det.kind
    if kind is FaultKind.NORMAL:
        if det.withdrawn is not None:
            return f"AFTC: {det.withdrawn.label} withdrawn, was noise @{det.t_s:.3f}s"
        return f"AFTC: back to normal @{det.t_s:.3f}s"
    if kind is FaultKind.UNKNOWN:
        return f"AFTC: unknown anomaly, not a sensor fault @{det.t_s:.3f}s"
    size = det.size_est
    if size is None or not math.isfinite(size):
        what = ""
    elif kind is FaultKind.SLOW_VARYING:
        what = f" x{size:.3f}"
    else:
        what = f" {size:.2f} deg"
    return f"AFTC: {kind.label}{what} @{det.t_s:.3f}s"


def detection_severity(det: Detection, *, compensated: bool = True) -> int:
    """The STATUSTEXT severity of a detection (:data:`STATUSTEXT_SEVERITY`); a withdrawal
    :data:`WITHDRAWN_SEVERITY`, or :data:`WITHDRAWN_UNFLOWN_SEVERITY` when no correction for
    the withdrawn fault was sent (not ``compensated``): nothing changed for the vehicle."""
    if det.kind is FaultKind.NORMAL and det.withdrawn is not None:
        return WITHDRAWN_SEVERITY if compensated else WITHDRAWN_UNFLOWN_SEVERITY
    if det.imu is not None or det.sensor not in ("pitch", "roll", "yaw"):
        return IMU_SEVERITY.get((det.sensor.startswith("gyro"), det.kind), mavlink.MAV_SEVERITY_WARNING)
    return STATUSTEXT_SEVERITY[det.kind]


def statustext_messages(severity: int, text: str, chunk_id: int) -> list[mavlink.MAVLink_statustext_message]:
    """STATUSTEXT chunks of ``text`` (50 characters each, MAVLink 2 ``id``/``chunk_seq``).

    A text of at most 50 characters is one message with id 0. A longer one
    gets ``chunk_id`` (1..65535) and chunks 0, 1, ...; when its length is a
    multiple of 50 an empty chunk ends it (a receiver waits for a chunk
    shorter than 50).
    """
    raw = text.encode("ascii", "replace")
    if len(raw) <= _STATUSTEXT_CHUNK:
        return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
    if not 1 <= chunk_id <= 0xFFFF:
        raise ValueError(f"chunk_id must be within [1, 65535], got {chunk_id}")
    parts = [raw[i : i + _STATUSTEXT_CHUNK] for i in range(0, len(raw), _STATUSTEXT_CHUNK)]
    if len(parts[-1]) == _STATUSTEXT_CHUNK:
        parts.append(b"")
    if len(parts) > 256:
        raise ValueError("text too long for 256 STATUSTEXT chunks")
    return [mavlink.MAVLink_statustext_message(severity, p, chunk_id, i) for i, p in enumerate(parts)]


def fault_command(name: str, target: tuple[int, int]) -> mavlink.MAVLink_command_long_message | None:
    """The COMMAND_LONG for an ``on_fault_command`` choice (None for ``none``)."""
    spec = ON_FAULT_COMMANDS[name]
    if spec is None:
        return None
    cmd, p = spec
    return mavlink.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p)


def _named_value_name(name: str) -> bytes:
    raw = name.encode("ascii")
    if len(raw) > _NAMED_VALUE_NAME_MAX:
        raise ValueError(f"NAMED_VALUE names have at most 10 characters, got {name!r}")
    return raw


NAME_KIND = _named_value_name("aftc_kind")
NAME_SIZE = _named_value_name("aftc_size")
NAME_CONF = _named_value_name("aftc_conf")
NAME_MEAS = _named_value_name("aftc_meas")  # the sample's measured pitch (deg)
NAME_CORR = _named_value_name("aftc_corr")  # the corrected pitch for it (deg; NaN: the diagnoser gave none)
NAME_IMU = _named_value_name("aftc_imu")  # the IMU channels with a confirmed fault: imu_fault_bit's mask


def imu_fault_bit(imu: int | None, channel: int) -> int:
    """The bit of ``aftc_imu`` for IMU channel ``channel`` (0-5: gyro x y z, accel x y z) of IMU
    ``imu`` (0-2): 6 x imu + channel; of an IMU unknown (the vote of two IMUs): 18 + channel."""
    return 1 << ((18 if imu is None else 6 * imu) + channel)


def imu_fault_names(mask: int) -> list[str]:
    """The channels of an ``aftc_imu`` mask, e.g. ["imu0 gyro_y", "imu? accel_z"]."""
    from aftc_companion.core.faults import IMU_CHANNELS

    return [f"imu{'?' if b >= 18 else b // 6} {IMU_CHANNELS[b % 6]}" for b in range(24) if mask >> b & 1]
