"""The companion on one MAVLink link: :class:`Companion`, ``async with`` and :meth:`Companion.run`.

Its tasks, under one :class:`asyncio.TaskGroup`: receive (assemble one :class:`ImuSample` per
step from the autopilot's own messages, run the diagnoser, answer with an ODOMETRY correction
for that very sample, report the diagnoser's events), heartbeat (wall clock), stream requests
(MAV_CMD_SET_MESSAGE_INTERVAL until data flows) and the optional run-time limit.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from aftc_companion.apps.daemon.reports import (
    CORRECTION_QUALITY_FAILED,
    NAME_CONF,
    NAME_CORR,
    NAME_IMU,
    NAME_KIND,
    NAME_MEAS,
    NAME_SIZE,
    RESTORED_SEVERITY,
    detection_severity,
    detection_text,
    fault_command,
    imu_fault_bit,
    statustext_messages,
)
from aftc_companion.apps.daemon.settings import CompanionSettings
from aftc_companion.apps.daemon.stats import CompanionStats
from aftc_companion.core.diagnosis import MODE_FREE, WINDOW, Detection, Diagnoser, DiagnoserConfig, DiagnoserModels, FaultStatus, Observation, Revision
from aftc_companion.core.diagnosis.compensation import Correction
from aftc_companion.core.diagnosis.warmup import warm_up
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import IMU_CHANNELS
from aftc_companion.core.kernels import mode as kernel_mode
from aftc_companion.core.samples import ImuSample
from aftc_companion.io import sample_lane
from aftc_companion.io.hot_frames import HotMessage, hot_message_class
from aftc_companion.io.imu_failover import ImuFailover
from aftc_companion.io.imu_feed import ImuFeed
from aftc_companion.io.link import Link, MavlinkEndpoint, Signing
from aftc_companion.io.mavlink_codec import CORRECTION_QUALITY_TRUSTED, REQUIRED_MESSAGE_IDS, SAMPLE_MESSAGE_IDS, SCALED_IMU_IDS, CorrectionFramer, FlightPhase, ImuGroups, SampleAssembler, float32_or_nan, mavlink
from aftc_companion.io.models import load_models
from aftc_companion.io.processes import memory_mb, write_json_atomic
from aftc_companion.io.systemd import Notifier
from aftc_companion.io.tlog import TlogWriter

__all__ = ["Companion", "STREAM_MESSAGE_IDS", "warm_up"]

#: While a stuck sensor is compensated the state file is written at least this often (s of
#: sample time, ~0.2 ms a write): a daemon restarted in flight starts its witness where the
#: last one left it (the vehicle's firmware holds that compensation on its gyro meanwhile).
STUCK_SAVE_INTERVAL_S = 0.1

log = logging.getLogger("aftc_companion.daemon")

#: Streams the daemon asks for with MAV_CMD_SET_MESSAGE_INTERVAL; of them only ATTITUDE is
#: required (PX4 1.14 and later stream no ACTUATOR_CONTROL_TARGET, and a log may lack the rest).
STREAM_MESSAGE_IDS = SAMPLE_MESSAGE_IDS
#: Requests for a stream that stays silent while the required ones flow, before giving up on it.
OPTIONAL_STREAM_TRIES = 3
#: The flight phase's stream (landed state) and its rate (Hz): PX4 may not stream it by default.
PHASE_STREAM = (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0)
#: The classes of the sample messages hot_frames decodes (the daemon's per-frame fast path).
_HOT_TYPES = frozenset(hot_message_class(mid) for mid in SAMPLE_MESSAGE_IDS)
_ATT_PITCH = mavlink.MAVLink_attitude_message.ordered_fieldnames.index("pitch")  # in its flat values
#: The interpreter's GIL switch interval while the forests load on a worker thread (s).
MODELS_SWITCH_INTERVAL_S = 2e-4
#: HEARTBEAT says STANDBY when no sample came for this long (s of wall time).
SAMPLES_STALE_S = 2.0


class Companion:
    """The companion on one MAVLink link; use ``async with`` and :meth:`run`.

    Parameters
    ----------
    settings : the daemon's settings (the link itself is injected, not opened here).
    link : the link to the autopilot (UDP, serial or in memory).
    models : the diagnoser's forests; default: :func:`load_models` for ``settings.method``, now,
        unless ``models_loader`` is given.
    models_loader : for ours, load the forests only when a stream with the applied control
        starts the nominal engine (none beside a PX4): called then on a worker thread, off the
        sample path; the engine's decisions wait for them (the first comes ``warmup_s`` after the
        stream's start); a failure hands the stream to the model-free diagnosis, and is reported.
    clock : monotonic wall clock (s) for heartbeats, stream requests and latencies.
    warm : run :func:`warm_up` now (False: the caller did, before opening the link).
    notifier : systemd notifications (READY once serving, WATCHDOG, STOPPING); default from
        the environment (nothing outside systemd).
    """

    def __init__(
        self,
        settings: CompanionSettings,
        link: Link,
        *,
        models: DiagnoserModels | None = None,
        models_loader: Callable[[], DiagnoserModels] | None = None,
        clock: Callable[[], float] = time.perf_counter,
        warm: bool = True,
        notifier: Notifier | None = None,
    ) -> None:
        self.settings = settings
        self._clock = clock
        dcfg = DiagnoserConfig.for_method(settings.method)
        if models is None and models_loader is None:
            models = load_models(settings.method, settings.models_dir)
        self.models = models
        self._models_loader = models_loader
        self._models_wanted_at: float | None = None  # wall time the nominal engine asked for them
        self.diagnoser = Diagnoser(self.models, dcfg)
        self.diagnoser.on_models_wanted = self._want_models
        if warm:
            warm_up(self.models, dcfg)
        signing = Signing.from_file(settings.signing_key_file, accept_unsigned=settings.accept_unsigned) if settings.signing_key_file is not None else None
        self.endpoint = MavlinkEndpoint(link, settings.system_id, settings.component_id, signing=signing)
        self._correction_frame = CorrectionFramer(self.endpoint)
        self._imu_groups = ImuGroups()  # SCALED_IMU/2/3 joined by time for the IMU vote (the sample lane shares it)
        self._imu_feed = ImuFeed(self.diagnoser, self._imu_groups, on_imus=self._imus_changed)
        self._imu_mask = 0  # aftc_imu: the IMU channels with a confirmed fault (reports.imu_fault_bit)
        self._imu_streams_asked = False
        self._autopilot = (settings.system_id, settings.autopilot_component_id)
        self._assembler = SampleAssembler(*self._autopilot)
        self._phase = FlightPhase(*self._autopilot)
        self._last_sample_t = 0.0
        self._mode_reported: tuple[str, str | None] | None = None
        self._status_mode_seen: str | None = None  # the status mode and reason _report_mode last judged (by identity)
        self._status_reason_seen: str | None = None
        self._failures_reported = 0
        self._timelines_seen = (0, 0)  # the assembler's restarts and jumps the diagnosis has seen
        self._invalid_before_restarts = 0
        self._gaps_before_restarts = (0, 0)
        self._hole_steps_before_restarts = 0
        self._unreported_before_restarts: collections.Counter[str] = collections.Counter()
        self._gap_reported_at = -math.inf
        self._drops_reported = 0
        self._drops_said_at = -math.inf
        # the link's state shared with the sample lane (io.sample_lane): the autopilot's last MAVLink
        # sequence number, and what the lane counted (folded into the stats at the end)
        self._link = sample_lane.new_link()
        # the lane takes the autopilot's sample frames in one compiled call a datagram; not with
        # signing (the signature is checked in Python) nor a tlog (every frame is recorded)
        self._lane = sample_lane.Walk(self._assembler, self._link, *self._autopilot, self._imu_groups) if signing is None and settings.tlog is None else None
        self.stats = CompanionStats()
        self.detections: list[Detection] = []
        self._tlog: TlogWriter | None = None
        self._heard = asyncio.Event()  # anyone spoke: a udpin link can now send
        self._autopilot_seen = False
        self._last_stream_wall: dict[int, float] = {}
        self._next_named_us = 0
        self._named_interval_us = round(1e6 / settings.named_value_rate_hz) if settings.named_value_rate_hz > 0 else 0
        self._chunk_id = 0
        self._diagnosis_t0 = math.nan  # sample time the diagnosis (re)started at: its warm-up runs from there
        self._stuck_saved_t = -math.inf  # sample time the state file last took a stuck compensation's witness
        self._flown_changed = False  # a pitch other than the measured one sent since the last fault was reported
        self._standing: tuple[FaultKind, int, str] | None = None  # the standing fault's STATUSTEXT (kind, severity, text), repeated
        self._standing_said_at = -math.inf
        self._latency_sum_s = 0.0
        self._fault_command = fault_command(settings.on_fault_command, self._autopilot)
        self._failover = ImuFailover(self._autopilot) if settings.imu_failover else None
        self._max_offset_rad = math.radians(settings.correction_max_offset_deg)
        self._saved_state = self._read_state()
        self._notifier = Notifier() if notifier is None else notifier
        self._ran = False
        self._t0 = self._cpu0 = 0.0
        self._stream0 = (0.0, 0.0)

    # --- lifecycle -------------------------------------------------------------------

    async def __aenter__(self) -> Companion:
        if self.settings.tlog is not None:
            self._tlog = TlogWriter(self.settings.tlog)
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the link and the tlog (idempotent)."""
        self.endpoint.close()
        if self._tlog is not None:
            self._tlog.close()

    @property
    def status(self) -> FaultStatus:
        """The diagnoser's current snapshot."""
        return self.diagnoser.status

    async def run(self, stop: asyncio.Event | None = None) -> CompanionStats:
        """Serve until ``stop`` is set, ``duration_s`` has passed or the link closes; returns the stats."""
        if self._ran:
            raise RuntimeError("a Companion runs once")
        self._ran = True
        stop = asyncio.Event() if stop is None else stop
        self._t0, self._cpu0 = self._clock(), time.process_time()
        log.info(
            "companion ready: system %d component %d, autopilot component %d, method %s, link %s",
            self.settings.system_id, self.settings.component_id, self.settings.autopilot_component_id, self.settings.method, self.settings.connection,
            extra={"aftc": {"event": "ready", "connection": self.settings.connection, "method": self.settings.method}},
        )
        closed = asyncio.Event()
        notifier = self._notifier
        try:
            # every datagram is handled in the transport's callback: no queue, no task switch
            self.endpoint.link.set_receiver(self._on_datagram, closed.set)
            notifier.ready(f"serving {self.settings.connection}, method {self.settings.method}")
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._heartbeats()), tg.create_task(self._stream_requests())]
                if notifier.watchdog_s is not None:
                    tasks.append(tg.create_task(self._watchdog(notifier.watchdog_s)))
                waiters = [tg.create_task(closed.wait()), tg.create_task(stop.wait())]
                if self.settings.duration_s is not None:
                    waiters.append(tg.create_task(asyncio.sleep(self.settings.duration_s)))
                await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
                for t in (*tasks, *waiters):
                    t.cancel()
        finally:
            self.endpoint.link.set_receiver(None)
            notifier.stopping()
            if closed.is_set():
                log.warning("link closed")
            self._finish()
            notifier.close()
        return self.stats

    async def _watchdog(self, period_s: float) -> None:
        """systemd's watchdog, fed three times a period from the event loop: a loop that stops
        turning (a handler stuck) stops feeding it, and systemd restarts the service."""
        while True:
            self._notifier.watchdog()
            await asyncio.sleep(period_s / 3)

    def _finish(self) -> None:
        self._fold_lane()
        s = self.stats
        s.wall_time_s = self._clock() - self._t0
        s.cpu_time_s = time.process_time() - self._cpu0
        es = self.endpoint.stats
        s.frames_in, s.frames_out = es.frames_in, es.frames_out
        s.bad_frames, s.unknown_frames = es.bad_frames, es.unknown_frames
        s.signed_ok, s.bad_signature, s.unsigned_refused = es.signed_ok, es.bad_signature, es.unsigned_refused
        s.invalid_samples = self._invalid_before_restarts + self.diagnoser.invalid_samples
        s.unjoined = dict(self._assembler.unjoined)
        s.late_samples = self._assembler.late
        s.off_timeline_samples = self._assembler.off_timeline
        s.restarts, s.time_jumps = self._assembler.restarts, self._assembler.jumps
        s.mode, s.rate_hz = self.diagnoser.mode, self.diagnoser.rate_hz
        s.kernels = kernel_mode()
        s.decisions_without_models = self.diagnoser.decisions_without_models
        s.refused = dict(self.diagnoser.refused)
        s.numerical_failures = self.diagnoser.numerical_failures
        gaps = self.diagnoser.gaps
        s.gaps, s.samples_missing = self._gaps_before_restarts[0] + gaps[0], self._gaps_before_restarts[1] + gaps[1]
        s.hole_steps = self._hole_steps_before_restarts + self.diagnoser.hole_steps
        s.unreported = dict(self._unreported_before_restarts + collections.Counter(self.diagnoser.unreported))
        link_stats = getattr(self.endpoint.link, "stats", None)
        s.link_dropped_in = getattr(link_stats, "dropped_in", 0)
        self._check_kernel_drops()
        s.kernel_drops = self._kernel_drops()
        s.receive_buffer_bytes = getattr(link_stats, "receive_buffer_bytes", None)
        s.mean_latency_ms = 1e3 * self._latency_sum_s / s.samples if s.samples else 0.0
        mem = memory_mb()
        s.rss_mb, s.rss_anon_mb, s.peak_rss_mb = (v if math.isfinite(v) else None for v in (mem["rss"], mem["anon"], mem["peak"]))
        hop = self.diagnoser.config.hop_samples
        valid = s.samples - s.invalid_samples
        s.decisions_expected = max(0, (valid - WINDOW) // hop + 1) if valid >= WINDOW else 0
        if self._tlog is not None:
            self._tlog.flush()
        self._save_state()
        if self.settings.summary_json is not None:
            try:
                self.write_summary(self.settings.summary_json)
            except (OSError, ValueError) as exc:  # ValueError: a non-finite number
                log.error("cannot write the summary %s: %s", self.settings.summary_json, exc)
        log.info(s.summary_line(), extra={"aftc": {"event": "stats", **s.to_json()}})

    def summary(self) -> dict:
        """``{detections: [...], stats: {...}}``, as written to ``summary_json``."""
        return {"detections": [d.to_json() for d in self.detections], "stats": self.stats.to_json()}

    def write_summary(self, path: str | Path) -> None:
        """Write :meth:`summary` atomically (a reader never sees half a file)."""
        write_json_atomic(path, self.summary())

    # --- sending ------------------------------------------------------------------------

    def _queue(self, msg: mavlink.MAVLink_message) -> None:
        frame = self.endpoint.pack(msg)
        if self._tlog is not None:
            self._tlog.write(frame)
        self.endpoint.queue_raw(frame)

    def _queue_correction(self, t_us: int, pitch_rad: float, roll_rad: float, yaw_rad: float, quality: int) -> None:
        """The ODOMETRY answer of one sample: framed in one compiled call (the bytes pymavlink's
        message would pack, signed too, in a tenth of the time)."""
        frame = self._correction_frame(t_us, pitch_rad, roll_rad, yaw_rad, quality)
        if self._tlog is not None:
            self._tlog.write(frame)
        self.endpoint.queue_raw(frame)

    def _flush(self) -> None:
        if self.endpoint.pending:
            self.endpoint.flush_nowait()

    def system_status(self) -> int:
        """The HEARTBEAT's ``system_status``: CRITICAL while a confirmed fault is compensated
        (what the vehicle flies on is the companion's correction); ACTIVE while it diagnoses;
        STANDBY before the first sample, while the stream is silent (``SAMPLES_STALE_S``),
        during the diagnosis's warm-up (``warmup_s`` of samples after a start or reset: no
        decision yet) and while it takes none (disarmed, landed, settling, a stream it does not
        serve)."""
        status = self.diagnoser.status
        if status.kind.is_fault:
            return mavlink.MAV_STATE_CRITICAL
        if self.stats.samples == 0 or self._clock() - self._last_stream_wall.get(mavlink.MAVLINK_MSG_ID_ATTITUDE, -math.inf) > SAMPLES_STALE_S:
            return mavlink.MAV_STATE_STANDBY
        if not self._last_sample_t - self._diagnosis_t0 >= self.diagnoser.config.warmup_s:  # NaN: not started
            return mavlink.MAV_STATE_STANDBY
        if not status.diagnosing or status.mode == "off":
            return mavlink.MAV_STATE_STANDBY
        return mavlink.MAV_STATE_ACTIVE

    def _heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, self.system_status(), 3)

    def repeat_standing_fault(self) -> bool:
        """Once a heartbeat, off the sample path: the STATUSTEXT of the fault being compensated
        again, at most every ``fault_repeat_s`` of wall time (as PX4 repeats its failover
        messages; MAVProxy suppresses a repeat within 2 s, so 3 s shows each): a ground station
        that connected late, or a pilot who missed it, sees it. True when it was sent."""
        every = self.settings.fault_repeat_s
        kind = self.diagnoser.status.kind
        if every <= 0 or not kind.is_fault:  # nothing compensated: recovered, withdrawn or reset
            self._standing = None
            return False
        now = self._clock()
        if now - self._standing_said_at < every:
            return False
        if self._standing is None or self._standing[0] is not kind:
            # the fault in force is another than the last one said (e.g. a later one withdrawn):
            # its record, revisions applied
            det = next((d for d in reversed(self.detections) if d.kind is kind), None)
            if det is None:
                return False
            self._standing = (kind, detection_severity(det), detection_text(dataclasses.replace(det, size_est=det.size_final)))
        self._standing_said_at = now
        self._statustext(*self._standing[1:])
        self.stats.fault_repeats += 1
        self._flush()
        return True

    def _stand(self, kind: FaultKind, severity: int, text: str) -> None:
        """``text`` now says the standing fault ``kind`` (compensated), said just now; an outlier
        or an unknown anomaly (nothing compensated) leaves it, a return to normal ends it."""
        if kind in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.STUCK):
            self._standing = (kind, severity, text)
            self._standing_said_at = self._clock()
        elif kind is FaultKind.NORMAL:
            self._standing = None

    async def _heartbeats(self) -> None:
        # nothing goes out before somebody spoke: a udpin link has nowhere to send it
        await self._heard.wait()
        period = 1.0 / self.settings.heartbeat_rate_hz
        while True:
            self._queue(self._heartbeat())
            self.stats.heartbeats += 1
            self.repeat_standing_fault()
            if self._failover is not None:
                self._failover_due()
            self._flush()
            self._save_state()
            self._check_kernel_drops()
            await asyncio.sleep(period)

    def _ask_stream(self, mid: int, interval_us: float) -> None:
        """Queue MAV_CMD_SET_MESSAGE_INTERVAL of message ``mid`` to the autopilot."""
        self._queue(mavlink.MAVLink_command_long_message(*self._autopilot, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), interval_us, 0, 0, 0, 0, 0))

    def _wants_imu_streams(self) -> bool:
        """Each IMU's SCALED_IMU is wanted for the IMU vote: on, and the stream diagnosed model-free (a PX4's)."""
        return self.settings.imu_vote and self.diagnoser.mode == MODE_FREE

    async def _stream_requests(self) -> None:
        interval_us = float(round(1e6 / self.settings.stream_rate_hz))
        retry = self.settings.stream_retry_s
        tries: dict[int, int] = {}
        await self._heard.wait()
        while True:
            now = self._clock()
            # each IMU's own stream, for the IMU vote, once the stream is diagnosed model-free (a PX4's)
            imu_ids = SCALED_IMU_IDS if self._wants_imu_streams() else ()
            silent = [mid for mid in (*STREAM_MESSAGE_IDS, *imu_ids) if now - self._last_stream_wall.get(mid, -math.inf) > 2 * retry]
            required = any(mid in REQUIRED_MESSAGE_IDS for mid in silent)
            # a silent optional stream is asked for a few times, then left alone (the autopilot may not have it)
            ask = [mid for mid in silent if required or tries.get(mid, 0) < OPTIONAL_STREAM_TRIES]
            phase_mid, phase_hz = PHASE_STREAM
            if self.settings.flight_phase == "wait" and now - self._last_stream_wall.get(phase_mid, -math.inf) > 2 * retry and tries.get(phase_mid, 0) < OPTIONAL_STREAM_TRIES:
                tries[phase_mid] = tries.get(phase_mid, 0) + 1
                self._ask_stream(phase_mid, float(round(1e6 / phase_hz)))
            if ask:
                for mid in ask:
                    tries[mid] = tries.get(mid, 0) + 1
                    self._ask_stream(mid, interval_us)
                self.stats.stream_requests += 1
                log.debug("requesting streams at %g Hz (silent: %s)", self.settings.stream_rate_hz, silent)
            self._flush()
            await asyncio.sleep(retry)

    # --- receiving ----------------------------------------------------------------------

    def _on_datagram(self, data: bytes) -> None:
        t_rx = self._clock()
        self.stats.datagrams += 1
        if not self._heard.is_set():
            self._heard.set()
        if self._lane is not None and self.endpoint.parser_idle:
            self._through_lane(data, t_rx)
        else:
            self._messages(data, t_rx)
        self._flush()

    def _through_lane(self, data: bytes, t_rx: float) -> None:
        """A datagram through the sample lane: the autopilot's sample frames assembled and its
        SCALED_IMUs joined in compiled code, each sample and each attitude off the time line
        answered as it comes, each whole group of IMU samples voted on, any other frame (and
        what cannot be framed) handled as :meth:`_messages` handles it."""
        for code, start, end in self._lane.stops(data):
            if code == sample_lane.L_IMUS:
                try:
                    self._on_imus(self._imu_feed.joined())
                except Exception:  # malformed content must never end the service
                    self.stats.handler_errors += 1
                    log.exception("error handling an IMU sample")
            elif code == sample_lane.L_SAMPLE or code == sample_lane.L_DROPPED:
                try:
                    sample = self._assembler.taken(code)
                    if sample is not None:
                        self._on_sample(sample, t_rx)
                    elif not self._answer_dropped(self._assembler.out[1:4].tolist()):
                        continue
                except Exception:  # malformed content must never end the service
                    self.stats.handler_errors += 1
                    log.exception("error handling a sample")
                    continue
                self._flush()  # each answer leaves at once, and the sample's decision runs after it
                self._decide()
            else:
                self._messages(data[start:end], t_rx)
        link = self._link
        seen = int(link[sample_lane.L_SEEN])
        if seen:
            link[sample_lane.L_SEEN] = 0
            for kind, mid in enumerate(sample_lane.LANE_IDS):
                if seen >> kind & 1:
                    self._last_stream_wall[mid] = t_rx

    def _fold_lane(self) -> None:
        """The lane's frame counters into the stats and the endpoint's, and the IMU join's (read
        at the end)."""
        link = self._link
        counts = self.stats.sample_messages
        for kind, mid in enumerate(sample_lane.LANE_IDS):
            n = int(link[sample_lane.L_BY_KIND + kind])
            if n:
                name = mavlink.mavlink_map[mid].msgname
                if mid in SCALED_IMU_IDS:
                    self.stats.imu_messages += n
                else:
                    counts[name] = counts.get(name, 0) + n
                self.endpoint.stats.by_type[name] += n
            link[sample_lane.L_BY_KIND + kind] = 0
        self.stats.imu_groups = self._imu_groups.groups
        self.stats.imu_incomplete = self._imu_groups.incomplete
        self.stats.imu_relearns = self._imu_groups.relearns
        if self._failover is not None:
            self.stats.imu_failovers = [r.to_json() for r in self._failover.requests]
        self.endpoint.stats.frames_in += int(link[sample_lane.L_FRAMES_IN])
        self.stats.frames_lost += int(link[sample_lane.L_FRAMES_LOST])
        link[sample_lane.L_FRAMES_IN] = link[sample_lane.L_FRAMES_LOST] = 0

    def _messages(self, data: bytes, t_rx: float) -> None:
        """The messages of a datagram (or of a piece of one), each handled as it comes."""
        for m in self.endpoint.parse(data):
            try:
                # a sample frame that hot_frames decoded, from the autopilot: _handle's path for
                # it, inline (four of these a step at 1 kHz)
                answered = self._handle_hot(m, t_rx) if type(m) in _HOT_TYPES else self._handle(m, t_rx)
            except Exception:  # malformed content must never end the service
                self.stats.handler_errors += 1
                log.exception("error handling %s", m.get_type())
                continue
            if answered:  # a datagram may carry several steps: each answer leaves at once,
                self._flush()
                self._decide()  # and the sample's decision runs after it

    def _want_models(self) -> None:
        """The nominal engine started without its forests: load them on a worker thread (once)."""
        if self._models_wanted_at is not None or self._models_loader is None:
            return
        self._models_wanted_at = self._clock()
        log.info("the stream carries the applied control: loading the forests", extra={"aftc": {"event": "models_loading"}})
        # the loader holds the GIL in stretches; meanwhile the sample path asks for it back
        # within MODELS_SWITCH_INTERVAL_S instead of the interpreter's 5 ms
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(MODELS_SWITCH_INTERVAL_S)
        loop = asyncio.get_running_loop()
        loop.run_in_executor(None, self._load_models).add_done_callback(self._models_arrived)

    def _load_models(self):
        """The loader, on the worker thread, its own CPU time counted (``stats.models_load_cpu_s``)."""
        c0 = time.thread_time()
        try:
            return self._models_loader()
        finally:
            self.stats.models_load_cpu_s += time.thread_time() - c0

    def _models_arrived(self, fut: asyncio.Future) -> None:
        waited_ms = 1e3 * (self._clock() - (self._models_wanted_at or 0.0))
        sys.setswitchinterval(self._switch_interval)
        try:
            models = fut.result()
            self.diagnoser.provide_models(models)
        except Exception as exc:  # a model file damaged since the start, a wrong set: model-free
            why = f"{type(exc).__name__}: {exc}"
            log.error("the forests cannot be loaded (%s): the stream is diagnosed model-free", why, extra={"aftc": {"event": "models_unusable", "error": why}})
            self._statustext(mavlink.MAV_SEVERITY_ERROR, "AFTC: models unusable, model-free diagnosis")
            self.diagnoser.models_unusable(why)
            self._flush()
            return
        self.models = models
        self.stats.models_load_ms = round(waited_ms, 1)
        log.info("forests loaded in %.0f ms, off the sample path", waited_ms, extra={"aftc": {"event": "models_loaded", "ms": waited_ms}})

    def _sequence(self, seq: int) -> None:
        """An autopilot frame's sequence number: the frames lost on the way since the last one
        (the lane counts its own frames with the same kernel, on the same number)."""
        self.stats.frames_lost += sample_lane.sequence_gap(self._link, seq)

    def _handle_hot(self, m: HotMessage, t_rx: float) -> bool:
        """:meth:`_handle` of a sample message decoded by :mod:`~aftc_companion.io.hot_frames`
        (the same steps and counters), reading the frame's header bytes and the decoded values
        directly; messages from anyone but the autopilot take the general path."""
        buf = m.get_msgbuf()
        if (buf[5], buf[6]) != self._autopilot:
            return self._handle(m, t_rx)
        if self._tlog is not None:
            self._tlog.write(buf)
        self._sequence(buf[4])
        mid = m.msg_id
        counts = self.stats.sample_messages
        counts[m.msgname] = counts.get(m.msgname, 0) + 1
        self._last_stream_wall[mid] = t_rx
        sample = self._assembler.add_values(mid, m.values)
        if sample is not None:
            self._on_sample(sample, t_rx)
            return True
        v = m.values
        return self._answer_dropped((v[_ATT_PITCH], v[_ATT_PITCH - 1], v[_ATT_PITCH + 1]))

    def _answer_dropped(self, angles) -> bool:
        """An ATTITUDE the assembler dropped off the stream's time line (its sender may await an
        answer): answered as failed, with nothing to fly on; True when an answer was queued."""
        dropped = self._assembler.dropped_time_usec
        if dropped is None or not self.settings.send_correction:
            return False
        pitch, roll, yaw = angles
        self._queue_correction(dropped, _finite_or_zero(pitch), _finite_or_zero(roll), _finite_or_zero(yaw), CORRECTION_QUALITY_FAILED)
        self.stats.corrections_failed += 1
        return True

    def _decide(self) -> None:
        d = self.diagnoser
        if not d.decision_pending:
            return
        events = d.run_pending()
        if d.status.probabilities is not None:
            self.stats.decisions += 1
        self._report_events(events)

    def _handle(self, m: mavlink.MAVLink_message, t_rx: float) -> bool:
        """Handle one message; True when it completed a sample (an answer is queued)."""
        if self._tlog is not None:
            self._tlog.write(bytes(m.get_msgbuf()))
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.settings.system_id, self.settings.component_id):
            return False  # our own frame echoed back
        if src == self._autopilot:
            self._sequence(m.get_seq())
        mid = m.get_msgId()
        if mid in SAMPLE_MESSAGE_IDS:
            if src != self._autopilot:
                self.stats.spoofed += 1
                if self.stats.spoofed == 1 or self.stats.spoofed % 1000 == 0:
                    log.warning("ignoring %s from %d/%d: samples are accepted only from %d/%d (%d so far)", m.get_type(), *src, *self._autopilot, self.stats.spoofed)
                return False
            name = m.get_type()
            self.stats.sample_messages[name] = self.stats.sample_messages.get(name, 0) + 1
            self._last_stream_wall[mid] = t_rx
            sample = self._assembler.add(m)
            if sample is not None:
                self._on_sample(sample, t_rx)
                return True
            if self._assembler.dropped_time_usec is not None:  # an ATTITUDE off the time line (not yet a restart)
                return self._answer_dropped((m.pitch, m.roll, m.yaw))
        elif mid in SCALED_IMU_IDS:
            if src != self._autopilot:
                self.stats.spoofed += 1
                return False
            self._last_stream_wall[mid] = t_rx
            self.stats.imu_messages += 1
            self._on_imus(self._imu_feed.add(mid, m.time_boot_ms, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro)))
        elif mid in (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and src == self._autopilot and not self._autopilot_seen:
                self._autopilot_seen = True
                log.info("autopilot %d/%d found (type %d, autopilot %d)", *src, m.type, m.autopilot, extra={"aftc": {"event": "autopilot", "type": m.type, "autopilot": m.autopilot}})
            if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE and src == self._autopilot:
                self._last_stream_wall[mid] = t_rx
            if self._phase.add(m) and self.settings.flight_phase == "wait":
                self.diagnoser.set_flight_phase(self._phase.armed, self._phase.airborne, self._last_sample_t)
                log.info("flight phase: armed %s, airborne %s", self._phase.armed, self._phase.airborne, extra={"aftc": {"event": "phase", "armed": self._phase.armed, "airborne": self._phase.airborne}})
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            self._on_ack(m, src)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE and src == self._autopilot and self._failover is not None:
            self._on_param_value(m)
        return False

    def _on_ack(self, m: mavlink.MAVLink_command_ack_message, src: tuple[int, int]) -> None:
        if (m.target_system, m.target_component) not in ((0, 0), (self.settings.system_id, self.settings.component_id)):
            return
        key = f"{m.command}:{m.result}"
        self.stats.command_acks[key] = self.stats.command_acks.get(key, 0) + 1
        if m.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            log.info("COMMAND_ACK from %d/%d: command %d result %d", *src, m.command, m.result, extra={"aftc": {"event": "ack", "command": m.command, "result": m.result}})

    def _on_sample(self, s: ImuSample, t_rx: float) -> None:
        st = self.stats
        d = self.diagnoser
        st.samples += 1
        if st.samples & 63 == 1:  # CPU checkpoints of the stream, cheap enough to keep on
            if st.samples == 1:
                self._stream0 = (t_rx, time.process_time())
                self._diagnosis_t0 = s.time_s
                self._maybe_restore(s)
            else:
                st.stream_wall_s = t_rx - self._stream0[0]
                st.stream_cpu_s = time.process_time() - self._stream0[1]
        asm = self._assembler
        if asm.restarts != self._timelines_seen[0] or asm.jumps != self._timelines_seen[1]:
            self._restart_diagnosis(s)
        missing = d.samples_missing
        out = d.update(s)
        if d.samples_missing != missing:
            self._report_gap(s, d.samples_missing - missing)
        self._last_sample_t = s.time_s
        status = out.status
        if status.mode is not self._status_mode_seen or status.reason is not self._status_reason_seen or d.numerical_failures != self._failures_reported:
            self._report_mode(status)  # a change (or not judged yet): the full check
        t_us = round(s.time_s * 1e6)  # time_usec_of
        theta = out.theta_aftc_rad
        if self.settings.send_correction:
            pitch = s.pitch_rad
            if theta is not None and abs(theta - pitch) <= self._max_offset_rad:  # False for NaN
                if theta == pitch:
                    quality = CORRECTION_QUALITY_TRUSTED
                else:
                    quality = correction_quality(status, True)
                    self._flown_changed = True
                self._queue_correction(t_us, theta, s.roll_rad, s.yaw_rad, quality)
                st.corrections_sent += 1
                if quality < CORRECTION_QUALITY_TRUSTED:
                    st.corrections_unconfident += 1
            else:  # answered, but not with a pitch we stand behind: the vehicle flies on its own
                if theta is not None:
                    st.corrections_implausible += 1
                    if st.corrections_implausible == 1 or st.corrections_implausible % 1000 == 0:
                        log.warning("corrected pitch %.2f deg is %.2f deg from the measured one (at most %g): answered as failed (%d so far)",
                                    math.degrees(theta), math.degrees(abs(theta - pitch)), self.settings.correction_max_offset_deg, st.corrections_implausible)
                self._queue_correction(t_us, _finite_or_zero(pitch), _finite_or_zero(s.roll_rad), _finite_or_zero(s.yaw_rad), CORRECTION_QUALITY_FAILED)
                st.corrections_failed += 1
        latency = self._clock() - t_rx
        self._latency_sum_s += latency
        if 1e3 * latency > st.max_latency_ms:
            st.max_latency_ms = 1e3 * latency
        if latency > 1e-3:
            st.samples_over_1ms += 1
        if out.events:
            self._report_events(out.events)
        if status.kind is FaultKind.STUCK and self.settings.state_file is not None and s.time_s - self._stuck_saved_t >= STUCK_SAVE_INTERVAL_S:
            self._stuck_saved_t = s.time_s  # the witness moves with the vehicle: saved often while it stands in
            self._save_state()
        if self._named_interval_us and t_us >= self._next_named_us:
            self._named_values(t_us, status, s.pitch_rad, theta)
            nxt = self._next_named_us + self._named_interval_us
            self._next_named_us = nxt if nxt > t_us else t_us + self._named_interval_us

    def _report_events(self, events) -> None:
        changed = False
        for event in events:
            if isinstance(event, Observation):
                self._observed(event)
                continue
            if isinstance(event, Detection):
                self._report(event)
            else:
                self._report_revision(event)
            changed = True
        if changed:  # an observation changes no compensation: nothing to save
            self._save_state()

    def _observed(self, obs: Observation) -> None:
        """A change too small to matter (``min_report``): logged, nothing sent (the diagnoser
        counts it: ``stats.unreported`` at the end)."""
        log.info("below the reportable size: %s %.4g @%.3fs, not reported", obs.kind.label, obs.size_est, obs.t_s,
                 extra={"aftc": {"event": "unreported", **obs.to_json()}})

    # --- the compensation across restarts ---------------------------------------------

    def _read_state(self) -> dict | None:
        path = self.settings.state_file
        if path is None or not Path(path).exists():
            return None
        import json

        try:
            doc = json.loads(Path(path).read_text(encoding="utf-8"))
            if doc.get("version") != 1 or doc.get("system_id") != self.settings.system_id:
                raise ValueError("another version or vehicle")
            t_s = float(doc["t_s"])
            corrections = tuple(Correction(FaultKind.from_label(c["kind"]), float(c["value"])) for c in doc["corrections"])
            if not math.isfinite(t_s):
                raise ValueError("t_s not finite")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.stats.state_errors += 1
            log.warning("state file %s not used: %s", path, exc)
            return None
        return {"t_s": t_s, "corrections": corrections}

    def _save_state(self) -> None:
        path = self.settings.state_file
        if path is None or self.stats.samples == 0:
            return
        doc = {
            "version": 1,
            "system_id": self.settings.system_id,
            "t_s": self._last_sample_t,
            "corrections": [{"kind": c.kind.label, "value": c.value} for c in self.diagnoser.compensation],
        }
        try:
            write_json_atomic(path, doc)
        except (OSError, ValueError) as exc:
            self.stats.state_errors += 1
            if self.stats.state_errors == 1:
                log.error("cannot write the state file %s: %s", path, exc)

    def _maybe_restore(self, s: ImuSample) -> None:
        """The first sample: a compensation saved on this flight (the vehicle's clock went on,
        by at most state_max_gap_s) is taken back, else the file is left to be overwritten."""
        saved, self._saved_state = self._saved_state, None
        if saved is None or not saved["corrections"]:
            return
        gap = s.time_s - saved["t_s"]
        if not 0.0 < gap <= self.settings.state_max_gap_s:
            log.info("state file from another flight or too old (%.3f s before this sample): not restored", gap)
            return
        try:
            self.diagnoser.restore(saved["corrections"])
        except ValueError as exc:  # read, but not a compensation the diagnosis can take back
            self.stats.state_errors += 1
            log.warning("state file %s not used: %s", self.settings.state_file, exc)
            return
        self.stats.restored = len(saved["corrections"])
        c = saved["corrections"][-1]
        text = f"AFTC: restored {c.kind.label} {c.display():.3g}{' deg' if c.kind in (FaultKind.HARD_OVER, FaultKind.STUCK) else ''}"
        log.warning("restart in flight: %s (saved %.3f s before this sample)", text.removeprefix("AFTC: "), gap,
                    extra={"aftc": {"event": "restored", "corrections": [{"kind": x.kind.label, "value": x.value} for x in saved["corrections"]]}})
        self._statustext(RESTORED_SEVERITY, text)
        self._stand(c.kind, RESTORED_SEVERITY, text)

    def _report_mode(self, status: FaultStatus) -> None:
        """How the stream is diagnosed, once per change (not the flight phase: it is routine),
        and the first numerical failure."""
        d = self.diagnoser
        if d.numerical_failures > self._failures_reported:
            if self._failures_reported == 0:
                log.error("numerical failure in the diagnosis (%s): the sample passed uncorrected, the diagnosis restarted", d.first_failure, extra={"aftc": {"event": "numerical_failure", "error": d.first_failure}})
                self._statustext(mavlink.MAV_SEVERITY_ERROR, "AFTC: numerical failure, diagnosis restarted")
            self._failures_reported = d.numerical_failures
        if not d.rate_judged and status.mode != "off":
            return  # the engine may still hand over once the rate is known: one report, then
        self._status_mode_seen, self._status_reason_seen = status.mode, status.reason  # _on_sample's fast check
        phase_reasons = ("disarmed", "landed", "settling after takeoff")
        key = (status.mode, None if status.reason in phase_reasons else status.reason)
        if key == self._mode_reported:
            return
        self._mode_reported = key
        if self._wants_imu_streams() and not self._imu_streams_asked:
            # each IMU's own stream, at once (the stream-request task asks again while it is silent)
            self._imu_streams_asked = True
            for mid in SCALED_IMU_IDS:
                self._ask_stream(mid, float(round(1e6 / self.settings.stream_rate_hz)))
        rate = d.rate_hz
        text = f"AFTC: {status.mode} diagnosis" + (f" ({status.reason})" if key[1] else (f" at {rate:.0f} Hz" if rate else ""))
        log.info("diagnosis: %s", text.removeprefix("AFTC: "), extra={"aftc": {"event": "mode", "mode": status.mode, "reason": status.reason, "rate_hz": rate}})
        self._statustext(mavlink.MAV_SEVERITY_NOTICE if status.mode != "off" else mavlink.MAV_SEVERITY_WARNING, text)

    def _kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped for the link's socket since it was bound (None: unknown)."""
        return getattr(getattr(self.endpoint.link, "stats", None), "kernel_drops", None)

    def _check_kernel_drops(self) -> None:
        """Once a heartbeat: the kernel's drops for our socket; new ones are said (log,
        STATUSTEXT WARNING at most every 3 s): the samples in them are missing, the diagnosis
        steps over them and decides nothing on them."""
        update = getattr(self.endpoint.link, "update_kernel_drops", None)
        if update is None or update() is None:
            return
        drops = self._kernel_drops()
        if drops is not None and drops > self._drops_reported:
            new, self._drops_reported = drops - self._drops_reported, drops
            now = self._clock()
            if now - self._drops_said_at >= 3.0:
                self._drops_said_at = now
                log.warning("the kernel dropped %d datagrams (%d so far): the daemon did not read fast enough", new, drops,
                            extra={"aftc": {"event": "kernel_drops", "new": new, "total": drops}})
                self._statustext(mavlink.MAV_SEVERITY_WARNING, f"AFTC: {new} datagrams dropped, behind")

    def _report_gap(self, s: ImuSample, missing: int) -> None:
        """Samples went missing (lost on the link or by the kernel): logged, and said on the link
        at most once every 3 s; the diagnosis takes no decision until they have left its window."""
        now = self._clock()
        if now - self._gap_reported_at < 3.0:
            return
        self._gap_reported_at = now
        total = self.diagnoser.gaps
        log.warning("%d samples missing before t=%.3f s (%d in %d gaps so far): no decision until they have left the window",
                    missing, s.time_s, total[1], total[0], extra={"aftc": {"event": "gap", "t_s": s.time_s, "missing": missing}})
        self._statustext(mavlink.MAV_SEVERITY_WARNING, f"AFTC: {missing} samples lost, deciding paused")

    def _restart_diagnosis(self, s: ImuSample) -> None:
        """The stream's time line changed (the autopilot restarted, its clock went back; or the
        stream resumed after a gap of more than a second): start the diagnosis afresh, which
        then observes before it decides (DiagnoserConfig.warmup_s)."""
        a = self._assembler
        restarted = a.restarts != self._timelines_seen[0]
        self._timelines_seen = (a.restarts, a.jumps)
        self._invalid_before_restarts += self.diagnoser.invalid_samples
        gaps = self.diagnoser.gaps
        self._gaps_before_restarts = (self._gaps_before_restarts[0] + gaps[0], self._gaps_before_restarts[1] + gaps[1])
        self._hole_steps_before_restarts += self.diagnoser.hole_steps
        self._unreported_before_restarts.update(self.diagnoser.unreported)
        self.diagnoser.reset()
        self._next_named_us = 0
        self._diagnosis_t0 = s.time_s
        if restarted:
            log.warning("autopilot restarted (sample time went back to %.3f s): diagnosis reset", s.time_s, extra={"aftc": {"event": "autopilot_restart", "t_s": s.time_s}})
            self._statustext(mavlink.MAV_SEVERITY_INFO, "AFTC: autopilot restarted, diagnosis reset")
        else:
            log.warning("sample time jumped ahead to %.3f s (a gap in the stream): diagnosis reset", s.time_s, extra={"aftc": {"event": "time_jump", "t_s": s.time_s}})
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "AFTC: gap in the samples, diagnosis reset")

    def _named_values(self, t_us: int, status: FaultStatus, pitch_rad: float, theta_rad: float | None) -> None:
        t_ms = t_us // 1000
        size = math.nan if status.size_est is None else float32_or_nan(status.size_est)
        corr = math.nan if theta_rad is None else float32_or_nan(math.degrees(theta_rad))
        self._queue(mavlink.MAVLink_named_value_int_message(t_ms, NAME_KIND, int(status.kind)))
        self._queue(mavlink.MAVLink_named_value_float_message(t_ms, NAME_SIZE, size))
        self._queue(mavlink.MAVLink_named_value_float_message(t_ms, NAME_CONF, float32_or_nan(status.confidence)))
        self._queue(mavlink.MAVLink_named_value_float_message(t_ms, NAME_MEAS, float32_or_nan(math.degrees(pitch_rad))))
        self._queue(mavlink.MAVLink_named_value_float_message(t_ms, NAME_CORR, corr))
        self.stats.named_values += 5
        if self._imu_streams_asked:  # the IMU vote runs: its channels at fault too
            self._queue(mavlink.MAVLink_named_value_int_message(t_ms, NAME_IMU, self._imu_mask))
            self.stats.named_values += 1

    def _statustext(self, severity: int, text: str) -> None:
        self._chunk_id = self._chunk_id % 0xFFFF + 1
        for msg in statustext_messages(severity, text, self._chunk_id):
            self._queue(msg)
            self.stats.statustexts += 1

    def _report_revision(self, rev: Revision) -> None:
        """Identification ended: the record takes the refined size; a re-read class is announced
        (at a constant pitch a bias and a gain look alike)."""
        for i in range(len(self.detections) - 1, -1, -1):
            if self.detections[i] is rev.previous:
                self.detections[i] = rev.detection
                break
        det = rev.detection
        if not rev.reclassified:  # the repeats carry the refined size, the decision's time
            if self._standing is not None and self._standing[0] is det.kind and rev.reason == "identified":
                self._standing = (det.kind, self._standing[1], detection_text(dataclasses.replace(det, size_est=det.size_final)))
            return
        text = detection_text(dataclasses.replace(det, t_s=rev.t_s, size_est=det.size_final)).replace("AFTC: ", "AFTC: now ", 1)
        severity = detection_severity(det)
        self._statustext(severity, text)
        self._stand(det.kind, severity, text)
        log.warning("detection revised: %s (was %s)", text, rev.previous.kind.label, extra={"aftc": {"event": "revision", "was": rev.previous.kind.label, **det.to_json()}})

    def _on_imus(self, events) -> None:
        """The IMU vote's events of a group of every IMU's sample (:class:`ImuFeed`: the IMU as the
        autopilot numbers it, SCALED_IMU 0, SCALED_IMU2 1, SCALED_IMU3 2) reported."""
        for e in events:
            if isinstance(e, Observation):
                self._observed(e)
            elif isinstance(e, Detection):
                self._report(e)

    @staticmethod
    def _imus_changed(instances) -> None:
        log.info("IMUs streamed now: %s; the IMU vote starts afresh", ", ".join(f"imu{i}" for i in instances),
                 extra={"aftc": {"event": "imus", "imus": list(instances)}})

    def _report(self, det: Detection) -> None:
        """A confirmed detection: STATUSTEXT, the log, the configured command for a fault; the
        attitude output's also stands (repeated) and marks what the vehicle flies on; an IMU
        channel's (the IMU vote) compensates nothing: the vehicle flies on what PX4 selects."""
        self.detections.append(det)
        self.stats.detections += 1
        text = detection_text(det)
        on_imu = det.sensor in IMU_CHANNELS
        # a withdrawal of a fault whose correction never went out changed nothing: INFO
        severity = detection_severity(det, compensated=self._flown_changed)
        if det.kind.is_fault and not on_imu:
            self._flown_changed = False  # until a pitch other than the measured one is sent for it
        self._statustext(severity, text)
        if not on_imu:
            self._stand(det.kind, severity, text)
        log.log(
            logging.WARNING if det.kind.is_fault or on_imu else logging.INFO,
            "detection: %s", text,
            extra={"aftc": {"event": "detection", **det.to_json()}},
        )
        if on_imu and det.kind is FaultKind.NORMAL:  # the channel recovered
            self._imu_mask &= ~imu_fault_bit(det.imu, IMU_CHANNELS.index(det.sensor))
        if on_imu and det.kind.is_fault:
            self._imu_mask |= imu_fault_bit(det.imu, IMU_CHANNELS.index(det.sensor))
            if self._failover is not None:
                self._fail_over(det)
        if det.kind.is_fault and self._fault_command is not None:
            self._queue(self._fault_command)
            self.stats.commands_sent += 1
            what = f"{det.kind.label} of {det.sensor}" if on_imu else det.kind.label
            log.warning("sent %s (command %d) for the confirmed %s", self.settings.on_fault_command, self._fault_command.command, what,
                        extra={"aftc": {"event": "command", "command": self._fault_command.command}})

    # --- the IMU failover (imu_failover) -------------------------------------------------------

    def _fail_over(self, det: Detection) -> None:
        """A confirmed IMU channel fault: its IMU disabled by its priority parameter, where the
        failover's rules allow (io.imu_failover)."""
        fo = self._failover
        msg = fo.consider(det.kind, det.sensor, det.imu, self._imu_groups.instances, self._clock(), det.t_s)
        if msg is None:
            log.info("imu%s %s %s: not disabled (%s)", det.imu if det.imu is not None else "?", det.sensor, det.kind.label, fo.last_reason, extra={"aftc": {"event": "failover_skipped", "reason": fo.last_reason}})
            return
        self._queue(msg)
        name = msg.param_id.decode() if isinstance(msg.param_id, bytes) else msg.param_id
        log.warning("disabling imu%d: PARAM_SET %s 0", det.imu, name, extra={"aftc": {"event": "failover", "imu": det.imu, "parameter": name}})

    def _on_param_value(self, m: mavlink.MAVLink_param_value_message) -> None:
        r = self._failover.on_param_value(m)
        if r is None:
            return
        if r.outcome == "confirmed":
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"AFTC: imu{r.imu} disabled ({r.parameter} 0)")
            log.warning("imu%d disabled: the autopilot set %s to 0", r.imu, r.parameter, extra={"aftc": {"event": "failover_confirmed", **r.to_json()}})
        else:
            self._statustext(mavlink.MAV_SEVERITY_ERROR, f"AFTC: imu{r.imu} not disabled ({r.parameter} {r.answered_value})")
            log.error("imu%d not disabled: the autopilot answered %s = %s", r.imu, r.parameter, r.answered_value, extra={"aftc": {"event": "failover_refused", **r.to_json()}})

    def _failover_due(self) -> None:
        """Once a heartbeat: an unanswered PARAM_SET asked again, or given up (ERROR)."""
        again, given_up = self._failover.due(self._clock())
        for msg in again:
            self._queue(msg)
        for r in given_up:
            self._statustext(mavlink.MAV_SEVERITY_ERROR, f"AFTC: imu{r.imu} not disabled (no answer)")
            log.error("imu%d not disabled: no PARAM_VALUE for %s after %d requests", r.imu, r.parameter, r.tries, extra={"aftc": {"event": "failover_unanswered", **r.to_json()}})


def correction_quality(status: FaultStatus, changed: bool) -> int:
    """ODOMETRY.quality of an answer: 100 for the measurement itself (nothing changed) or a
    compensation the forest was sure of when it confirmed the fault; else that probability in
    per cent (1..99), and 50 for a measurement replaced by the witness before any fault is
    confirmed (the innovation gate). Below 100 means: a correction, not a certain one."""
    if not changed:
        return CORRECTION_QUALITY_TRUSTED
    if status.compensating:
        conf = status.confidence
        return CORRECTION_QUALITY_TRUSTED if conf >= 0.995 else max(1, min(99, round(100 * conf)))
    return 50


def _finite_or_zero(x: float) -> float:
    return x if math.isfinite(x) else 0.0
