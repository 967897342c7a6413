"""The simulated vehicle as a PX4-like MAVLink vehicle: ``python -m sitl_shim.mavlink.vehicle``.

:class:`MavlinkVehicle` wraps a :class:`sitl_shim.vehicle.Vehicle` and serves
it over MAVLink links injected as :class:`aftc_companion.io.link.Link` objects
(UDP in :func:`run_sitl`, in memory in tests). It speaks as system 1,
component 1 (MAV_COMP_ID_AUTOPILOT1), HEARTBEAT type QUADROTOR, autopilot PX4,
and follows PX4 SITL's ports: a GCS link from 127.0.0.1:18570 to :14550 and an
onboard link from :14580 to :14540. ``docs/mavlink.md`` is the full reference
(message set and rates per link, commands, fault-injection mapping, lockstep,
forwarding); in short:

- every firmware step publishes HIGHRES_IMU, ATTITUDE, ATTITUDE_TARGET and
  ACTUATOR_CONTROL_TARGET (see :mod:`aftc_companion.io.mavlink_codec`), at 1 kHz
  of simulated time on the onboard link and 50 Hz on the GCS link by default,
  ACTUATOR_OUTPUT_STATUS at 50 Hz / 10 Hz; SET_MESSAGE_INTERVAL changes these
  per link. HEARTBEAT and SYS_STATUS go at 1 Hz of *wall* time, so peers keep
  the link alive while a lockstep run waits or crawls;
- the companion's ODOMETRY (component 191) is the compensated pitch; the
  firmware takes it through ``Vehicle.actuate(pitch, stamp)``;
- real time (default): steps are paced against the wall clock times
  ``speed``, run in short batches, and the firmware uses the newest
  correction received, subject to the Vehicle's freshness rule;
- lockstep: after publishing step k the vehicle waits for the ODOMETRY whose
  ``time_usec`` is step k's, up to ``lockstep_timeout_ms``, then actuates
  (with its own measurement on a timeout). It starts only once the
  companion's first HEARTBEAT has arrived;
- MAV_CMD_INJECT_FAILURE (unit FAILURE_UNIT_SENSOR_ACCEL) injects or clears
  pitch-sensor faults from the next step on, announced by STATUSTEXT;
- every message received on one link is forwarded unchanged to the others,
  except those addressed to this autopilot alone.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import enum
import logging
import math
import signal
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aftc_companion import __version__
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.io.link import Link, LinkClosed, LinkError, MavlinkEndpoint, UdpLink
from aftc_companion.io.mavlink_codec import (
    COMPANION_COMPONENT_ID,
    SAMPLE_MESSAGE_IDS,
    Correction,
    actuator_control_target_message,
    actuator_output_status_message,
    attitude_message,
    attitude_target_message,
    decode_correction,
    highres_imu_message,
    mavlink,
    time_usec_of,
)
from aftc_companion.core.samples import ImuSample

from sitl_shim import kernel as K
from aftc_companion.io.argparsing import EXIT_USAGE, OneLineParser, arg_type, bounded, parse_gust, parse_reference
from aftc_companion.core.faults import FaultSpec, parse_fault
from sitl_shim.params import ImuParams, SimulationParams
from sitl_shim.scenario import DEFAULT_REFERENCE, Trace
from sitl_shim.vehicle import Vehicle, onset_step

__all__ = [
    "LinkRole",
    "MavlinkVehicleConfig",
    "MavlinkVehicle",
    "SitlStats",
    "FAILURE_UNIT_PITCH_SENSOR",
    "DEFAULT_FAULT_SIZES",
    "ClearFaults",
    "fault_from_failure",
    "parse_reference",
    "parse_gust",
    "add_sitl_arguments",
    "run_sitl",
    "main",
]

log = logging.getLogger(__name__)

EXIT_FAILURE = 1


class LinkRole(enum.Enum):
    """What a link connects to; it picks the default stream rates."""

    GCS = "gcs"
    ONBOARD = "onboard"


#: Streams paced in simulated time (one opportunity per firmware step).
SIM_STREAM_IDS = (*SAMPLE_MESSAGE_IDS, mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)
#: Streams paced in wall time.
WALL_STREAM_IDS = (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS)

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

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
)
_PX4_MAIN_MODE_STABILIZED = 7  # PX4 custom_mode: main mode in bits 16-23
_UID = 0x4146544300000000  # "AFTC" in the high bytes; the system id in the low byte


class MavlinkVehicleConfig(BaseModel):
    """MAVLink behaviour of the simulated vehicle (the plant is the Vehicle's business)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    system_id: int = Field(1, ge=1, le=255, description="MAVLink system id of the vehicle.")
    component_id: int = Field(mavlink.MAV_COMP_ID_AUTOPILOT1, ge=1, le=255, description="Component id of the autopilot (1, as QGroundControl and MAVSDK require).")
    companion_component_id: int = Field(COMPANION_COMPONENT_ID, ge=1, le=255, description="Component whose HEARTBEAT starts lockstep and whose ODOMETRY is the correction (191, MAV_COMP_ID_ONBOARD_COMPUTER).")
    onboard_rate_hz: float = Field(1000.0, gt=0, le=1e6, description="Onboard link: HIGHRES_IMU, ATTITUDE, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET per second of simulated time; capped at the step rate.")
    gcs_rate_hz: float = Field(50.0, gt=0, le=1e6, description="GCS link: the same four messages (Hz of simulated time).")
    onboard_actuator_output_rate_hz: float = Field(50.0, gt=0, le=1e6, description="Onboard link: ACTUATOR_OUTPUT_STATUS (Hz of simulated time).")
    gcs_actuator_output_rate_hz: float = Field(10.0, gt=0, le=1e6, description="GCS link: ACTUATOR_OUTPUT_STATUS (Hz of simulated time).")
    heartbeat_rate_hz: float = Field(1.0, gt=0, le=100, description="HEARTBEAT and SYS_STATUS on every link (Hz of wall time).")
    lockstep: bool = Field(False, description="Wait for the companion's correction of every step instead of pacing by the wall clock.")
    lockstep_timeout_ms: float = Field(200.0, gt=0, le=60_000, description="Lockstep: longest wait for one step's correction before actuating on the own measurement (ms of wall time).")
    speed: float = Field(1.0, gt=0, le=1000, description="Real-time mode: simulated seconds per wall second.")
    max_lag_ms: float = Field(50.0, gt=0, le=10_000, description="Real-time mode: a backlog longer than this (ms of wall time, e.g. after the process was descheduled) is skipped, not caught up at full speed (counted as an overrun).")
    correction_max_age_ms: float = Field(
        200.0,
        ge=0,
        le=1000,
        description=(
            "Real-time mode: a correction for an older sample still counts while it is at most this "
            "old (ms of simulated time); the firmware then applies its offset (corrected minus "
            "measured pitch of that sample) to its newest measurement. Lockstep corrections are "
            "always for the step itself. A bias or gain offset is constant, so holding it through a "
            "companion stall beats falling back to the faulty measurement."
        ),
    )
    duration_s: float | None = Field(None, gt=0, le=1e6, description="Simulated seconds to run; None runs until stopped.")
    record_trace: bool = Field(False, description="Keep every step's trace row (about 264 bytes per step) for :meth:`MavlinkVehicle.trace`.")
    forwarding: bool = Field(True, description="Re-send every message received on one link on the others, as PX4 does with forwarding on.")


@dataclass
class SitlStats:
    """What a run did; :meth:`summary_line` is printed at the end of ``run_sitl``."""

    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0  # from the first step to the end
    cpu_time_s: float = 0.0  # process CPU time over the same span
    corrections_used: int = 0  # handed to the firmware through actuate()
    corrections_rejected: int = 0  # undecodable, or quality -1 (failed)
    corrections_stale: int = 0  # lockstep: arrived for a step already done
    steps_on_correction: int = 0  # steps whose firmware flew on the correction (freshness rule)
    lockstep_timeouts: int = 0
    overruns: int = 0  # real time: backlogs skipped
    faults_injected: int = 0
    bad_frames: int = 0
    handler_errors: int = 0

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.nan

    @property
    def cpu_fraction(self) -> float:
        """Share of one core used while stepping."""
        return self.cpu_time_s / self.wall_time_s if self.wall_time_s > 0 else math.nan

    def summary_line(self) -> str:
        return (
            f"sitl: {self.steps} steps ({self.sim_time_s:.3f} s simulated) in {self.wall_time_s:.3f} s, "
            f"real-time factor {self.real_time_factor:.2f}, cpu {100 * self.cpu_fraction:.0f} %, "
            f"corrections used {self.corrections_used} (flown {self.steps_on_correction}, rejected {self.corrections_rejected}, "
            f"stale {self.corrections_stale}), lockstep timeouts {self.lockstep_timeouts}, overruns {self.overruns}, "
            f"faults injected {self.faults_injected}, bad frames {self.bad_frames}"
        )


@dataclass
class _Stream:
    """One periodic message on one link: interval (-1 = disabled) and next due time."""

    default_us: int
    interval_us: int
    next_due: float = 0.0  # us of simulated time, or seconds of wall clock


@dataclass
class _LinkState:
    role: LinkRole
    endpoint: MavlinkEndpoint
    streams: dict[int, _Stream] = field(default_factory=dict)

    def sim_due(self, mid: int, t_us: int) -> bool:
        s = self.streams[mid]
        if s.interval_us < 0 or t_us < s.next_due:
            return False
        nxt = s.next_due + s.interval_us
        s.next_due = nxt if nxt > t_us else t_us + s.interval_us
        return True


def _interval_us(rate_hz: float) -> int:
    return max(1, round(1e6 / rate_hz))


@dataclass(frozen=True)
class ClearFaults:
    """The action of MAV_CMD_INJECT_FAILURE with FAILURE_TYPE_OK: clear every fault."""


def fault_from_failure(failure_unit: float, failure_type: float, instance: float, size: float) -> tuple[int, FaultSpec | ClearFaults | None]:
    """Map MAV_CMD_INJECT_FAILURE's params to (MAV_RESULT, action).

    The action is a FaultSpec (its ``t_s`` is set when applied), a clear, or
    None when the result is not ACCEPTED. ``size`` (param4) is in display
    units, deg or the gain; 0 or NaN means :data:`DEFAULT_FAULT_SIZES`.
    """
    unit, ftype, inst = _as_int(failure_unit), _as_int(failure_type), _as_int(instance)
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


def _as_int(x: float) -> int | None:
    if not math.isfinite(x) or x != round(x):
        return None
    return round(x)


def _fault_text(spec: FaultSpec, t_s: float) -> str:
    size = spec.display_size()
    if size is None:
        what = "hold"
    elif spec.kind is FaultKind.SLOW_VARYING:
        what = f"x{size:g}"
    else:
        what = f"{size:g} deg"
    return f"Pitch fault: {spec.kind.label} {what} @ {t_s:.3f} s"[:50]


def _int32_as_float(v: int) -> float:
    """PX4's bytewise parameter encoding: the int32's bytes in the float field."""
    return struct.unpack("<f", struct.pack("<i", v))[0]


class MavlinkVehicle:
    """A :class:`Vehicle` served over MAVLink links; use ``async with`` and :meth:`run`.

    Parameters
    ----------
    vehicle : the simulated vehicle (seed, reference, scripted faults already set).
    links : one link per role; a missing role is simply not served.
    config : MAVLink behaviour.
    clock : monotonic wall clock in seconds (pacing, lockstep waits, heartbeats).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        links: Mapping[LinkRole, Link],
        config: MavlinkVehicleConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.vehicle = vehicle
        self.config = MavlinkVehicleConfig() if config is None else config
        self._clock = clock
        dt_us = vehicle.dt_s * 1e6
        if abs(dt_us - round(dt_us)) > 1e-6 or round(dt_us) < 1000:
            raise ValueError(f"the MAVLink vehicle needs a step of whole microseconds and at least 1 ms, got {vehicle.dt_s} s")
        self._dt_us = round(dt_us)
        cfg = self.config
        self._links = [self._link_state(role, link) for role, link in links.items()]
        self.stats = SitlStats()
        self._rows: list[np.ndarray] = []
        self._pending: list[FaultSpec | ClearFaults] = []
        self._announce: list[tuple[int, str]] = sorted(
            (onset_step(f.t_s, vehicle.dt_s), _fault_text(f, f.t_s)) for f in vehicle.faults
        )
        self._companion_seen = asyncio.Event()
        self._expect_usec: int | None = None
        self._answer: asyncio.Future | None = None
        self._latest: Correction | None = None
        self._measured: dict[int, float] = {}  # real time: measured pitch by sample time (us)
        self._passed_usec = -1
        self._last_sample: tuple[ImuSample, float] | None = None
        self._flying = False
        self._t_first = self._cpu_first = 0.0
        self._boot_wall = clock()
        self._timeout_logged_at = -math.inf
        self._ran = False
        self._params = (
            ("MAV_SYS_ID", cfg.system_id),
            ("SYS_FAILURE_EN", 1),  # PX4's switch for MAV_CMD_INJECT_FAILURE: always on here
        )

    def _link_state(self, role: LinkRole, link: Link) -> _LinkState:
        cfg = self.config
        ls = _LinkState(role, MavlinkEndpoint(link, cfg.system_id, cfg.component_id))
        sample_rate = cfg.onboard_rate_hz if role is LinkRole.ONBOARD else cfg.gcs_rate_hz
        aos_rate = cfg.onboard_actuator_output_rate_hz if role is LinkRole.ONBOARD else cfg.gcs_actuator_output_rate_hz
        for mid in SAMPLE_MESSAGE_IDS:
            iv = _interval_us(sample_rate)
            ls.streams[mid] = _Stream(iv, iv)
        iv = _interval_us(aos_rate)
        ls.streams[mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS] = _Stream(iv, iv)
        for mid in WALL_STREAM_IDS:
            iv = _interval_us(cfg.heartbeat_rate_hz)
            ls.streams[mid] = _Stream(iv, iv, next_due=-math.inf)
        return ls

    # --- lifecycle ----------------------------------------------------------------

    async def __aenter__(self) -> MavlinkVehicle:
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close every link."""
        for ls in self._links:
            ls.endpoint.close()

    def endpoint(self, role: LinkRole) -> MavlinkEndpoint:
        """The MAVLink endpoint serving ``role`` (for counters)."""
        for ls in self._links:
            if ls.role is role:
                return ls.endpoint
        raise KeyError(role)

    def trace(self) -> Trace:
        """The recorded trace (``record_trace=True``)."""
        data = np.array(self._rows) if self._rows else np.empty((0, K.N_TRACE))
        return Trace(data)

    async def run(self, stop: asyncio.Event | None = None) -> SitlStats:
        """Serve until the duration is simulated or ``stop`` is set; returns the stats."""
        if self._ran:
            raise RuntimeError("a MavlinkVehicle runs once")
        self._ran = True
        stop = asyncio.Event() if stop is None else stop
        self._boot_wall = self._clock()
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._receive(ls)) for ls in self._links]
                tasks.append(tg.create_task(self._wall_streams()))
                sim = tg.create_task(self._simulate())
                stopper = tg.create_task(stop.wait())
                await asyncio.wait((sim, stopper), return_when=asyncio.FIRST_COMPLETED)
                for t in (*tasks, sim, stopper):
                    t.cancel()
        finally:
            self._finish_stats()
        return self.stats

    def _finish_stats(self) -> None:
        s = self.stats
        if self._flying:
            s.wall_time_s = self._clock() - self._t_first
            s.cpu_time_s = time.process_time() - self._cpu_first
        s.sim_time_s = s.steps * self.vehicle.dt_s
        s.bad_frames = sum(ls.endpoint.stats.bad_frames for ls in self._links)

    # --- the step loop ----------------------------------------------------------

    def _n_steps(self) -> int | None:
        d = self.config.duration_s
        return None if d is None else round(d / self.vehicle.dt_s)

    def _done(self) -> bool:
        n = self._n_steps()
        return n is not None and self.stats.steps >= n

    def _start_flying(self) -> None:
        self._flying = True
        self._t_first = self._clock()
        self._cpu_first = time.process_time()

    async def _simulate(self) -> None:
        if self.config.lockstep:
            if not self._companion_seen.is_set():
                log.info("lockstep: waiting for the companion's HEARTBEAT (system %d, component %d)", self.config.system_id, self.config.companion_component_id)
            await self._companion_seen.wait()
            log.info("lockstep: companion seen, starting")
            self._start_flying()
            while not self._done():
                await self._lockstep_step()
        else:
            self._start_flying()
            await self._realtime()
        await self._flush()

    async def _lockstep_step(self) -> None:
        _, t_us = self._sense_and_publish()
        loop = asyncio.get_running_loop()
        self._expect_usec = t_us
        self._answer = loop.create_future()
        await self._flush()
        corr: Correction | None = None
        try:
            async with asyncio.timeout(self.config.lockstep_timeout_ms * 1e-3):
                corr = await self._answer
        except TimeoutError:
            self.stats.lockstep_timeouts += 1
            now = self._clock()
            if now - self._timeout_logged_at >= 1.0:
                log.warning("lockstep: no correction for t=%.3f s within %g ms (%d timeouts so far); flying on the own measurement", t_us * 1e-6, self.config.lockstep_timeout_ms, self.stats.lockstep_timeouts)
                self._timeout_logged_at = now
        finally:
            self._expect_usec = None
            self._answer = None
        self._actuate(t_us, corr)

    async def _realtime(self) -> None:
        cfg = self.config
        dt = self.vehicle.dt_s
        max_lag_steps = max(1, int(cfg.max_lag_ms * 1e-3 * cfg.speed / dt))
        anchor_wall, anchor_k = self._clock(), self.vehicle.step_index
        while not self._done():
            now = self._clock()
            behind = anchor_k + math.floor((now - anchor_wall) * cfg.speed / dt) - self.vehicle.step_index
            if behind > max_lag_steps:
                self.stats.overruns += 1
                log.debug("real time: %d steps behind, skipping", behind)
                anchor_wall, anchor_k, behind = now, self.vehicle.step_index, 0
            for _ in range(behind + 1):
                if self._done():
                    break
                sample, t_us = self._sense_and_publish()
                self._measured[t_us] = float(np.float32(sample.pitch_rad))  # as the companion saw it
                self._actuate(t_us, self._offset_correction(t_us, sample.pitch_rad))
            await self._flush()
            next_wall = anchor_wall + (self.vehicle.step_index - anchor_k) * dt / cfg.speed
            await asyncio.sleep(max(0.0, next_wall - self._clock()))

    def _offset_correction(self, t_us: int, pitch_now_rad: float) -> Correction | None:
        """Real time: the newest usable correction, carried over to this step as an offset.

        A correction refers to a sample the companion has seen, usually a step or
        two ago. Within ``correction_max_age_ms`` its offset (corrected minus
        measured pitch of that sample) is applied to the newest measurement.
        """
        c = self._latest
        if c is None or c.time_usec > t_us or (t_us - c.time_usec) * 1e-3 > self.config.correction_max_age_ms:
            return None
        while self._measured and next(iter(self._measured)) < t_us - 1000 * (self.config.correction_max_age_ms + 1):
            self._measured.pop(next(iter(self._measured)))
        if c.time_usec == t_us or not c.usable:
            return c
        then = self._measured.get(c.time_usec)
        if then is None:
            return None
        return dataclasses.replace(c, time_usec=t_us, pitch_rad=pitch_now_rad + (c.pitch_rad - then))

    def _sense_and_publish(self) -> tuple[ImuSample, int]:
        veh = self.vehicle
        for action in self._pending:
            self._apply(action)
        self._pending.clear()
        row = veh.sense()
        sample = veh.sample()
        altitude = float(row[K.T_ALT_MEAS])
        self._last_sample = (sample, altitude)
        t_us = time_usec_of(sample)
        k = veh.step_index
        while self._announce and self._announce[0][0] <= k:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, self._announce.pop(0)[1])
        built: dict[int, mavlink.MAVLink_message] = {}
        for ls in self._links:
            for mid in SAMPLE_MESSAGE_IDS:
                if ls.sim_due(mid, t_us):
                    msg = built.get(mid)
                    if msg is None:
                        msg = built[mid] = self._sample_message(mid, sample, altitude)
                    ls.endpoint.queue(msg)
        return sample, t_us

    @staticmethod
    def _sample_message(mid: int, sample: ImuSample, altitude_m: float) -> mavlink.MAVLink_message:
        if mid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            return highres_imu_message(sample, altitude_m)
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return attitude_message(sample)
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            return attitude_target_message(sample)
        return actuator_control_target_message(sample)

    def _actuate(self, t_us: int, corr: Correction | None) -> None:
        veh = self.vehicle
        if corr is not None and corr.usable:
            row = veh.actuate(corr.pitch_rad, corr.stamp_s)
            self.stats.corrections_used += 1
            self._passed_usec = corr.time_usec
        else:
            if corr is not None:
                self.stats.corrections_rejected += 1
            row = veh.actuate()
        self.stats.steps += 1
        if row[K.T_EXT_USED] != 0.0:
            self.stats.steps_on_correction += 1
        if self.config.record_trace:
            self._rows.append(row.copy())
        aos = mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
        msg = None
        for ls in self._links:
            if ls.sim_due(aos, t_us):
                msg = msg or actuator_output_status_message(t_us, row[K.T_ROTOR_CMD : K.T_ROTOR_CMD + 4])
                ls.endpoint.queue(msg)

    def _apply(self, action: FaultSpec | ClearFaults) -> None:
        veh = self.vehicle
        t_s = veh.time_s
        if isinstance(action, ClearFaults):
            veh.clear_faults()
            self._announce.clear()  # scripted faults still to come are gone too
            self._statustext(mavlink.MAV_SEVERITY_NOTICE, f"Pitch faults cleared @ {t_s:.3f} s")
            log.info("faults cleared at t=%.3f s", t_s)
            return
        spec = action.model_copy(update={"t_s": t_s})
        veh.inject_fault(spec)
        self.stats.faults_injected += 1
        self._statustext(mavlink.MAV_SEVERITY_WARNING, _fault_text(spec, t_s))
        log.info("fault injected: %s", spec.to_json())

    async def _flush(self) -> None:
        for ls in self._links:
            if ls.endpoint.pending:
                await ls.endpoint.flush()

    # --- wall-clock streams ---------------------------------------------------------

    def _heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        if self._flying:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            state = mavlink.MAV_STATE_ACTIVE
        else:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            state = mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, _PX4_MAIN_MODE_STABILIZED << 16, state, 3)

    def _sys_status(self) -> mavlink.MAVLink_sys_status_message:
        s = self.stats
        load = 0
        if self._flying:
            wall = self._clock() - self._t_first
            load = min(1000, round(1000 * (time.process_time() - self._cpu_first) / wall)) if wall > 0 else 0
        bad = sum(ls.endpoint.stats.bad_frames for ls in self._links)
        return mavlink.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, _SENSORS,  # health stays set: the firmware has no detector of its own
            load, 0xFFFF, -1, -1, 0, min(bad, 0xFFFF),
            min(s.lockstep_timeouts, 0xFFFF), 0, 0, 0,
        )

    def _autopilot_version(self) -> mavlink.MAVLink_autopilot_version_message:
        major, minor, patch = (int(p) for p in [*__version__.split("."), "0", "0"][:3])
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
        return mavlink.MAVLink_autopilot_version_message(_CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, _UID | self.config.system_id, [0] * 18)

    async def _wall_streams(self) -> None:
        builders = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat, mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status}
        while True:
            now = self._clock()
            wake = now + 1.0
            for ls in self._links:
                for mid in WALL_STREAM_IDS:
                    st = ls.streams[mid]
                    if st.interval_us < 0:
                        continue
                    if now >= st.next_due:
                        ls.endpoint.queue(builders[mid]())
                        nxt = st.next_due + st.interval_us * 1e-6
                        st.next_due = nxt if nxt > now else now + st.interval_us * 1e-6
                    wake = min(wake, st.next_due)
            await self._flush()
            await asyncio.sleep(max(0.0, wake - self._clock()))

    def _statustext(self, severity: int, text: str) -> None:
        msg = mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)
        for ls in self._links:
            ls.endpoint.queue(msg)

    # --- receiving -------------------------------------------------------------------

    async def _receive(self, ls: _LinkState) -> None:
        while True:
            try:
                msgs = await ls.endpoint.recv()
            except LinkClosed:
                return
            for m in msgs:
                try:
                    self._handle(ls, m)
                except Exception:  # a message that trips a handler must not end the loop
                    self.stats.handler_errors += 1
                    log.exception("error handling %s", m.get_type())
            await self._flush()

    def _handle(self, ls: _LinkState, m: mavlink.MAVLink_message) -> None:
        cfg = self.config
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (cfg.system_id, cfg.component_id):
            return  # our own frame echoed back
        target = (getattr(m, "target_system", 0), getattr(m, "target_component", 0))
        if cfg.forwarding and target != (cfg.system_id, cfg.component_id):
            raw = m.get_msgbuf()
            for other in self._links:
                if other is not ls:
                    other.endpoint.queue_raw(raw)
        mid = m.get_msgId()
        is_companion = src == (cfg.system_id, cfg.companion_component_id)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if is_companion and not self._companion_seen.is_set():
                log.info("companion heartbeat (component %d) on the %s link", src[1], ls.role.value)
                self._companion_seen.set()
        elif mid == mavlink.MAVLINK_MSG_ID_ODOMETRY:
            if is_companion:
                self._on_correction(m)
        elif mid in (mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT):
            if target[0] in (0, cfg.system_id) and target[1] in (0, cfg.component_id):
                self._on_command(ls, m, src)
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:  # a request: answer with our boot time in ns (wall clock)
                now_ns = int((self._clock() - self._boot_wall) * 1e9) + 1
                ls.endpoint.queue(mavlink.MAVLink_timesync_message(now_ns, m.ts1))
        elif mid == mavlink.MAVLINK_MSG_ID_PING:
            if target == (0, 0):  # a request; a targeted one is an answer to someone
                ls.endpoint.queue(mavlink.MAVLink_ping_message(m.time_usec, m.seq, src[0], src[1]))
        elif mid in (mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_PARAM_SET):
            if target[0] in (0, cfg.system_id) and target[1] in (0, cfg.component_id):
                self._on_param(ls, m)

    def _on_correction(self, m: mavlink.MAVLink_odometry_message) -> None:
        try:
            corr = decode_correction(m)
        except ValueError as exc:
            self.stats.corrections_rejected += 1
            log.debug("bad correction: %s", exc)
            return
        if self.config.lockstep:
            if self._answer is not None and corr.time_usec == self._expect_usec and not self._answer.done():
                self._answer.set_result(corr)
            else:
                self.stats.corrections_stale += 1
        elif self._latest is None or corr.time_usec > self._latest.time_usec:
            self._latest = corr

    def _on_command(self, ls: _LinkState, m: mavlink.MAVLink_message, src: tuple[int, int]) -> None:
        params = [float(m.param1), float(m.param2), float(m.param3), float(m.param4)]
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            params += [float(m.param5), float(m.param6), float(m.param7)]
        else:
            params += [float(m.x), float(m.y), float(m.z)]
        cmd = int(m.command)
        replies: list[mavlink.MAVLink_message] = []
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result = self._request_message(params[0], replies)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = mavlink.MAV_RESULT_ACCEPTED
            replies.append(self._autopilot_version())
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(ls, params[0], params[1])
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = self._get_interval(ls, params[0], replies)
        elif cmd == mavlink.MAV_CMD_INJECT_FAILURE:
            result, action = fault_from_failure(*params[:4])
            if action is not None:
                if isinstance(action, FaultSpec) and len(self.vehicle.faults) + len(self._pending) >= 16:
                    result = mavlink.MAV_RESULT_DENIED
                else:
                    self._pending.append(action)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        log.debug("command %d (param1 %g) from %s on the %s link: result %d", cmd, params[0], src, ls.role.value, result)
        ls.endpoint.queue(mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))
        for r in replies:
            ls.endpoint.queue(r)

    def _request_message(self, msg_id: float, replies: list) -> int:
        mid = _as_int(msg_id)
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            replies.append(self._autopilot_version())
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            replies.append(self._heartbeat())
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            replies.append(self._sys_status())
        elif mid in SAMPLE_MESSAGE_IDS:
            if self._last_sample is None:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            replies.append(self._sample_message(mid, *self._last_sample))
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_interval(self, ls: _LinkState, msg_id: float, interval_us: float) -> int:
        mid, iv = _as_int(msg_id), _as_int(interval_us)
        st = ls.streams.get(mid) if mid is not None else None
        if st is None or iv is None or iv < -1:
            return mavlink.MAV_RESULT_DENIED
        st.interval_us = st.default_us if iv == 0 else iv
        if mid in SIM_STREAM_IDS:
            st.next_due = time_usec_of(self._last_sample[0]) + self._dt_us if self._last_sample else 0
        else:
            st.next_due = -math.inf
        log.info("%s link: message %d interval %s", ls.role.value, mid, "disabled" if st.interval_us < 0 else f"{st.interval_us} us")
        return mavlink.MAV_RESULT_ACCEPTED

    def _get_interval(self, ls: _LinkState, msg_id: float, replies: list) -> int:
        mid = _as_int(msg_id)
        if mid is None or not 0 <= mid < 2**24:
            return mavlink.MAV_RESULT_DENIED
        st = ls.streams.get(mid)
        replies.append(mavlink.MAVLink_message_interval_message(mid, 0 if st is None else st.interval_us))
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_param(self, ls: _LinkState, m: mavlink.MAVLink_message) -> None:
        mid = m.get_msgId()
        n = len(self._params)
        if mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            indices = range(n)
        else:
            name = m.param_id.decode("ascii", "replace").rstrip("\x00") if isinstance(m.param_id, bytes) else str(m.param_id)
            index = getattr(m, "param_index", -1)
            if mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ and 0 <= index < n:
                indices = [index]
            else:
                indices = [i for i, (p, _) in enumerate(self._params) if p == name]
            if mid == mavlink.MAVLINK_MSG_ID_PARAM_SET and indices:
                log.info("PARAM_SET %s ignored: the parameters are read-only", name)
        for i in indices:
            pid, value = self._params[i]
            ls.endpoint.queue(mavlink.MAVLink_param_value_message(pid.encode(), _int32_as_float(value), mavlink.MAV_PARAM_TYPE_INT32, n, i))


# --- command line ---------------------------------------------------------------------


def add_sitl_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc sitl`` options to ``parser``."""
    links = parser.add_argument_group("links (PX4 SITL ports by default)")
    links.add_argument("--host", default="127.0.0.1", help="address both links bind to and send to (default 127.0.0.1)")
    links.add_argument("--gcs-port", type=bounded(1, 65535, "gcs-port", int), default=14550, metavar="PORT", help="GCS link destination port (default 14550)")
    links.add_argument("--gcs-local-port", type=bounded(0, 65535, "gcs-local-port", int), default=18570, metavar="PORT", help="GCS link local port, 0 = ephemeral (default 18570)")
    links.add_argument("--onboard-port", type=bounded(1, 65535, "onboard-port", int), default=14540, metavar="PORT", help="onboard (companion) link destination port (default 14540)")
    links.add_argument("--onboard-local-port", type=bounded(0, 65535, "onboard-local-port", int), default=14580, metavar="PORT", help="onboard link local port, 0 = ephemeral (default 14580)")
    links.add_argument("--onboard-rate", type=bounded(0.001, 1e6, "onboard-rate"), default=1000.0, metavar="HZ", help="IMU/attitude streams on the onboard link, Hz of simulated time (default 1000 = every step)")
    links.add_argument("--gcs-rate", type=bounded(0.001, 1e6, "gcs-rate"), default=50.0, metavar="HZ", help="IMU/attitude streams on the GCS link (default 50)")
    run = parser.add_argument_group("clock")
    run.add_argument("--lockstep", action="store_true", help="wait for the companion's ODOMETRY of every step (starts on its first HEARTBEAT)")
    run.add_argument("--lockstep-timeout-ms", type=bounded(1, 60000, "lockstep-timeout-ms"), default=200.0, metavar="MS", help="lockstep: longest wait per step before flying on the own measurement (default 200)")
    run.add_argument("--speed", type=bounded(0.001, 1000, "speed"), default=None, metavar="X", help="real time: simulated seconds per wall second (default 1)")
    run.add_argument("--duration", type=bounded(0.001, 1e6, "duration"), default=None, metavar="S", help="simulated seconds to run (default: until SIGINT/SIGTERM)")
    sc = parser.add_argument_group("scenario")
    sc.add_argument("--seed", type=bounded(0, 2**63 - 1, "seed", int), default=0, metavar="N", help="seed of model perturbation and noise (default 0)")
    sc.add_argument("--reference", type=arg_type(parse_reference, "reference"), default=None, metavar="DEG@T,DEG@T...", help="pitch reference steps (default 10@0,8@2)")
    sc.add_argument("--fault", action="append", default=[], type=arg_type(parse_fault, "fault"), metavar="KIND:SIZE@T", help="scripted fault, as aftc simulate; repeatable")
    sc.add_argument("--gust", action="append", default=[], type=arg_type(parse_gust, "gust"), metavar="NM@T", help="pitch moment step from T on; repeatable")
    sc.add_argument("--noise-scale", type=bounded(0.0, 100.0, "noise-scale"), default=1.0, metavar="X", help="scale every IMU noise figure (default 1; 0 = noise-free)")
    sc.add_argument("--trace", metavar="PATH", help="write the per-step trace at the end (.csv, or .npz for exact values)")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info", help="logging level on stderr (default info)")


def _sim_params(noise_scale: float) -> SimulationParams:
    imu = ImuParams()
    if noise_scale != 1.0:
        imu = ImuParams(**{k: v * noise_scale for k, v in imu.model_dump().items()})
    return SimulationParams(imu=imu)


def _config_from_args(args: argparse.Namespace) -> MavlinkVehicleConfig:
    return MavlinkVehicleConfig(
        onboard_rate_hz=args.onboard_rate,
        gcs_rate_hz=args.gcs_rate,
        lockstep=args.lockstep,
        lockstep_timeout_ms=args.lockstep_timeout_ms,
        speed=1.0 if args.speed is None else args.speed,
        duration_s=args.duration,
        record_trace=bool(args.trace),
    )


def run_sitl(args: argparse.Namespace) -> int:
    """Run the MAVLink vehicle from parsed :func:`add_sitl_arguments` options; exit code."""
    prog = getattr(args, "prog", None) or "aftc sitl"
    if args.lockstep and args.speed is not None:
        print(f"{prog}: error: argument --speed: not used with --lockstep (lockstep runs as fast as the companion answers)", file=sys.stderr)
        return EXIT_USAGE
    if not logging.getLogger().handlers:
        logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = _config_from_args(args)
    except ValidationError as exc:
        err = exc.errors()[0]
        print(f"{prog}: error: {'.'.join(map(str, err['loc']))}: {err['msg']}", file=sys.stderr)
        return EXIT_USAGE
    reference = tuple((r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE) if args.reference is None else args.reference
    try:
        vehicle = Vehicle(sim=_sim_params(args.noise_scale), seed=args.seed, reference=reference, faults=args.fault, gusts=args.gust)
    except ValueError as exc:
        print(f"{prog}: error: argument --fault: {exc}", file=sys.stderr)
        return EXIT_USAGE
    Vehicle(sim=vehicle.sim).step()  # load the compiled kernel now, not on the real-time clock
    try:
        return asyncio.run(_serve(args, vehicle, config, prog))
    except KeyboardInterrupt:  # a second Ctrl-C
        return 130


async def _serve(args: argparse.Namespace, vehicle: Vehicle, config: MavlinkVehicleConfig, prog: str) -> int:
    opened: list[Link] = []
    try:
        gcs = await UdpLink.open_udpout(args.host, args.gcs_port, local_port=args.gcs_local_port)
        opened.append(gcs)
        onboard = await UdpLink.open_udpout(args.host, args.onboard_port, local_port=args.onboard_local_port)
        opened.append(onboard)
    except LinkError as exc:
        for link in opened:
            link.close()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):  # not the main thread, or no signals here
            loop.add_signal_handler(sig, stop.set)
    log.info(
        "sitl: system %d; GCS link %s:%d -> %s:%d; onboard link %s:%d -> %s:%d; %s",
        config.system_id, *gcs.local_address, args.host, args.gcs_port, *onboard.local_address, args.host, args.onboard_port,
        "lockstep" if config.lockstep else f"real time x{config.speed:g}",
    )
    async with MavlinkVehicle(vehicle, {LinkRole.GCS: gcs, LinkRole.ONBOARD: onboard}, config) as mv:
        stats = await mv.run(stop)
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.remove_signal_handler(sig)
    print(stats.summary_line(), flush=True)
    if args.trace:
        mv.trace().save(args.trace)
    return 0


def build_parser(prog: str = "python -m sitl_shim.mavlink.vehicle") -> argparse.ArgumentParser:
    """The stand-alone command line (``aftc sitl`` adds the same options)."""
    parser = OneLineParser(prog=prog, description="The simulated quadrotor as a PX4-like MAVLink vehicle (see docs/mavlink.md).")
    add_sitl_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.prog = parser.prog
    return run_sitl(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
