"""The simulated vehicle as a PX4-like MAVLink vehicle: :class:`MavlinkVehicle`, the owner of one run.

:class:`MavlinkVehicle` wraps a :class:`sitl_shim.vehicle.Vehicle` and serves
it over MAVLink links injected as :class:`aftc_companion.io.link.Link` objects
(UDP in :func:`sitl_shim.mavlink.run_sitl`, in memory in tests). It speaks as
system 1, component 1 (MAV_COMP_ID_AUTOPILOT1), HEARTBEAT type QUADROTOR,
autopilot PX4. ``docs/mavlink.md`` is the full reference (message set and rates
per link, commands, fault-injection mapping, lockstep, forwarding). This module
holds the step loop and the companion's corrections; its parts are

- :mod:`~sitl_shim.mavlink.streams`: what is due on which link, in simulated
  time (the sample messages, ACTUATOR_OUTPUT_STATUS) or wall time (HEARTBEAT,
  SYS_STATUS);
- :mod:`~sitl_shim.mavlink.failures`: MAV_CMD_INJECT_FAILURE's mapping, applying
  faults from the next step on, STATUSTEXT announcements, the fault history;
- :mod:`~sitl_shim.mavlink.commands`: commands, parameters, TIMESYNC, PING.

The step loop, in short:

- the companion's ODOMETRY (component 191) is the compensated pitch; the
  firmware takes it through ``Vehicle.actuate(pitch, stamp)``;
- real time (default): steps are paced against the wall clock times
  ``speed``, run in short batches, and the firmware uses the newest
  correction received, subject to the Vehicle's freshness rule;
- lockstep: after publishing step k the vehicle waits for the ODOMETRY whose
  ``time_usec`` is step k's, up to ``lockstep_timeout_ms``, then actuates
  (with its own measurement on a timeout). It starts only once the
  companion's first HEARTBEAT has arrived. In the px4 profile it waits only
  on the steps that publish a sample; the others actuate at once;
- every message received on one link is forwarded unchanged to the others,
  except those addressed to this autopilot alone.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import math
import time
from collections.abc import Awaitable, Callable, Mapping
from typing import NamedTuple

import numpy as np

from aftc_companion.core.samples import ImuSample
from aftc_companion.io.link import Link, MavlinkEndpoint
from aftc_companion.io.mavlink_codec import Correction, decode_correction, mavlink
from sitl_shim import kernel as K
from sitl_shim.mavlink.commands import STATUS_MESSAGE_IDS, CommandHandler, extended_sys_state_message, heartbeat_message, sys_status_message
from sitl_shim.mavlink.config import LinkRole, MavlinkVehicleConfig, SitlStats
from sitl_shim.mavlink.failures import FaultInjector, InjectedFault
from sitl_shim.imu_events import FAILOVER_TEXT_INTERVAL_S, ImuEvent, failovers_of_row, selector_events_of_row
from sitl_shim.mavlink.streams import LinkState, Publisher
from sitl_shim.scenario import Trace
from sitl_shim.vehicle import Vehicle

__all__ = ["MavlinkVehicle"]

log = logging.getLogger(__name__)
#: Published samples whose send time is kept while awaiting their correction.
_LATENCY_PENDING_MAX = 4096


#: A correction farther than this from the measurement of its sample is a compensation (the
#: companion changed the pitch); the measurement handed back differs by its float32 rounding only.
HOLD_MIN_OFFSET_RAD = 1e-4
#: A measurement repeated exactly this many times running is frozen (a stuck sensor repeats its
#: value bit for bit; two float32 samples in a row are equal by chance about once in 10^6).
FROZEN_REPEATS = 3


class _Hold(NamedTuple):
    """The last compensation the firmware took, held while the companion is silent (``_held``)."""

    time_usec: int  # its sample's time
    on_gyro_rad: float  # its pitch minus the gyro's integral there (dead reckoning from it)
    offset_rad: float  # its pitch minus that sample's measurement (kept on a live measurement)
    measured_on_gyro_rad: float  # that measurement minus the gyro's integral (is the measurement alive?)
    quality: int


class MavlinkVehicle:
    """A :class:`Vehicle` served over MAVLink links; use ``async with`` and :meth:`run`.

    Parameters
    ----------
    vehicle : the simulated vehicle (seed, reference, scripted faults already set).
    links : one link per role; a missing role is simply not served.
    config : MAVLink behaviour.
    clock : monotonic wall clock in seconds (pacing, heartbeats, TIMESYNC, the stats).
    sleep : waits a number of wall-clock seconds; with ``clock`` it paces real time and
        the wall-time streams (a test passes a virtual clock's pair). Lockstep waits for
        a correction on the event loop's own timer.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        links: Mapping[LinkRole, Link],
        config: MavlinkVehicleConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
    ) -> None:
        self.vehicle = vehicle
        self.config = MavlinkVehicleConfig() if config is None else config
        self._clock = clock
        self._sleep = sleep
        dt_us = vehicle.dt_s * 1e6
        if abs(dt_us - round(dt_us)) > 1e-6 or round(dt_us) < 1000:
            raise ValueError(f"the MAVLink vehicle needs a step of whole microseconds and at least 1 ms, got {vehicle.dt_s} s")
        self._dt_us = round(dt_us)
        self.stats = SitlStats()
        self._rows: list[np.ndarray] = []
        self._publisher = Publisher(links, self.config, self._dt_us, vehicle.sim)
        self._faults = FaultInjector(vehicle)
        self._commands = CommandHandler(self.config, self._publisher, self._faults, self._status_message, clock)
        self._companion_seen = asyncio.Event()
        self._expect_usec: int | None = None
        self._answer: asyncio.Future | None = None
        self._latest: Correction | None = None
        self._hold: _Hold | None = None  # the last compensation taken; None: none
        self._repeats = 0  # consecutive published samples whose pitch repeated the one before exactly
        self._unsent: list[int] = []  # samples queued, not yet sent
        self._rx_wall = 0.0  # arrival of the datagram being handled
        self._sent_wall: dict[int, float] = {}  # wall time each published sample left, by its time (us)
        self._latencies: list[float] = []  # round trips timed (s)
        self._measured: dict[int, float] = {}  # measured pitch by sample time (us), as the companion saw it, over correction_max_age_ms
        self._max_offset_rad = math.radians(self.config.correction_max_offset_deg)
        self._carry_tolerance_rad = math.radians(self.config.correction_carry_tolerance_deg)
        self._gyro_pitch: dict[int, float] = {}  # the gyro's integrated pitch by sample time (us), beside _measured
        self._gyro_integral = 0.0
        self._last_rate: tuple[int, float] | None = None
        self._refusal_logged_at = -math.inf
        self._newest: tuple[int, float] | None = None  # the newest published sample's time (us) and pitch
        self._flying = False
        self._t_first = self._cpu_first = 0.0
        self._timeout_logged_at = -math.inf
        self._ran = False
        self._imu_events: list[ImuEvent] = []  # px4: what the IMU selection did
        self._last_failover_text_s = -math.inf
        self._selector_verdict = {"gyro": -1, "accel": -1}
        self._imus_bad: tuple[tuple[bool, bool], ...] = ((False, False),) * vehicle.sim.imu_count if vehicle.sim.profile == "px4" else ()  # SYS_STATUS health

    # --- lifecycle ----------------------------------------------------------------

    async def __aenter__(self) -> MavlinkVehicle:
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close every link."""
        self._publisher.close()

    def endpoint(self, role: LinkRole) -> MavlinkEndpoint:
        """The MAVLink endpoint serving ``role`` (for counters)."""
        return self._publisher.endpoint(role)

    def trace(self) -> Trace:
        """The recorded trace (``record_trace=True``)."""
        names = self.vehicle.trace_names
        data = np.array(self._rows) if self._rows else np.empty((0, len(names)))
        return Trace(data, names)

    @property
    def faults(self) -> tuple[InjectedFault, ...]:
        """Every fault the run went through so far, scripted and commanded, in onset order."""
        return self._faults.history

    async def run(self, stop: asyncio.Event | None = None) -> SitlStats:
        """Serve until the duration is simulated or ``stop`` is set; returns the stats."""
        if self._ran:
            raise RuntimeError("a MavlinkVehicle runs once")
        self._ran = True
        stop = asyncio.Event() if stop is None else stop
        self._commands.boot_wall_s = self._clock()
        try:
            async with asyncio.TaskGroup() as tg:
                for ls in self._publisher.links:  # datagrams handled as they arrive, in the transport's callback
                    ls.endpoint.link.set_receiver(functools.partial(self._on_datagram, ls))
                tasks = [tg.create_task(self._wall_streams())]
                sim = tg.create_task(self._simulate())
                stopper = tg.create_task(stop.wait())
                await asyncio.wait((sim, stopper), return_when=asyncio.FIRST_COMPLETED)
                for t in (*tasks, sim, stopper):
                    t.cancel()
        finally:
            for ls in self._publisher.links:
                ls.endpoint.link.set_receiver(None)
            self._finish_stats()
        return self.stats

    def _finish_stats(self) -> None:
        s = self.stats
        if self._flying:
            s.wall_time_s = self._clock() - self._t_first
            s.cpu_time_s = time.process_time() - self._cpu_first
        s.sim_time_s = s.steps * self.vehicle.dt_s
        s.bad_frames = self._publisher.bad_frames
        drops = [update() for ls in self._publisher.links if (update := getattr(ls.endpoint.link, "update_kernel_drops", None)) is not None]
        s.kernel_drops = sum(d for d in drops if d is not None) if any(d is not None for d in drops) else None
        for ls in self._publisher.links:
            if ls.role is LinkRole.ONBOARD and ls.endpoint.signing is not None:
                es = ls.endpoint.stats
                s.signed_ok, s.bad_signature, s.unsigned_refused = es.signed_ok, es.bad_signature, es.unsigned_refused
        if self._latencies:
            lat = np.asarray(self._latencies) * 1e3
            s.latency_p50_ms, s.latency_p99_ms, s.latency_max_ms = (float(v) for v in np.percentile(lat, [50, 99, 100]))
            s.latency_samples = lat.size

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
        # the flight phase changes now: say so at once, ahead of the first sample, not at the next
        # 1 Hz tick, so that a companion waiting for armed and airborne sees every sample's phase
        # the same way whatever the wall clock did (lockstep stays deterministic)
        for mid in (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
            self._publisher.broadcast(self._status_message(mid))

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
        await self._publisher.flush()

    async def _lockstep_step(self) -> None:
        sample, t_us = self._sense_and_publish()
        if sample is None:  # px4: this step publishes nothing, there is nothing to answer
            self._actuate(t_us, None, expected=False)
            return
        loop = asyncio.get_running_loop()
        self._expect_usec = t_us
        self._answer = loop.create_future()
        self._send_samples()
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
                _, t_us = self._sense_and_publish()  # a published sample is the newest (_published)
                self._actuate(t_us, self._offset_correction(t_us, *self._newest) if self._newest is not None else None)
            self._send_samples()
            next_wall = anchor_wall + (self.vehicle.step_index - anchor_k) * dt / cfg.speed
            await self._sleep(max(0.0, next_wall - self._clock()))

    def _offset_correction(self, t_us: int, newest_us: int, newest_pitch_rad: float) -> Correction | None:
        """Real time: the newest usable correction, carried over to the newest sample as an offset.

        A correction refers to a sample the companion has seen, usually a step or
        two ago. Within ``correction_max_age_ms`` (against this step, ``t_us``) its
        offset (corrected minus measured pitch of that sample) is applied to the
        newest published sample (``newest_us``, ``newest_pitch_rad``: this step's
        in the paper profile, where every step publishes). None: there is none, and
        :meth:`_actuate` falls back to the hold of the last compensation.
        """
        c = self._latest
        if c is None or c.time_usec > newest_us or (t_us - c.time_usec) * 1e-3 > self.config.correction_max_age_ms:
            return None
        if c.time_usec == newest_us or not c.usable:
            return c
        then = self._measured.get(c.time_usec)
        if then is None:
            return None
        g_then, g_now = self._gyro_pitch.get(c.time_usec), self._gyro_pitch.get(newest_us)
        if g_then is not None and g_now is not None and not abs((newest_pitch_rad - then) - (g_now - g_then)) <= self._carry_tolerance_rad:
            # the measurement moved unlike the gyro between the corrected sample and the newest
            # (an outlier at either, or a new fault): that sample's offset does not hold here
            self.stats.corrections_not_carried += 1
            return None
        return dataclasses.replace(c, time_usec=newest_us, pitch_rad=newest_pitch_rad + (c.pitch_rad - then))

    def _held(self, t_us: int, newest_us: int, newest_pitch_rad: float) -> Correction | None:
        """The last compensation held to the newest sample while the companion is silent, for at
        most ``correction_hold_s`` after it (and within the plausibility bound of the
        measurement); None: the firmware flies on its measurement. A measurement that lives and
        moved as the gyro says since (within ``correction_carry_tolerance_deg``) keeps the
        compensation's offset (a bias exactly, a gain nearly, and no gyro drift); a frozen one
        (its value repeated exactly, FROZEN_REPEATS times running) or one that jumped (an
        outlier) is replaced by the compensation carried on by the gyro's integral (dead
        reckoning)."""
        h = self._hold
        if h is None:
            return None
        g_now = self._gyro_pitch.get(newest_us)
        if g_now is None or (t_us - h.time_usec) * 1e-6 > self.config.correction_hold_s:
            return None
        alive = self._repeats < FROZEN_REPEATS and abs(newest_pitch_rad - g_now - h.measured_on_gyro_rad) <= self._carry_tolerance_rad
        pitch = newest_pitch_rad + h.offset_rad if alive else h.on_gyro_rad + g_now
        if not abs(pitch - newest_pitch_rad) <= self._max_offset_rad:
            return None
        self.stats.steps_on_hold += 1
        return Correction(time_usec=newest_us, pitch_rad=pitch, quality=h.quality)

    def _sense_and_publish(self) -> tuple[ImuSample | None, int]:
        """Sense step k and queue what it publishes; (the sample, or None on a px4 step without one; the step's time in us)."""
        veh = self.vehicle
        pub = self._publisher
        for severity, text in self._faults.begin_step():
            pub.statustext(severity, text)
        self.stats.faults_injected = self._faults.injected
        row = veh.sense()
        for severity, text in self._faults.announcements(veh.step_index):
            pub.statustext(severity, text)
        if not pub.px4:
            sample = veh.sample()
            t_us = pub.publish_sample(sample, float(row[K.T_ALT_MEAS]))
            self._published(t_us, sample)
            return sample, t_us
        sample = veh.sample() if veh.published else None
        t_us = round(float(row[K.T_TIME]) * 1e6)
        attitude_time_s = float(row[K.T_ATT_TIME]) if sample is not None else None
        # each IMU's own sample for its SCALED_IMU; None for an IMU whose gyro and accelerometer
        # are both off (its vehicle_imu stopped, as a priority of 0 does: PX4's SCALED_IMUn is
        # built from vehicle_imu and goes silent)
        imus = [
            None if all(veh.imu_off(i)) else (row[K.T_IMU_PUB + 6 * i : K.T_IMU_PUB + 6 * i + 3], row[K.T_IMU_PUB + 6 * i + 3 : K.T_IMU_PUB + 6 * i + 6])
            for i in range(veh.sim.imu_count)
        ] if sample is not None else ()
        pub.publish_step(t_us, float(row[K.T_REF]), sample, float(row[K.T_ALT_MEAS]), attitude_time_s, int(row[K.T_SEL_GYRO]), imus, float(row[K.T_REF_ROLL]))
        if sample is not None:
            self._published(t_us, sample)
            self._imu_selection(row)
        return sample, t_us

    def _imu_selection(self, row: np.ndarray) -> None:
        """PX4's reports of the IMU selection: a failover as STATUSTEXT (EMERGENCY, one every 3 s at most); the EKF2
        selector's verdicts only in the log and the summary, as PX4 keeps them to its console."""
        t_s = float(row[K.T_TIME])
        self._imus_bad = tuple((row[K.T_GYRO_FLAGS + i] != 0.0, row[K.T_ACC_FLAGS + i] != 0.0) for i in range(len(self._imus_bad)))
        for e in failovers_of_row(row):
            self._imu_events.append(e)
            log.warning("IMU failover at %.3f s: %s (now IMU %d)", t_s, e.text().strip(), e.selected)
            if t_s - self._last_failover_text_s >= FAILOVER_TEXT_INTERVAL_S:
                self._publisher.statustext(mavlink.MAV_SEVERITY_EMERGENCY, e.text())
                self._last_failover_text_s = t_s
        for e in selector_events_of_row(row, self._selector_verdict):
            self._imu_events.append(e)
            log.warning("%s at %.3f s", e.text(), t_s)

    @property
    def imus_off(self) -> tuple[dict, ...]:
        """IMU sensors switched off by FAILURE_TYPE_OFF so far: ``{t_s, imu, sensor, cleared_t_s}``."""
        return self._faults.imus_off

    @property
    def imu_events(self) -> tuple[ImuEvent, ...]:
        """What the IMU selection did so far: failovers and the EKF2 selector's verdicts (px4 profile)."""
        return tuple(self._imu_events)

    def _published(self, t_us: int, sample: ImuSample) -> None:
        """A sample went out: its round trip starts with the next send, and a correction may refer
        to it for ``correction_max_age_ms`` (its pitch kept as the companion sees it, float32)."""
        self._unsent.append(t_us)
        self._newest = (t_us, sample.pitch_rad)
        measured, gyro = self._measured, self._gyro_pitch
        pitch32 = float(np.float32(sample.pitch_rad))
        self._repeats = self._repeats + 1 if measured and pitch32 == measured[next(reversed(measured))] else 0
        measured[t_us] = pitch32
        # the pitch the firmware's gyro says it turned through, sample to sample (Euler rate)
        if self._last_rate is not None:
            self._gyro_integral += self._last_rate[1] * (t_us - self._last_rate[0]) * 1e-6
        gyro[t_us] = self._gyro_integral
        self._last_rate = (t_us, sample.gyro_y_rad_s * math.cos(sample.roll_rad) - sample.gyro_z_rad_s * math.sin(sample.roll_rad))
        oldest = t_us - 1000 * (self.config.correction_max_age_ms + 1)
        while measured:
            first = next(iter(measured))
            if first >= oldest:
                break
            del measured[first]
            gyro.pop(first, None)

    def _actuate(self, t_us: int, corr: Correction | None, expected: bool = True) -> None:
        """Step the firmware on ``corr`` (None: its own measurement); a missing or failed one falls
        back to the hold of the last compensation (:meth:`_held`), except where ``expected`` is
        False (a lockstep px4 step without a sample: nothing to answer, the kernel carries the last
        external pitch on)."""
        veh = self.vehicle
        if expected and (corr is None or not corr.usable) and self._hold is not None and self._newest is not None:
            held = self._held(t_us, *self._newest)  # no (fresh) answer, or the answer 'failed'
            if held is not None:
                if corr is not None:
                    self.stats.corrections_rejected += 1
                corr = held
        if corr is not None and corr.usable:
            row = veh.actuate(corr.pitch_rad, corr.stamp_s)
            self.stats.corrections_used += 1
        else:
            if corr is not None:
                self.stats.corrections_rejected += 1
            row = veh.actuate()
        self.stats.steps += 1
        if row[K.T_EXT_USED] != 0.0:
            self.stats.steps_on_correction += 1
        if self.config.record_trace:
            self._rows.append(row.copy())
        self._publisher.publish_actuator_outputs(t_us, row[K.T_ROTOR_CMD : K.T_ROTOR_CMD + 4])

    # --- wall-clock streams ---------------------------------------------------------

    def _status_message(self, mid: int) -> mavlink.MAVLink_message:
        """The current HEARTBEAT, SYS_STATUS or EXTENDED_SYS_STATE."""
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return heartbeat_message(self._flying)
        if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return extended_sys_state_message(self._flying)
        load = 0
        if self._flying:
            wall = self._clock() - self._t_first
            load = min(1000, round(1000 * (time.process_time() - self._cpu_first) / wall)) if wall > 0 else 0
        return sys_status_message(load, self._publisher.bad_frames, self.stats.lockstep_timeouts, self._imus_bad)

    async def _wall_streams(self) -> None:
        builders = {mid: (lambda mid=mid: self._status_message(mid)) for mid in STATUS_MESSAGE_IDS}
        while True:
            wake = self._publisher.queue_wall_streams(self._clock(), builders)
            await self._publisher.flush()
            await self._sleep(max(0.0, wake - self._clock()))

    # --- receiving -------------------------------------------------------------------

    def _send_samples(self) -> None:
        """Send what is queued; the samples among it start their round trip now."""
        self._publisher.flush_nowait()
        if self._unsent:
            now = self._clock()
            for t_us in self._unsent:
                self._sent_wall[t_us] = now
            self._unsent.clear()

    def _on_datagram(self, ls: LinkState, data: bytes) -> None:
        self._rx_wall = self._clock()  # the round trip of a correction ends here, at its arrival
        for m in ls.endpoint.parse(data):
            try:
                self._handle(ls, m)
            except Exception:  # a message that trips a handler must not end the service
                self.stats.handler_errors += 1
                log.exception("error handling %s", m.get_type())
        self._publisher.flush_nowait()

    def _handle(self, ls: LinkState, m: mavlink.MAVLink_message) -> None:
        cfg = self.config
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (cfg.system_id, cfg.component_id):
            return  # our own frame echoed back
        target = (getattr(m, "target_system", 0), getattr(m, "target_component", 0))
        if cfg.forwarding and target != (cfg.system_id, cfg.component_id):
            raw = m.get_msgbuf()
            for other in self._publisher.links:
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
            else:
                self._refuse("corrections_foreign", f"ODOMETRY from {src[0]}/{src[1]}, not the companion {cfg.system_id}/{cfg.companion_component_id}")
        else:
            self._commands.handle(ls, m, src, target)

    def _refuse(self, counter: str, why: str) -> None:
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        now = self._clock()
        if now - self._refusal_logged_at >= 1.0:  # at most one line a second, the counters hold the rest
            log.warning("correction refused (%s): %s", counter.removeprefix("corrections_"), why)
            self._refusal_logged_at = now

    def _on_correction(self, m: mavlink.MAVLink_odometry_message) -> None:
        try:
            corr = decode_correction(m)
        except ValueError as exc:
            self.stats.corrections_rejected += 1
            log.debug("bad correction: %s", exc)
            return
        # the firmware's own check: a correction for a sample it published lately, near its own
        # measurement of that sample, or none (it then flies on its measurement)
        measured = self._measured.get(corr.time_usec)
        if measured is None:
            self._refuse("corrections_unknown", f"correction for t={corr.time_usec} us, no sample of the last {self.config.correction_max_age_ms:g} ms")
            return
        if corr.usable and not abs(corr.pitch_rad - measured) <= self._max_offset_rad:
            self._refuse("corrections_implausible", f"correction {math.degrees(corr.pitch_rad):.2f} deg against a measured {math.degrees(measured):.2f} deg (at most {self.config.correction_max_offset_deg:g} deg apart)")
            return
        sent = self._sent_wall.pop(corr.time_usec, None)
        if sent is not None:  # the round trip of that sample: sent, diagnosed, answered, arrived
            self._latencies.append(self._rx_wall - sent)
        while len(self._sent_wall) > _LATENCY_PENDING_MAX:  # samples never answered
            self._sent_wall.pop(next(iter(self._sent_wall)))
        if corr.usable and (self._latest is None or corr.time_usec >= self._latest.time_usec):
            # a compensation (the measurement changed) anchors the hold; the measurement handed
            # back ends it (the companion vouches for it again)
            if abs(corr.pitch_rad - measured) > HOLD_MIN_OFFSET_RAD and corr.time_usec in self._gyro_pitch:
                g = self._gyro_pitch[corr.time_usec]
                self._hold = _Hold(corr.time_usec, corr.pitch_rad - g, corr.pitch_rad - measured, measured - g, corr.quality)
            else:
                self._hold = None
        if self.config.lockstep:
            if self._answer is not None and corr.time_usec == self._expect_usec and not self._answer.done():
                self._answer.set_result(corr)
            else:
                self.stats.corrections_stale += 1
        elif self._latest is None or corr.time_usec > self._latest.time_usec:
            self._latest = corr
