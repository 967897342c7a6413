"""Flight logs as the MAVLink a PX4 streams to its companion: PX4 ULog (pyulog) and ``.tlog``.

:func:`read_flight_log` reads a log into the time-ordered messages that the daemon would have
received beside that vehicle, on the log's clock (seconds from the start of the log):

==============================  ======================================================
ULog topic (PX4 1.12 to current)  message
==============================  ======================================================
vehicle_attitude                  ATTITUDE: Euler angles of ``q``, body rates from the
                                  newest vehicle_angular_velocity (else sensor_combined's
                                  gyro); ``time_boot_ms`` from ``timestamp`` (PX4's stream)
sensor_combined                   HIGHRES_IMU: gyro and accelerometer, ``time_usec`` =
                                  ``timestamp`` (the sample time)
vehicle_attitude_setpoint         ATTITUDE_TARGET: ``q_d`` (else roll/pitch/yaw_body)
actuator_controls_0 /             ACTUATOR_CONTROL_TARGET group 0: the pitch control
vehicle_torque_setpoint           (``control[1]`` / ``xyz[1]``), where the log has it
vehicle_status                    HEARTBEAT: MAV_MODE_FLAG_SAFETY_ARMED while armed
vehicle_land_detected             EXTENDED_SYS_STATE: landed state on ground / in air
==============================  ======================================================

A ``.tlog`` (pymavlink's telemetry log) already holds those messages: HIGHRES_IMU or
SCALED_IMU, ATTITUDE, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET, HEARTBEAT and
EXTENDED_SYS_STATE of the autopilot (component 1) are taken as they are, on the clock of
their own time stamps. Where a ``timestamp_sample`` is missing the ``timestamp`` stands in;
records stamped before the log's start (PX4 logs some topics' last state first) are placed
at its start.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aftc_companion.core.faults import FaultSpec
from aftc_companion.core.samples import pitch_to_quaternion, quaternion_to_euler
from aftc_companion.io.mavlink_codec import mavlink, scaled_imu_si
from aftc_companion.io.reestimation import ImuSeries, logged_imu_message

__all__ = ["FlightLog", "FlightLogError", "read_flight_log", "inject_faults"]

_ARMING_STATE_ARMED = 2  # PX4 vehicle_status.arming_state
_ATTITUDE_DELAY_S = 0.0003  # a streamed ATTITUDE's stamp is its publication, about 0.3 ms after its IMU sample


class FlightLogError(ValueError):
    """A log cannot be read, or lacks what a replay needs; the message is one line."""


@dataclass
class FlightLog:
    """A flight log as timed MAVLink messages (see the module docstring)."""

    path: Path
    format: str  # "ulog" or "tlog"
    messages: list[tuple[float, mavlink.MAVLink_message]] = field(repr=False)
    duration_s: float
    attitude_rate_hz: float
    imu_rate_hz: float | None
    setpoint_rate_hz: float | None
    control_rate_hz: float | None
    software: str | None = None
    hardware: str | None = None
    #: the IMU and what an estimator needs, for a re-estimation (:mod:`aftc_companion.io.reestimation`)
    imu_series: ImuSeries | None = field(default=None, repr=False)
    reestimated: bool = False  # the attitude was re-estimated from the (faulted) IMU
    scaled_imus: int = 0  # a tlog's IMU streams, SCALED_IMU, _IMU2, _IMU3: with two or more the IMU vote takes them

    def to_json(self) -> dict:
        return {
            "log": str(self.path),
            "format": self.format,
            "duration_s": self.duration_s,
            "attitude_rate_hz": self.attitude_rate_hz,
            "imu_rate_hz": self.imu_rate_hz,
            "setpoint_rate_hz": self.setpoint_rate_hz,
            "control_rate_hz": self.control_rate_hz,
            "software": self.software,
            "hardware": self.hardware,
            "reestimated": self.reestimated,
        }


def _rate(times: np.ndarray) -> float | None:
    if times.size < 2:
        return None
    dt = np.diff(np.sort(times))
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if dt.size else None


def read_flight_log(path: str | os.PathLike[str]) -> FlightLog:
    """Read a PX4 ULog (``.ulg``) or a MAVLink telemetry log (``.tlog``)."""
    path = Path(path)
    if not path.is_file():
        raise FlightLogError(f"no such log: {path}")
    suffix = path.suffix.lower()
    if suffix == ".ulg":
        return _read_ulog(path)
    if suffix == ".tlog":
        return _read_tlog(path)
    raise FlightLogError(f"{path}: unknown log format (expected .ulg or .tlog)")


# --- ULog ------------------------------------------------------------------------------


def _topic(ulog, name: str) -> dict[str, np.ndarray] | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def _seconds(stamps_us: np.ndarray, start_us: int) -> np.ndarray:
    """Log-clock seconds; stamps before the start (or wrapped negatives) go to 0."""
    s = stamps_us.astype(np.int64) - np.int64(start_us)
    return np.maximum(s, 0).astype(np.float64) * 1e-6


def _sample_times(data: dict[str, np.ndarray], start_us: int) -> np.ndarray:
    return _seconds(data["timestamp_sample"] if "timestamp_sample" in data else data["timestamp"], start_us)


def _latest(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The newest value at or before each time in ``at`` (the first value before any)."""
    idx = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 1)
    return values[idx]


def _read_ulog(path: Path) -> FlightLog:
    try:
        from pyulog import ULog
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise FlightLogError(f"reading a ULog needs pyulog: {exc}") from None
    try:
        with open(path, "rb") as fh:  # pyulog leaves a file it opened itself open when it fails
            ulog = ULog(fh)
    except Exception as exc:  # pyulog raises plain exceptions on corrupt files
        raise FlightLogError(f"{path}: not a readable ULog ({exc})") from None
    start = int(ulog.start_timestamp)
    att = _topic(ulog, "vehicle_attitude")
    if att is None or len(att["timestamp"]) < 2:
        raise FlightLogError(f"{path}: no vehicle_attitude topic: nothing to diagnose")
    msgs: list[tuple[float, mavlink.MAVLink_message]] = []

    t_pub = _seconds(att["timestamp"], start)
    q = np.column_stack([att[f"q[{i}]"] for i in range(4)]).astype(np.float64)
    rates_src = _topic(ulog, "vehicle_angular_velocity")
    combined = _topic(ulog, "sensor_combined")
    if rates_src is not None:
        rt = _sample_times(rates_src, start)
        rates = np.column_stack([rates_src[f"xyz[{i}]"] for i in range(3)])
    elif combined is not None:
        rt = _seconds(combined["timestamp"], start)
        rates = np.column_stack([combined[f"gyro_rad[{i}]"] for i in range(3)])
    else:
        raise FlightLogError(f"{path}: neither vehicle_angular_velocity nor sensor_combined: no gyro")
    t_att = _sample_times(att, start)
    w = _latest(rt, rates, t_att)
    for k in range(t_pub.size):
        try:
            roll, pitch, yaw = quaternion_to_euler(tuple(q[k]))
        except ValueError:
            continue  # a zero quaternion: nothing to send
        m = mavlink.MAVLink_attitude_message(int(round(t_pub[k] * 1e6)) // 1000, roll, pitch, yaw, float(w[k, 0]), float(w[k, 1]), float(w[k, 2]))
        msgs.append((t_pub[k], m))

    imu_rate = None
    series = None
    if combined is not None:
        tc = _seconds(combined["timestamp"], start)
        imu_rate = _rate(tc)
        g = np.column_stack([combined[f"gyro_rad[{i}]"] for i in range(3)])
        a = np.column_stack([combined[f"accelerometer_m_s2[{i}]"] for i in range(3)])
        series = _ulog_series(ulog, start, tc, g, a, combined, t_att, q)
        for k in range(tc.size):
            msgs.append((tc[k], logged_imu_message(int(round(tc[k] * 1e6)), a[k], g[k])))

    sp_rate = None
    sp = _topic(ulog, "vehicle_attitude_setpoint")
    if sp is not None:
        ts = _seconds(sp["timestamp"], start)
        sp_rate = _rate(ts)
        for k in range(ts.size):
            if "q_d[0]" in sp:
                qd = tuple(float(sp[f"q_d[{i}]"][k]) for i in range(4))
            else:
                qd = pitch_to_quaternion(float(sp["pitch_body"][k]), float(sp["roll_body"][k]), float(sp["yaw_body"][k]))
            if not all(math.isfinite(v) for v in qd) or sum(v * v for v in qd) == 0.0:
                continue
            m = mavlink.MAVLink_attitude_target_message(int(round(ts[k] * 1e6)) // 1000, 0x47, qd, math.nan, math.nan, math.nan, math.nan)
            msgs.append((ts[k], m))

    ctl_rate = None
    for name, field_name in (("actuator_controls_0", "control[1]"), ("vehicle_torque_setpoint", "xyz[1]")):
        ctl = _topic(ulog, name)
        if ctl is None or field_name not in ctl:
            continue
        tk = _seconds(ctl["timestamp"], start)
        ctl_rate = _rate(tk)
        for k in range(tk.size):
            controls = [math.nan] * 8
            controls[1] = float(ctl[field_name][k])
            msgs.append((tk[k], mavlink.MAVLink_actuator_control_target_message(int(round(tk[k] * 1e6)), 0, controls)))
        break

    status = _topic(ulog, "vehicle_status")
    if status is not None:
        tv = _seconds(status["timestamp"], start)
        for k in range(tv.size):
            armed = int(status["arming_state"][k]) == _ARMING_STATE_ARMED
            base = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
            msgs.append((tv[k], mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, 0, mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY, 3)))
    land = _topic(ulog, "vehicle_land_detected")
    if land is not None:
        tl = _seconds(land["timestamp"], start)
        for k in range(tl.size):
            state = mavlink.MAV_LANDED_STATE_ON_GROUND if bool(land["landed"][k]) else mavlink.MAV_LANDED_STATE_IN_AIR
            msgs.append((tl[k], mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, state)))

    # stable: within one instant the attitude, added first, must come last (it is the estimate
    # of the IMU sample stamped with the same time, and the assembler joins what came before)
    n_att = sum(1 for _, m in msgs if m.get_msgId() == mavlink.MAVLINK_MSG_ID_ATTITUDE)
    msgs = msgs[n_att:] + msgs[:n_att]
    msgs.sort(key=lambda e: e[0])
    info = ulog.msg_info_dict
    return FlightLog(
        path=path,
        format="ulog",
        messages=msgs,
        duration_s=(int(ulog.last_timestamp) - start) * 1e-6,
        attitude_rate_hz=_rate(t_att) or 0.0,
        imu_rate_hz=imu_rate,
        setpoint_rate_hz=sp_rate,
        control_rate_hz=ctl_rate,
        software=_px4_version(info.get("ver_sw_release")),
        hardware=info.get("ver_hw"),
        imu_series=series,
    )


def _ulog_series(ulog, start: int, tc: np.ndarray, g: np.ndarray, a: np.ndarray, combined: dict, t_att: np.ndarray, q: np.ndarray) -> ImuSeries:
    """sensor_combined with the logged attitude and EKF2's biases at each sample."""
    dt = combined["gyro_integral_dt"].astype(np.float64) * 1e-6 if "gyro_integral_dt" in combined else None
    bias = _topic(ulog, "estimator_sensor_bias")
    gyro_bias = accel_bias = None
    if bias is not None and "gyro_bias[0]" in bias:
        tb = _seconds(bias["timestamp"], start)
        gyro_bias = _latest(tb, np.column_stack([bias[f"gyro_bias[{i}]"] for i in range(3)]).astype(np.float64), tc)
        if "accel_bias[0]" in bias:
            accel_bias = _latest(tb, np.column_stack([bias[f"accel_bias[{i}]"] for i in range(3)]).astype(np.float64), tc)
    return ImuSeries.build(tc, g, a, t_att, q, dt_s=dt, gyro_bias=gyro_bias, accel_bias=accel_bias)


def _px4_version(release) -> str | None:
    """PX4's ``ver_sw_release`` (0xMMmmpptt) as ``v1.12.3``."""
    if not isinstance(release, int) or release <= 0:
        return None
    return f"v{(release >> 24) & 0xFF}.{(release >> 16) & 0xFF}.{(release >> 8) & 0xFF}"


# --- tlog ------------------------------------------------------------------------------

_TLOG_TYPES = ("ATTITUDE", "HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "HEARTBEAT", "EXTENDED_SYS_STATE")


def _read_tlog(path: Path) -> FlightLog:
    os.environ.setdefault("MAVLINK20", "1")  # mavutil picks its dialect from the environment
    from pymavlink import mavutil

    try:
        conn = mavutil.mavlink_connection(str(path), dialect="common")
    except Exception as exc:
        raise FlightLogError(f"{path}: not a readable tlog ({exc})") from None
    raw: list[mavlink.MAVLink_message] = []
    try:
        while True:
            m = conn.recv_match(type=list(_TLOG_TYPES))
            if m is None:
                break
            if m.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
                continue
            raw.append(m)
    finally:
        conn.close()
    def stamp(m) -> float:
        if hasattr(m, "time_usec"):
            return m.time_usec * 1e-6
        if hasattr(m, "time_boot_ms"):
            return m.time_boot_ms * 1e-3
        return math.nan
    stamped = [(stamp(m), m) for m in raw]
    att_t = np.array([t for t, m in stamped if m.get_type() == "ATTITUDE"])
    if att_t.size < 2:
        raise FlightLogError(f"{path}: no ATTITUDE from the autopilot (component 1): nothing to diagnose")
    t0 = float(att_t.min())
    msgs: list[tuple[float, mavlink.MAVLink_message]] = []
    last_t = t0
    # without HIGHRES_IMU the samples take SCALED_IMU's (converted); SCALED_IMU/2/3 stay as
    # they are too, for the IMU vote (a daemon's tlog holds all of them)
    scaled_as_highres = not any(m.get_type() == "HIGHRES_IMU" for _, m in stamped)
    for t, m in stamped:  # messages without a stamp take the time of the one before
        if math.isfinite(t):
            last_t = t
        if scaled_as_highres and m.get_type() == "SCALED_IMU":
            gyro, accel = scaled_imu_si((m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro))
            msgs.append((max(0.0, last_t - t0), mavlink.MAVLink_highres_imu_message(
                int(m.time_boot_ms) * 1000, *accel, *gyro, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0,
            )))
        msgs.append((max(0.0, last_t - t0), m))
    _shift_tlog_clock(msgs, t0)
    kinds = {}
    for t, m in msgs:
        kinds.setdefault(m.get_type(), []).append(t)
    rate = lambda name: _rate(np.array(kinds[name])) if name in kinds else None  # noqa: E731
    return FlightLog(
        path=path,
        format="tlog",
        messages=msgs,
        duration_s=float(msgs[-1][0]) if msgs else 0.0,
        attitude_rate_hz=rate("ATTITUDE") or 0.0,
        imu_rate_hz=rate("HIGHRES_IMU"),
        setpoint_rate_hz=rate("ATTITUDE_TARGET"),
        control_rate_hz=rate("ACTUATOR_CONTROL_TARGET"),
        imu_series=_tlog_series(msgs),
        scaled_imus=sum(1 for name in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3") if name in kinds),
    )


def _tlog_series(msgs: list[tuple[float, mavlink.MAVLink_message]]) -> ImuSeries | None:
    """HIGHRES_IMU (or SCALED_IMU, converted) with the streamed attitude; no biases, no motion acceleration (a tlog has neither)."""
    imu = [(t, m) for t, m in msgs if m.get_type() == "HIGHRES_IMU"]
    att = [(t, m) for t, m in msgs if m.get_type() == "ATTITUDE"]
    if len(imu) < 2 or not att:
        return None
    return ImuSeries.build(
        [t for t, _ in imu],
        [(m.xgyro, m.ygyro, m.zgyro) for _, m in imu],
        [(m.xacc, m.yacc, m.zacc) for _, m in imu],
        [t - _ATTITUDE_DELAY_S for t, _ in att],
        [pitch_to_quaternion(m.pitch, m.roll, m.yaw) for _, m in att],
    )


def _shift_tlog_clock(msgs: list[tuple[float, mavlink.MAVLink_message]], t0: float) -> None:
    """Put every stamped message on the log clock (seconds from the first ATTITUDE)."""
    for t, m in msgs:
        if hasattr(m, "time_usec"):
            m.time_usec = max(0, int(round(m.time_usec - t0 * 1e6)))
        elif hasattr(m, "time_boot_ms"):
            m.time_boot_ms = max(0, int(round(m.time_boot_ms - t0 * 1e3)))
    msgs.sort(key=lambda e: e[0])


# --- fault injection -------------------------------------------------------------------


def inject_faults(log: FlightLog, faults: Sequence[FaultSpec]) -> int:
    """Add attitude-output faults (Eq. 14) to the log's ATTITUDE, in place, at its own rate.

    Each fault acts on the angle it names (pitch, roll or yaw): from its onset every sample of
    that angle is biased, scaled or held; an outlier is one sample. Returns the number of
    messages changed. A fault of an IMU channel is refused here: it must reach the attitude
    through a re-run of the estimator on the faulty IMU, not as an edit of the logged attitude.
    """
    on_imu = [f for f in faults if f.on_imu]
    if on_imu:
        raise FlightLogError(f"{on_imu[0].text()}: a fault of an IMU channel acts through the estimator; inject_faults edits the logged attitude only")
    changed = 0
    held: dict[int, float] = {}
    spiked: set[int] = set()
    ordered = sorted(faults, key=lambda f: f.t_s)
    for _, m in log.messages:
        if m.get_type() != "ATTITUDE":
            continue
        t = m.time_boot_ms * 1e-3
        before = (m.roll, m.pitch, m.yaw)
        for i, f in enumerate(ordered):
            if t + 1e-9 < f.t_s:
                continue
            y = float(getattr(m, f.sensor))
            if f.kind.label == "hard_over":
                y = y + f.value
            elif f.kind.label == "slow_varying":
                y = y * f.value
            elif f.kind.label == "stuck":
                held.setdefault(i, y if f.value is None else f.value)
                y = held[i]
            elif f.kind.label == "outlier":
                if i in spiked:
                    continue
                spiked.add(i)
                y = y + f.value
            setattr(m, f.sensor, y)
        if (m.roll, m.pitch, m.yaw) != before:
            changed += 1
    return changed
