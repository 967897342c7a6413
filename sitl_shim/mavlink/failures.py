"""Faults over MAVLink: MAV_CMD_INJECT_FAILURE's mapping, and the faults a run went through.

:func:`fault_from_failure` maps the command's parameters to actions (``docs/mavlink.md``,
"Fault injection"):

- **FAILURE_UNIT_SENSOR_GYRO, FAILURE_UNIT_SENSOR_ACCEL**: an IMU's gyro or accelerometer, as
  PX4 does (param3 the instance, 1 to 3 for IMU 0 to 2, 0 for every IMU). OK, OFF and STUCK as
  PX4's SITL implements them (clear; no more data, which PX4's validator times out; every axis
  held); WRONG, SLOW, GARBAGE and INTERMITTENT, which PX4 leaves UNSUPPORTED, as our kinds
  (hard_over, drift, noise, outlier) with param4 the size and param5 the axis (0 all, 1-3 x-z).
- **FAILURE_UNIT_SENSOR_VIO**: the attitude output (our mapping: VIO is the one unit that
  stands for an attitude estimate; param3 1 or 0 pitch, 2 roll, 3 yaw), the paper's faults.

:class:`FaultInjector` applies accepted commands to the :class:`sitl_shim.vehicle.Vehicle` at
the start of the next step, announces every fault (scripted ones at their onset) by
STATUSTEXT, and keeps the history of what was injected for the summary JSON. It also hands an
IMU's priority parameters (CAL_GYROn_PRIO, CAL_ACCn_PRIO) to the vehicle, which applies them as
PX4's VehicleIMU does in flight (:meth:`sitl_shim.vehicle.Vehicle.set_imu_priority`; docs/px4.md,
"Disabling an IMU in flight"), and records the IMUs they stop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import ATTITUDE_SENSORS, FaultSpec
from aftc_companion.io.mavlink_codec import mavlink
from sitl_shim.mavlink.config import param_int
from sitl_shim.vehicle import MAX_FAULTS, Vehicle, onset_step

__all__ = [
    "FAILURE_UNIT_ATTITUDE",
    "DEFAULT_FAULT_SIZES",
    "DEFAULT_IMU_FAULT_SIZES",
    "ClearFaults",
    "ImuOff",
    "fault_from_failure",
    "fault_text",
    "InjectedFault",
    "FaultInjector",
]

log = logging.getLogger(__name__)

#: The failure unit that stands for the attitude output (ATTITUDE): ours, not PX4's (PX4 has no
#: fault of its estimate's output to inject); VIO is MAVLink's one unit of an attitude estimate.
FAILURE_UNIT_ATTITUDE = mavlink.FAILURE_UNIT_SENSOR_VIO
_IMU_UNITS = {mavlink.FAILURE_UNIT_SENSOR_GYRO: "gyro", mavlink.FAILURE_UNIT_SENSOR_ACCEL: "accel"}
_ATTITUDE_INSTANCES = {0: "pitch", 1: "pitch", 2: "roll", 3: "yaw"}
_ATTITUDE_KINDS = {
    mavlink.FAILURE_TYPE_WRONG: FaultKind.HARD_OVER,
    mavlink.FAILURE_TYPE_STUCK: FaultKind.STUCK,
    mavlink.FAILURE_TYPE_SLOW: FaultKind.SLOW_VARYING,
    mavlink.FAILURE_TYPE_GARBAGE: FaultKind.OUTLIER,
}
_IMU_KINDS = {
    mavlink.FAILURE_TYPE_WRONG: FaultKind.HARD_OVER,
    mavlink.FAILURE_TYPE_STUCK: FaultKind.STUCK,
    mavlink.FAILURE_TYPE_SLOW: FaultKind.DRIFT,
    mavlink.FAILURE_TYPE_GARBAGE: FaultKind.NOISE,
    mavlink.FAILURE_TYPE_INTERMITTENT: FaultKind.OUTLIER,
}
#: Size of an injected attitude fault when param4 is 0 or NaN (display units; None = stuck holds theta(t_f)).
DEFAULT_FAULT_SIZES: dict[FaultKind, float | None] = {
    FaultKind.HARD_OVER: 2.0,
    FaultKind.STUCK: None,
    FaultKind.SLOW_VARYING: 0.94,
    FaultKind.OUTLIER: 40.0,
}
#: Size of an injected IMU fault when param4 is 0 or NaN, by sensor (deg/s or m/s^2, per s for a
#: drift, a gain for noise): the gyro's hard-over is the 20 deg/s at which PX4's EKF2 selector
#: isolates a gyro of three (docs/px4.md).
DEFAULT_IMU_FAULT_SIZES: dict[str, dict[FaultKind, float | None]] = {
    "gyro": {FaultKind.HARD_OVER: 20.0, FaultKind.STUCK: None, FaultKind.DRIFT: 1.0, FaultKind.NOISE: 20.0, FaultKind.OUTLIER: 200.0},
    "accel": {FaultKind.HARD_OVER: 1.5, FaultKind.STUCK: None, FaultKind.DRIFT: 0.1, FaultKind.NOISE: 20.0, FaultKind.OUTLIER: 30.0},
}


@dataclass(frozen=True)
class ClearFaults:
    """FAILURE_TYPE_OK: clear the faults of ``sensors`` ((sensor, imu) pairs; None: every fault) and turn ``imus_on`` on again."""

    sensors: frozenset[tuple[str, int | None]] | None = None
    imus_on: tuple[tuple[int, str], ...] = ()  # (IMU, "gyro" | "accel")


@dataclass(frozen=True)
class ImuOff:
    """FAILURE_TYPE_OFF on an IMU unit: ``sensor`` of each IMU in ``imus`` gives no more data."""

    sensor: Literal["gyro", "accel"]
    imus: tuple[int, ...]


Action = FaultSpec | ClearFaults | ImuOff


def fault_from_failure(failure_unit: float, failure_type: float, instance: float, size: float, axis: float = 0.0, imus: int = 3) -> tuple[int, tuple[Action, ...]]:
    """Map MAV_CMD_INJECT_FAILURE's params to (MAV_RESULT, actions); no action unless ACCEPTED.

    A FaultSpec's ``t_s`` is set when applied. ``size`` (param4) is in display units (deg,
    deg/s, m/s^2, per s for a drift, or the gain); 0 or NaN means the default
    (:data:`DEFAULT_FAULT_SIZES`, :data:`DEFAULT_IMU_FAULT_SIZES`). ``axis`` (param5) picks an
    IMU fault's axis (0: all three); ``imus`` is the vehicle's IMU count (an instance beyond it
    is DENIED, where PX4 accepts it and does nothing).
    """
    unit, ftype, inst, ax = param_int(failure_unit), param_int(failure_type), param_int(instance), param_int(axis if math.isfinite(axis) else 0.0)
    if unit is None or ftype is None or inst is None or ax is None:
        return mavlink.MAV_RESULT_DENIED, ()
    if unit == FAILURE_UNIT_ATTITUDE:
        return _attitude_failure(ftype, inst, size)
    sensor = _IMU_UNITS.get(unit)
    if sensor is None:
        return mavlink.MAV_RESULT_UNSUPPORTED, ()
    if not 0 <= inst <= imus or not 0 <= ax <= 3:
        return mavlink.MAV_RESULT_DENIED, ()
    targets = tuple(range(imus)) if inst == 0 else (inst - 1,)
    channels = tuple(f"{sensor}_{a}" for a in ("xyz" if ax == 0 else "xyz"[ax - 1]))
    if ftype == mavlink.FAILURE_TYPE_OK:
        all_channels = tuple(f"{sensor}_{a}" for a in "xyz")
        return mavlink.MAV_RESULT_ACCEPTED, (ClearFaults(frozenset((c, i) for c in all_channels for i in targets), tuple((i, sensor) for i in targets)),)
    if ftype == mavlink.FAILURE_TYPE_OFF:
        return mavlink.MAV_RESULT_ACCEPTED, (ImuOff(sensor, targets),)  # type: ignore[arg-type]
    kind = _IMU_KINDS.get(ftype)
    if kind is None:
        return mavlink.MAV_RESULT_UNSUPPORTED, ()
    value = DEFAULT_IMU_FAULT_SIZES[sensor][kind] if (math.isnan(size) or size == 0.0) else float(size)
    try:
        return mavlink.MAV_RESULT_ACCEPTED, tuple(FaultSpec.from_display(kind, value, 0.0, sensor=c, imu=i) for i in targets for c in channels)
    except ValueError:
        return mavlink.MAV_RESULT_DENIED, ()


def _attitude_failure(ftype: int, inst: int, size: float) -> tuple[int, tuple[Action, ...]]:
    sensor = _ATTITUDE_INSTANCES.get(inst)
    if sensor is None:
        return mavlink.MAV_RESULT_DENIED, ()
    if ftype == mavlink.FAILURE_TYPE_OK:
        angles = ATTITUDE_SENSORS if inst == 0 else (sensor,)
        return mavlink.MAV_RESULT_ACCEPTED, (ClearFaults(frozenset((a, None) for a in angles)),)
    kind = _ATTITUDE_KINDS.get(ftype)
    if kind is None:
        return mavlink.MAV_RESULT_UNSUPPORTED, ()
    value = DEFAULT_FAULT_SIZES[kind] if (math.isnan(size) or size == 0.0) else float(size)
    try:
        return mavlink.MAV_RESULT_ACCEPTED, (FaultSpec.from_display(kind, value, 0.0, sensor=sensor),)
    except ValueError:
        return mavlink.MAV_RESULT_DENIED, ()


def fault_text(spec: FaultSpec, t_s: float) -> str:
    """The STATUSTEXT announcing ``spec`` at ``t_s``, e.g. ``Pitch fault: hard_over 2 deg @ 1.177 s``.

    Other sensors name themselves: ``imu0.gyro_y fault: drift 0.5 deg/s/s @ 3.000 s``.
    """
    size = spec.display_size()
    if size is None:
        what = "hold"
    elif spec.unit == "gain":
        what = f"x{size:g}"
    else:
        what = f"{size:g} {spec.unit}"
    who = "Pitch" if spec.sensor == "pitch" else spec.sensor.capitalize() if not spec.on_imu else f"imu{spec.imu}.{spec.sensor}"
    return f"{who} fault: {spec.kind.label} {what} @ {t_s:.3f} s"[:50]


@dataclass(frozen=True)
class InjectedFault:
    """One fault a run went through: the spec (``t_s`` its onset), where it came from, and when it was cleared."""

    spec: FaultSpec
    source: Literal["scripted", "command"]  # --fault, or MAV_CMD_INJECT_FAILURE
    cleared_t_s: float | None = None  # FAILURE_TYPE_OK; None: active to the end

    def to_json(self) -> dict:
        """``{kind, size, t_s, sensor, imu, unit, source, cleared_t_s}``; size in the display unit ``unit`` (None = stuck hold)."""
        return {**self.spec.to_json(), "unit": self.spec.unit, "source": self.source, "cleared_t_s": self.cleared_t_s}


class FaultInjector:
    """Faults of one run of ``vehicle``: commanded ones queued for the next step, every one announced and kept.

    Call :meth:`begin_step` before the step's sense (it applies what was accepted since),
    then :meth:`announcements` with the step index (scripted onsets reached). Both return
    the (severity, text) STATUSTEXTs to broadcast, in order.
    """

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.injected = 0  # through the command
        self._pending: list[Action] = []
        dt = vehicle.dt_s
        # (onset step, announcement, spec), announced in that order
        self._scripted = sorted(((onset_step(f.t_s, dt), fault_text(f, f.t_s), f) for f in vehicle.faults), key=lambda e: e[:2])
        self._history: list[InjectedFault] = []
        self._offs: list[dict] = []  # FAILURE_TYPE_OFF on an IMU: {t_s, imu, sensor, cleared_t_s}; a priority's: sensor "imu", cause

    @property
    def history(self) -> tuple[InjectedFault, ...]:
        """Every fault that took effect so far, scripted and commanded, in onset order."""
        return tuple(self._history)

    @property
    def imus_off(self) -> tuple[dict, ...]:
        """Every IMU sensor switched off so far (FAILURE_TYPE_OFF): ``{t_s, imu, sensor, cleared_t_s}``, in order."""
        return tuple(dict(o) for o in self._offs)

    def request(self, actions: Sequence[Action]) -> int:
        """Queue the accepted actions of :func:`fault_from_failure`; MAV_RESULT (DENIED beyond the vehicle's 16 faults)."""
        adding = sum(isinstance(a, FaultSpec) for a in actions)
        pending = sum(isinstance(a, FaultSpec) for a in self._pending)
        if adding and len(self.vehicle.faults) + pending + adding > MAX_FAULTS:
            return mavlink.MAV_RESULT_DENIED
        self._pending.extend(actions)
        return mavlink.MAV_RESULT_ACCEPTED

    def begin_step(self) -> list[tuple[int, str]]:
        """Apply the queued actions (and the priorities now due) from this step on."""
        texts = [self._apply(action) for action in self._pending]
        self._pending.clear()
        self._apply_priorities()
        return texts

    def set_priority(self, imu: int, sensor: Literal["gyro", "accel"], value: int) -> None:
        """IMU ``imu``'s CAL_GYROn_PRIO or CAL_ACCn_PRIO set to ``value`` now: the vehicle applies
        it as PX4's VehicleIMU does (:meth:`~sitl_shim.vehicle.Vehicle.set_imu_priority`)."""
        self.vehicle.set_imu_priority(imu, sensor, value)

    def _apply_priorities(self) -> None:
        """The priorities due now, applied by the vehicle, recorded in :attr:`imus_off`."""
        t_s = self.vehicle.time_s
        for imu, stopped, cause in self.vehicle.apply_imu_priorities():
            if stopped:
                self._offs.append({"t_s": t_s, "imu": imu, "sensor": "imu", "cleared_t_s": None, "cause": cause})
                log.info("imu%d stopped at t=%.3f s (%s)", imu, t_s, cause)
            else:
                for o in self._offs:
                    if o["imu"] == imu and o["sensor"] == "imu" and o["cleared_t_s"] is None:
                        o["cleared_t_s"] = t_s
                log.info("imu%d running again at t=%.3f s", imu, t_s)

    def announcements(self, k: int) -> list[tuple[int, str]]:
        """Scripted faults whose onset step is ``k`` or earlier and not yet announced."""
        texts = []
        while self._scripted and self._scripted[0][0] <= k:
            _, text, spec = self._scripted.pop(0)
            self._history.append(InjectedFault(spec, "scripted"))
            texts.append((mavlink.MAV_SEVERITY_WARNING, text))
        return texts

    def _apply(self, action: Action) -> tuple[int, str]:
        veh = self.vehicle
        t_s = veh.time_s
        if isinstance(action, ClearFaults):
            return self._clear(action, t_s)
        if isinstance(action, ImuOff):
            for i in action.imus:
                veh.set_imu_off(i, gyro=action.sensor == "gyro", accel=action.sensor == "accel")
                self._offs.append({"t_s": t_s, "imu": i, "sensor": action.sensor, "cleared_t_s": None})
            self.injected += 1
            which = ",".join(f"imu{i}" for i in action.imus)
            log.info("%s %s off at t=%.3f s", which, action.sensor, t_s)
            return mavlink.MAV_SEVERITY_WARNING, f"{which} {action.sensor} off @ {t_s:.3f} s"[:50]
        spec = action.model_copy(update={"t_s": t_s})
        veh.inject_fault(spec)
        self.injected += 1
        self._history.append(InjectedFault(spec, "command"))
        log.info("fault injected: %s", spec.to_json())
        return mavlink.MAV_SEVERITY_WARNING, fault_text(spec, t_s)

    def _clear(self, action: ClearFaults, t_s: float) -> tuple[int, str]:
        veh = self.vehicle
        gone = veh.clear_faults(action.sensors)
        for i, sensor in action.imus_on:
            veh.set_imu_off(i, gyro=sensor == "gyro", accel=sensor == "accel", off=False)
            for o in self._offs:
                if (o["imu"], o["sensor"]) == (i, sensor) and o["cleared_t_s"] is None:
                    o["cleared_t_s"] = t_s

        def cleared(spec: FaultSpec) -> bool:
            return action.sensors is None or (spec.sensor, spec.imu) in action.sensors

        self._scripted = [e for e in self._scripted if not cleared(e[2])]  # scripted faults still to come are gone too
        self._history = [f if f.cleared_t_s is not None or not cleared(f.spec) else InjectedFault(f.spec, f.source, t_s) for f in self._history]
        log.info("faults cleared at t=%.3f s: %d", t_s, len(gone))
        # named by what was cleared (a clear of the attitude output or of everything that found only pitch faults: the pitch's)
        names = sorted({f.sensor.split("_")[0] for f in gone} | {sensor for _, sensor in action.imus_on})
        if not names or names == ["pitch"]:
            return mavlink.MAV_SEVERITY_NOTICE, f"Pitch faults cleared @ {t_s:.3f} s"
        return mavlink.MAV_SEVERITY_NOTICE, f"{'/'.join(n.capitalize() for n in names)} faults cleared @ {t_s:.3f} s"[:50]
