"""The vehicle's outgoing side: per-link message streams, paced in simulated or wall time.

Every link has its own table of periodic messages (:class:`LinkState`). The sample messages
and ACTUATOR_OUTPUT_STATUS are paced in *simulated* time, so a simulated second carries
exactly the configured count whatever the wall clock does. HEARTBEAT, SYS_STATUS and
EXTENDED_SYS_STATE are paced in *wall* time, so peers keep the link alive (and see the flight
phase) while a lockstep run waits or crawls. MAV_CMD_SET_MESSAGE_INTERVAL and
MAV_CMD_GET_MESSAGE_INTERVAL change and read one link's table
(:meth:`Publisher.set_interval`, :meth:`Publisher.message_interval`).

Which sample messages, by profile (``docs/mavlink.md``):

- paper: HIGHRES_IMU, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET and ATTITUDE, every step an
  opportunity, all stamped with the step's time;
- px4: HIGHRES_IMU (the selected IMU, its index in ``id``) and ATTITUDE only on the steps
  that publish a sample (up to ``rate_hz``; ATTITUDE stamped with the estimate's publication
  time), ATTITUDE_TARGET at the setpoint rate on any step, and no ACTUATOR_CONTROL_TARGET (PX4
  1.14 and later stream none); SCALED_IMU, SCALED_IMU2, SCALED_IMU3 (each IMU's own sample)
  off until a link asks for them with MAV_CMD_SET_MESSAGE_INTERVAL, as PX4 streams them only
  in its USB profile.

Within a step, ATTITUDE is queued after the other sample messages of that step: a companion
that assembles on ATTITUDE joins the newest of the others. As PX4 does, a requested rate
above what the topic is published at is capped there (the step rate, ``rate_hz``, or the
setpoint rate).

:class:`Publisher` owns the links' states: it queues what is due, broadcasts STATUSTEXT and
flushes; it never sleeps (the vehicle's loops decide when to call it).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from aftc_companion.core.samples import ImuSample
from aftc_companion.io.link import Link, MavlinkEndpoint, Signing
from aftc_companion.io.mavlink_codec import (
    actuator_control_target_message,
    actuator_output_status_message,
    attitude_message,
    attitude_target_message,
    SCALED_IMU_IDS,
    highres_imu_message,
    mavlink,
    scaled_imu_message,
    time_usec_of,
)
from sitl_shim.mavlink.config import LinkRole, MavlinkVehicleConfig, param_int
from sitl_shim.params import SimulationParams

__all__ = [
    "PAPER_SAMPLE_IDS",
    "PX4_SAMPLE_IDS",
    "WALL_STREAM_IDS",
    "Stream",
    "LinkState",
    "Publisher",
    "sample_message",
    "interval_us",
]

log = logging.getLogger(__name__)

_HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
_ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
_ACTUATOR_CONTROL_TARGET = mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
_ACTUATOR_OUTPUT_STATUS = mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
#: The sample messages of each profile, in the order they are queued within a step (ATTITUDE last).
PAPER_SAMPLE_IDS = (_HIGHRES_IMU, _ATTITUDE_TARGET, _ACTUATOR_CONTROL_TARGET, _ATTITUDE)
PX4_SAMPLE_IDS = (_HIGHRES_IMU, _ATTITUDE_TARGET, _ATTITUDE)
#: Streams paced in wall time.
WALL_STREAM_IDS = (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)


@dataclass
class Stream:
    """One periodic message on one link: interval (-1 = disabled) and next due time.

    ``min_us`` is the period the message's topic is published at (a requested interval is
    capped there); ``tolerance_us`` lets a sample that comes a little early count as due
    (the px4 profile's samples are not on a regular grid of steps).
    """

    default_us: int
    interval_us: int
    next_due: float = 0.0  # us of simulated time, or seconds of wall clock
    min_us: int = 1
    tolerance_us: int = 0


@dataclass
class LinkState:
    """One link: its role, its MAVLink endpoint and its streams by message id."""

    role: LinkRole
    endpoint: MavlinkEndpoint
    streams: dict[int, Stream] = field(default_factory=dict)

    def sim_due(self, mid: int, t_us: int) -> bool:
        """Is message ``mid`` due at simulated time ``t_us``? If so, the next one is scheduled."""
        s = self.streams[mid]
        if s.interval_us < 0 or t_us + s.tolerance_us < s.next_due:
            return False
        nxt = s.next_due + s.interval_us
        s.next_due = nxt if nxt > t_us else t_us + s.interval_us
        return True

    def wall_due(self, mid: int, now_s: float) -> bool:
        """Is message ``mid`` due at wall time ``now_s``? If so, the next one is scheduled."""
        s = self.streams[mid]
        if s.interval_us < 0 or now_s < s.next_due:
            return False
        nxt = s.next_due + s.interval_us * 1e-6
        s.next_due = nxt if nxt > now_s else now_s + s.interval_us * 1e-6
        return True


def interval_us(rate_hz: float) -> int:
    """The interval of a stream of ``rate_hz`` in whole microseconds (at least 1)."""
    return max(1, round(1e6 / rate_hz))


def _link_state(role: LinkRole, link: Link, config: MavlinkVehicleConfig, sim: SimulationParams) -> LinkState:
    onboard = role is LinkRole.ONBOARD
    signing = Signing.from_file(config.signing_key_file, accept_unsigned=config.accept_unsigned) if onboard and config.signing_key_file is not None else None
    ls = LinkState(role, MavlinkEndpoint(link, config.system_id, config.component_id, signing=signing))
    step_us = interval_us(1.0 / sim.firmware.dt_s)
    sample_us = interval_us(sim.stream_rate_hz)  # the topics' period: every step in the paper profile
    requested = config.onboard_rate_hz if onboard else config.gcs_rate_hz
    sample_iv = sample_us if requested is None else max(sample_us, interval_us(requested))
    if sim.profile == "px4":
        for mid in (_HIGHRES_IMU, _ATTITUDE):
            ls.streams[mid] = Stream(sample_iv, sample_iv, min_us=sample_us, tolerance_us=sample_us // 2)
        setpoint_us = interval_us(sim.px4.setpoint_rate_hz)
        target_iv = setpoint_us if requested is None else max(setpoint_us, interval_us(requested))
        ls.streams[_ATTITUDE_TARGET] = Stream(target_iv, target_iv, min_us=setpoint_us)
        for mid in SCALED_IMU_IDS[: sim.imu_count]:  # one per IMU the vehicle has; off until asked for
            ls.streams[mid] = Stream(-1, -1, min_us=sample_us, tolerance_us=sample_us // 2)
    else:
        for mid in PAPER_SAMPLE_IDS:
            ls.streams[mid] = Stream(sample_iv, sample_iv, min_us=step_us)
    aos_iv = interval_us(config.onboard_actuator_output_rate_hz if onboard else config.gcs_actuator_output_rate_hz)
    ls.streams[_ACTUATOR_OUTPUT_STATUS] = Stream(aos_iv, aos_iv, min_us=step_us)
    for mid in WALL_STREAM_IDS:
        iv = interval_us(config.heartbeat_rate_hz)
        ls.streams[mid] = Stream(iv, iv, next_due=-math.inf)
    return ls


def sample_message(mid: int, sample: ImuSample, altitude_m: float, attitude_time_s: float | None = None, imu_id: int = 0) -> mavlink.MAVLink_message:
    """One of the sample messages of ``sample`` (see :mod:`aftc_companion.io.mavlink_codec`).

    ATTITUDE is stamped with ``attitude_time_s`` when given (the px4 profile's publication
    time of the estimate), else with the sample's time; HIGHRES_IMU's ``id`` is ``imu_id``.
    """
    if mid == _HIGHRES_IMU:
        return highres_imu_message(sample, altitude_m, imu_id)
    if mid == _ATTITUDE:
        return attitude_message(sample if attitude_time_s is None else dataclasses.replace(sample, time_s=attitude_time_s))
    if mid == _ATTITUDE_TARGET:
        return attitude_target_message(sample)
    return actuator_control_target_message(sample)


def _setpoint_sample(time_s: float, reference_rad: float, reference_roll_rad: float = 0.0) -> ImuSample:
    """A sample carrying only the time and the setpoint, for ATTITUDE_TARGET on a step without a sample."""
    nan = math.nan
    return ImuSample(time_s, nan, nan, nan, nan, nan, nan, nan, nan, nan, reference_rad, nan, reference_roll_rad)


class Publisher:
    """Every link's streams: what is due is queued, :meth:`flush` sends it.

    Parameters
    ----------
    links : one link per role.
    config : stream rates and the vehicle's MAVLink identity.
    dt_us : firmware step (us of simulated time).
    sim : the simulated vehicle's parameters: its profile decides the sample messages.
    """

    def __init__(self, links: Mapping[LinkRole, Link], config: MavlinkVehicleConfig, dt_us: int, sim: SimulationParams | None = None) -> None:
        sim = SimulationParams() if sim is None else sim
        self.links = [_link_state(role, link, config, sim) for role, link in links.items()]
        self._dt_us = dt_us
        self.px4 = sim.profile == "px4"
        #: the sample messages this vehicle streams, in their order within a step
        self.sample_ids = PX4_SAMPLE_IDS if self.px4 else PAPER_SAMPLE_IDS
        self.sim_stream_ids = (*self.sample_ids, _ACTUATOR_OUTPUT_STATUS)
        self.last_sample: tuple[ImuSample, float, float | None, int] | None = None  # newest sample, its altitude (m), ATTITUDE's time (s), its IMU
        self._reference: tuple[int, float, float] | None = None  # px4: the newest step's time (us) and setpoint, pitch and roll (rad)

    def endpoint(self, role: LinkRole) -> MavlinkEndpoint:
        """The MAVLink endpoint serving ``role``."""
        for ls in self.links:
            if ls.role is role:
                return ls.endpoint
        raise KeyError(role)

    @property
    def bad_frames(self) -> int:
        """Malformed frames received on every link so far."""
        return sum(ls.endpoint.stats.bad_frames for ls in self.links)

    def close(self) -> None:
        for ls in self.links:
            ls.endpoint.close()

    # --- simulated time ------------------------------------------------------------

    def publish_sample(self, sample: ImuSample, altitude_m: float) -> int:
        """Paper profile: queue the sample messages due at the sample's time on each link; returns that time (us)."""
        return self.publish_step(time_usec_of(sample), sample.reference_pitch_rad, sample, altitude_m)

    def publish_step(
        self,
        t_us: int,
        reference_rad: float,
        sample: ImuSample | None,
        altitude_m: float,
        attitude_time_s: float | None = None,
        imu_id: int = 0,
        imu_samples: Sequence[tuple[Sequence[float], Sequence[float]] | None] = (),
        reference_roll_rad: float = 0.0,
    ) -> int:
        """Queue what is due at step time ``t_us`` on each link, ATTITUDE last; returns ``t_us``.

        ``sample`` is the sample the step publishes (None on a px4 step that publishes none);
        ``reference_rad`` and ``reference_roll_rad`` the setpoint in force (ATTITUDE_TARGET, px4 profile: on any step);
        ``imu_id`` the IMU the sample's gyro comes from (HIGHRES_IMU's ``id``); ``imu_samples``
        each IMU's own (gyro, accelerometer) sample of the step (SCALED_IMU, _IMU2, _IMU3), None
        for an IMU that is stopped (nothing sent for it).
        """
        if sample is not None:
            self.last_sample = (sample, altitude_m, attitude_time_s, imu_id)
        self._reference = (t_us, reference_rad, reference_roll_rad)
        built: dict[int, mavlink.MAVLink_message] = {}
        for ls in self.links:
            for mid in self.sample_ids:
                if sample is None and mid != _ATTITUDE_TARGET:
                    continue
                if ls.sim_due(mid, t_us):
                    msg = built.get(mid)
                    if msg is None:
                        msg = built[mid] = self._build(mid, sample, altitude_m, attitude_time_s, t_us, reference_rad, imu_id, reference_roll_rad)
                    ls.endpoint.queue(msg)
            if sample is not None:
                for i, own in enumerate(imu_samples):
                    mid = SCALED_IMU_IDS[i]
                    if own is not None and mid in ls.streams and ls.sim_due(mid, t_us):
                        msg = built.get(mid)
                        if msg is None:
                            msg = built[mid] = scaled_imu_message(i, sample.time_s, *own)
                        ls.endpoint.queue(msg)
        return t_us

    def _build(self, mid: int, sample: ImuSample | None, altitude_m: float, attitude_time_s: float | None, t_us: int, reference_rad: float, imu_id: int = 0, reference_roll_rad: float = 0.0) -> mavlink.MAVLink_message:
        if mid == _ATTITUDE_TARGET and (self.px4 or sample is None):
            return attitude_target_message(_setpoint_sample(t_us * 1e-6, reference_rad, reference_roll_rad))
        assert sample is not None
        return sample_message(mid, sample, altitude_m, attitude_time_s, imu_id)

    def publish_actuator_outputs(self, t_us: int, rotor_cmd_rad_s) -> None:
        """Queue ACTUATOR_OUTPUT_STATUS of the step at ``t_us`` where it is due."""
        msg = None
        for ls in self.links:
            if ls.sim_due(_ACTUATOR_OUTPUT_STATUS, t_us):
                msg = msg or actuator_output_status_message(t_us, rotor_cmd_rad_s)
                ls.endpoint.queue(msg)

    def current_sample_message(self, mid: int) -> mavlink.MAVLink_message | None:
        """Sample message ``mid`` of the newest sample (or setpoint); None before the first one."""
        if mid == _ATTITUDE_TARGET and self.px4:
            if self._reference is None:
                return None
            return attitude_target_message(_setpoint_sample(self._reference[0] * 1e-6, self._reference[1], self._reference[2]))
        if self.last_sample is None:
            return None
        return sample_message(mid, *self.last_sample)

    # --- wall time -------------------------------------------------------------------

    def queue_wall_streams(self, now_s: float, builders: Mapping[int, Callable[[], mavlink.MAVLink_message]]) -> float:
        """Queue the wall-time messages due at ``now_s``; returns when the next one is due (at most 1 s on)."""
        wake = now_s + 1.0
        for ls in self.links:
            for mid in WALL_STREAM_IDS:
                st = ls.streams[mid]
                if st.interval_us < 0:
                    continue
                if ls.wall_due(mid, now_s):
                    ls.endpoint.queue(builders[mid]())
                wake = min(wake, st.next_due)
        return wake

    # --- every link ------------------------------------------------------------------

    def broadcast(self, msg: mavlink.MAVLink_message) -> None:
        """Queue ``msg`` on every link."""
        for ls in self.links:
            ls.endpoint.queue(msg)

    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (at most 50 characters) on every link."""
        self.broadcast(mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0))

    def flush_nowait(self) -> None:
        """Send what is queued, link by link."""
        for ls in self.links:
            if ls.endpoint.pending:
                ls.endpoint.flush_nowait()

    async def flush(self) -> None:
        """:meth:`flush_nowait`, for callers in a coroutine."""
        self.flush_nowait()

    # --- MAV_CMD_SET_MESSAGE_INTERVAL / MAV_CMD_GET_MESSAGE_INTERVAL --------------------

    def set_interval(self, ls: LinkState, msg_id: float, interval: float) -> int:
        """Change one stream of ``ls`` (interval in us, -1 disables, 0 restores the default); MAV_RESULT."""
        mid, iv = param_int(msg_id), param_int(interval)
        st = ls.streams.get(mid) if mid is not None else None
        if st is None or iv is None or iv < -1:
            return mavlink.MAV_RESULT_DENIED
        st.interval_us = st.default_us if iv == 0 else (iv if iv < 0 else max(iv, st.min_us))  # capped at the topic's rate
        if mid in self.sim_stream_ids:
            st.next_due = self._last_step_us() + self._dt_us if self._reference is not None else 0
        else:
            st.next_due = -math.inf
        log.info("%s link: message %d interval %s", ls.role.value, mid, "disabled" if st.interval_us < 0 else f"{st.interval_us} us")
        return mavlink.MAV_RESULT_ACCEPTED

    def _last_step_us(self) -> int:
        return self._reference[0] if self._reference is not None else 0

    def message_interval(self, ls: LinkState, msg_id: float) -> tuple[int, mavlink.MAVLink_message | None]:
        """(MAV_RESULT, MESSAGE_INTERVAL) of one stream of ``ls``: -1 disabled, 0 not available."""
        mid = param_int(msg_id)
        if mid is None or not 0 <= mid < 2**24:
            return mavlink.MAV_RESULT_DENIED, None
        st = ls.streams.get(mid)
        return mavlink.MAV_RESULT_ACCEPTED, mavlink.MAVLink_message_interval_message(mid, 0 if st is None else st.interval_us)
