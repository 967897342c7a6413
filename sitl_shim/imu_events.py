"""What the px4 profile's IMU selection did in a flight, read from its trace, and how PX4 words it.

(One idea, one module: the events of :mod:`sitl_shim.imu_selection` as records, for the summary
of ``aftc simulate``, the STATUSTEXT of ``aftc sitl`` and the anchors of docs/px4.md.)

Two kinds of event:

- ``failover``: the voter left an IMU's gyro or accelerometer for its error (DataValidator:
  stale, timed out, no data). PX4 says ``Gyro #0 fail:  STALE!`` (``checkFailover``: the
  reasons each with a leading space after ``fail: ``, a tab at the end since v1.13) at
  EMERGENCY, at most one such STATUSTEXT every 3 s.
- ``selector``: the EKF2 selector's IMU check found a gyro or accelerometer faulty (with three
  or more IMUs it names the IMU; with two, ``imu`` is -2: a fault, IMU unknown). PX4 prints
  ``primary EKF changed`` on its console only, nothing over MAVLink.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sitl_shim import kernel as K
from sitl_shim.imu_selection import flag_names

__all__ = ["ImuEvent", "imu_events", "failovers_of_row", "selector_events_of_row", "SELECTOR_COLUMNS", "FAILOVER_TEXT_INTERVAL_S"]

#: PX4 sends one failover STATUSTEXT every 3 s at most (checkFailover's _last_error_message).
FAILOVER_TEXT_INTERVAL_S = 3.0

#: The EKF2 selector's verdict column and the selection's column of each sensor in a px4 trace row.
SELECTOR_COLUMNS = (("gyro", K.T_GYRO_FAULTY, K.T_SEL_GYRO), ("accel", K.T_ACC_FAULTY, K.T_SEL_ACC))


@dataclass(frozen=True)
class ImuEvent:
    """One change of the IMU selection: when, which kind, which sensor of which IMU, why, and the IMU selected after."""

    t_s: float
    kind: Literal["failover", "selector"]
    sensor: Literal["gyro", "accel"]
    imu: int  # -2: a selector's fault of unknown IMU (two IMUs)
    flags: int  # the failed validator's error flags (failover); 0 for the selector
    selected: int  # the IMU selected for this sensor from the next step on

    @property
    def reason(self) -> str:
        """``STALE``, ``TIMEOUT``, ``OFF`` (a failover's, space-separated), or ``inconsistent`` (the selector's)."""
        return flag_names(self.flags).strip() if self.kind == "failover" else "inconsistent"

    def text(self) -> str:
        """PX4's words: the failover STATUSTEXT, or the selector's console line (ours for a fault of unknown IMU)."""
        name = "Gyro" if self.sensor == "gyro" else "Accel"
        if self.kind == "failover":
            return f"{name} #{self.imu} fail: {flag_names(self.flags)}!\t"
        if self.imu < 0:
            return f"EKF2 selector: {self.sensor} fault, IMU unknown (2 IMUs)"
        return f"EKF2 selector: {self.sensor} fault on IMU {self.imu}"

    def to_json(self) -> dict:
        """``{t_s, kind, sensor, imu, reason, selected}``."""
        return {"t_s": self.t_s, "kind": self.kind, "sensor": self.sensor, "imu": self.imu, "reason": self.reason, "selected": self.selected}


def failovers_of_row(row: np.ndarray) -> list[ImuEvent]:
    """The failovers of one step's trace row (a px4 row; none on a step that publishes no sample)."""
    events = []
    for sensor, col, sel in (("gyro", K.T_GYRO_FAILOVER, K.T_SEL_GYRO), ("accel", K.T_ACC_FAILOVER, K.T_SEL_ACC)):
        imu = int(row[col])
        if imu >= 0:
            flags_col = (K.T_GYRO_FLAGS if sensor == "gyro" else K.T_ACC_FLAGS) + imu
            events.append(ImuEvent(float(row[K.T_TIME]), "failover", sensor, imu, int(row[flags_col]), int(row[sel])))
    return events


def selector_events_of_row(row: np.ndarray, verdicts: dict[str, int]) -> list[ImuEvent]:
    """The EKF2 selector's new verdicts in one step's trace row; ``verdicts`` (sensor -> the verdict before, -1 at
    the start) is brought up to date. The incremental form of :func:`imu_events`'s selector rule."""
    events = []
    for sensor, col, sel in SELECTOR_COLUMNS:
        verdict = int(row[col])
        if verdict != verdicts[sensor]:
            verdicts[sensor] = verdict
            if verdict != -1:
                events.append(ImuEvent(float(row[K.T_TIME]), "selector", sensor, verdict, 0, int(row[sel])))
    return events


def imu_events(names: Sequence[str], data: np.ndarray) -> list[ImuEvent]:
    """Every failover, and every new verdict of the EKF2 selector, in a px4 trace; in time order.

    ``data`` rows as :class:`sitl_shim.scenario.Trace` holds them; a paper trace has none.
    """
    if len(names) != K.N_TRACE_PX4 or data.shape[0] == 0:
        return []
    events: list[ImuEvent] = []
    t = data[:, K.T_TIME]
    for k in np.flatnonzero((data[:, K.T_GYRO_FAILOVER] >= 0) | (data[:, K.T_ACC_FAILOVER] >= 0)):
        events.extend(failovers_of_row(data[k]))
    for sensor, col, sel in SELECTOR_COLUMNS:
        verdict = data[:, col]
        before = np.concatenate(([-1.0], verdict[:-1]))
        for k in np.flatnonzero((verdict != before) & (verdict != -1.0)):
            events.append(ImuEvent(float(t[k]), "selector", sensor, int(verdict[k]), 0, int(data[k, sel])))
    return sorted(events, key=lambda e: (e.t_s, e.kind, e.sensor))
