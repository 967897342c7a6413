"""Pitch-sensor faults over MAVLink: MAV_CMD_INJECT_FAILURE's mapping, and the faults a run went through.

:func:`fault_from_failure` maps the command's parameters to a fault (``docs/mavlink.md``,
"Fault injection"): the pitch sensor is FAILURE_UNIT_SENSOR_ACCEL, the accelerometer being
the attitude estimator's tilt reference, so its faults are what bias pitch.
:class:`FaultInjector` applies accepted commands to the :class:`sitl_shim.vehicle.Vehicle`
at the start of the next step, announces every fault (scripted ones at their onset) by
STATUSTEXT, and keeps the history of what was injected for the summary JSON.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import FaultSpec
from aftc_companion.io.mavlink_codec import mavlink
from sitl_shim.mavlink.config import param_int
from sitl_shim.vehicle import MAX_FAULTS, Vehicle, onset_step

__all__ = [
    "FAILURE_UNIT_PITCH_SENSOR",
    "DEFAULT_FAULT_SIZES",
    "ClearFaults",
    "fault_from_failure",
    "fault_text",
    "InjectedFault",
    "FaultInjector",
]

log = logging.getLogger(__name__)

#: The failure unit that stands for the pitch sensor: the accelerometer is the
#: attitude estimator's tilt reference, so its faults are what bias pitch.
FAILURE_UNIT_PITCH_SENSOR = mavlink.FAILURE_UNIT_SENSOR_ACCEL
_FAILURE_KINDS = {
    mavlink.FAILURE_TYPE_WRONG: FaultKind.HARD_OVER,
    mavlink.FAILURE_TYPE_STUCK: FaultKind.STUCK,
    mavlink.FAILURE_TYPE_SLOW: FaultKind.SLOW_VARYING,
    mavlink.FAILURE_TYPE_GARBAGE: FaultKind.OUTLIER,
}
#: Size of an injected fault when param4 is 0 or NaN (display units; None = stuck holds theta(t_f)).
DEFAULT_FAULT_SIZES: dict[FaultKind, float | None] = {
    FaultKind.HARD_OVER: 2.0,
    FaultKind.STUCK: None,
    FaultKind.SLOW_VARYING: 0.94,
    FaultKind.OUTLIER: 40.0,
}


@dataclass(frozen=True)
class ClearFaults:
    """The action of MAV_CMD_INJECT_FAILURE with FAILURE_TYPE_OK: clear every fault."""


def fault_from_failure(failure_unit: float, failure_type: float, instance: float, size: float) -> tuple[int, FaultSpec | ClearFaults | None]:
    """Map MAV_CMD_INJECT_FAILURE's params to (MAV_RESULT, action).

    The action is a FaultSpec (its ``t_s`` is set when applied), a clear, or
    None when the result is not ACCEPTED. ``size`` (param4) is in display
    units, deg or the gain; 0 or NaN means :data:`DEFAULT_FAULT_SIZES`.
    """
    unit, ftype, inst = param_int(failure_unit), param_int(failure_type), param_int(instance)
    if unit is None or ftype is None or inst is None:
        return mavlink.MAV_RESULT_DENIED, None
    if unit != FAILURE_UNIT_PITCH_SENSOR:
        return mavlink.MAV_RESULT_UNSUPPORTED, None
    if inst not in (0, 1):  # 0: all instances; there is one pitch sensor
        return mavlink.MAV_RESULT_DENIED, None
    if ftype == mavlink.FAILURE_TYPE_OK:
        return mavlink.MAV_RESULT_ACCEPTED, ClearFaults()
    kind = _FAILURE_KINDS.get(ftype)
    if kind is None:
        return mavlink.MAV_RESULT_UNSUPPORTED, None
    value = DEFAULT_FAULT_SIZES[kind] if (math.isnan(size) or size == 0.0) else float(size)
    try:
        return mavlink.MAV_RESULT_ACCEPTED, FaultSpec.from_display(kind, value, 0.0)
    except ValueError:
        return mavlink.MAV_RESULT_DENIED, None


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
        self._pending: list[FaultSpec | ClearFaults] = []
        dt = vehicle.dt_s
        # (onset step, announcement, spec), announced in that order
        self._scripted = sorted(((onset_step(f.t_s, dt), fault_text(f, f.t_s), f) for f in vehicle.faults), key=lambda e: e[:2])
        self._history: list[InjectedFault] = []

    @property
    def history(self) -> tuple[InjectedFault, ...]:
        """Every fault that took effect so far, scripted and commanded, in onset order."""
        return tuple(self._history)

    def request(self, action: FaultSpec | ClearFaults) -> int:
        """Queue an accepted action of :func:`fault_from_failure`; MAV_RESULT (DENIED beyond the vehicle's 16 faults)."""
        if isinstance(action, FaultSpec) and len(self.vehicle.faults) + len(self._pending) >= MAX_FAULTS:
            return mavlink.MAV_RESULT_DENIED
        self._pending.append(action)
        return mavlink.MAV_RESULT_ACCEPTED

    def begin_step(self) -> list[tuple[int, str]]:
        """Apply the queued actions from this step on."""
        texts = [self._apply(action) for action in self._pending]
        self._pending.clear()
        return texts

    def announcements(self, k: int) -> list[tuple[int, str]]:
        """Scripted faults whose onset step is ``k`` or earlier and not yet announced."""
        texts = []
        while self._scripted and self._scripted[0][0] <= k:
            _, text, spec = self._scripted.pop(0)
            self._history.append(InjectedFault(spec, "scripted"))
            texts.append((mavlink.MAV_SEVERITY_WARNING, text))
        return texts

    def _apply(self, action: FaultSpec | ClearFaults) -> tuple[int, str]:
        veh = self.vehicle
        t_s = veh.time_s
        if isinstance(action, ClearFaults):
            veh.clear_faults()
            self._scripted.clear()  # scripted faults still to come are gone too
            self._history = [f if f.cleared_t_s is not None else InjectedFault(f.spec, f.source, t_s) for f in self._history]
            log.info("faults cleared at t=%.3f s", t_s)
            return mavlink.MAV_SEVERITY_NOTICE, f"Pitch faults cleared @ {t_s:.3f} s"
        spec = action.model_copy(update={"t_s": t_s})
        veh.inject_fault(spec)
        self.injected += 1
        self._history.append(InjectedFault(spec, "command"))
        log.info("fault injected: %s", spec.to_json())
        return mavlink.MAV_SEVERITY_WARNING, fault_text(spec, t_s)
