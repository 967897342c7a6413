"""The daemon's opt-in IMU failover (``imu_failover``): an IMU that the vote names as failed is
disabled as a PX4 user would disable it, by its priority parameter (the rules and the MAVLink
of it; the daemon sends, the in-process loop of the research applies them the same way).

A confirmed fault of an IMU channel (a bias or hard-over, a gain, a drift, a stuck channel,
noise) whose IMU the vote names, on a vehicle with two or more IMUs of which another is still
in use, is answered with PARAM_SET of ``CAL_GYROn_PRIO`` (a gyro channel) or ``CAL_ACCn_PRIO``
(an accelerometer's) to 0, INT32 bytewise as PX4 encodes it, n the IMU's instance. PX4 takes it
armed (its VehicleIMU stops that IMU within a second; its voter, which ignores the change while
armed, then times the IMU out and fails over if it was the one in use: docs/px4.md, "Disabling
an IMU in flight"). The autopilot's PARAM_VALUE echo of the name with 0 confirms it; without one
the request is repeated every ``retry_s`` up to ``tries`` times, then given up; an echo of another
value is a refusal. Never: for an outlier (one sample, gone) or a fault of no known IMU, nor
for the last IMU in use.

Tested against the simulated vehicle (sitl_shim), which reproduces what PX4's sources do; not
yet against a real PX4. The calibration slot is taken as the IMU's instance, which holds when the
IMUs were calibrated together (PX4 reads CAL_*n_PRIO from the slot whose CAL_*n_ID is the
device's: a board whose slots were filled in another order needs a look at CAL_*n_ID first).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import priority_parameter
from aftc_companion.io.mavlink_codec import bytewise_int32, int32_bytewise, mavlink

__all__ = ["ImuFailover", "FailoverRequest", "FAILOVER_KINDS", "priority_parameter"]

#: The kinds of an IMU channel's fault for which the IMU is disabled.
FAILOVER_KINDS = frozenset({FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.DRIFT, FaultKind.STUCK, FaultKind.NOISE})


@dataclass
class FailoverRequest:
    """One IMU being disabled: its parameter, the vehicle's time of the detection that asked it
    (``t_s``), when it was asked first and last (s, the daemon's clock), how often, and how it
    ended (None: waiting; ``confirmed``, ``refused``, ``unanswered``)."""

    imu: int
    parameter: str
    first_s: float
    last_s: float
    t_s: float | None = None
    tries: int = 1
    outcome: str | None = None
    answered_value: int | None = None

    def to_json(self) -> dict:
        return {"imu": self.imu, "parameter": self.parameter, "t_s": self.t_s, "tries": self.tries, "outcome": self.outcome, "answered_value": self.answered_value}


@dataclass
class ImuFailover:
    """The failover's state: which IMUs were asked to stop, and the answers (module docstring).

    ``target`` is the autopilot (system, component). :meth:`consider` takes a detection and the
    IMUs the join knows and returns the PARAM_SET to send, or None with the reason in
    :attr:`last_reason`; :meth:`on_param_value` takes the autopilot's PARAM_VALUE; :meth:`due`
    the repeats and the requests given up."""

    target: tuple[int, int]
    retry_s: float = 1.0
    tries: int = 3
    requests: list[FailoverRequest] = field(default_factory=list)
    last_reason: str | None = None

    def disabled(self) -> set[int]:
        """The IMUs asked to stop and not refused (confirmed, or still waiting)."""
        return {r.imu for r in self.requests if r.outcome in (None, "confirmed")}

    def consider(self, kind: FaultKind, sensor: str | None, imu: int | None, imus: tuple[int, ...] | None, now_s: float, t_s: float | None = None) -> mavlink.MAVLink_param_set_message | None:
        """The PARAM_SET that disables ``imu`` for a confirmed ``kind`` on its channel ``sensor``
        (``now_s`` the daemon's clock, ``t_s`` the detection's time on the vehicle's), or None
        (why in :attr:`last_reason`)."""
        self.last_reason = None
        if kind not in FAILOVER_KINDS:
            self.last_reason = f"no failover for {kind.label}"
        elif imu is None or sensor is None:
            self.last_reason = "which IMU failed is unknown"
        elif imus is None or imu not in imus:
            self.last_reason = f"imu{imu} is not among the IMUs streamed"
        else:
            left = set(imus) - self.disabled()
            if imu not in left:
                self.last_reason = f"imu{imu} is being disabled already"
            elif len(left) < 2:
                self.last_reason = f"imu{imu} is the last IMU in use"
        if self.last_reason is not None:
            return None
        name = priority_parameter(imu, sensor)
        self.requests.append(FailoverRequest(imu, name, now_s, now_s, t_s))
        return self._message(name)

    def _message(self, name: str) -> mavlink.MAVLink_param_set_message:
        return mavlink.MAVLink_param_set_message(self.target[0], self.target[1], name.encode("ascii"), int32_bytewise(0), mavlink.MAV_PARAM_TYPE_INT32)

    def on_param_value(self, m: mavlink.MAVLink_param_value_message) -> FailoverRequest | None:
        """The autopilot's PARAM_VALUE: the waiting request it answers, now ``confirmed`` (the
        value 0) or ``refused`` (another value); None when it answers none."""
        name = m.param_id.decode("ascii", "replace").rstrip("\x00") if isinstance(m.param_id, bytes) else str(m.param_id).rstrip("\x00")
        for r in self.requests:
            if r.outcome is None and r.parameter == name:
                r.answered_value = bytewise_int32(float(m.param_value)) if m.param_type == mavlink.MAV_PARAM_TYPE_INT32 else round(float(m.param_value))
                r.outcome = "confirmed" if r.answered_value == 0 else "refused"
                return r
        return None

    def due(self, now_s: float) -> tuple[list[mavlink.MAVLink_param_set_message], list[FailoverRequest]]:
        """(the PARAM_SETs to send again now, the requests given up now: ``unanswered``)."""
        again, given_up = [], []
        for r in self.requests:
            if r.outcome is not None or now_s - r.last_s < self.retry_s:
                continue
            if r.tries >= self.tries:
                r.outcome = "unanswered"
                given_up.append(r)
            else:
                r.tries += 1
                r.last_s = now_s
                again.append(self._message(r.parameter))
        return again, given_up
