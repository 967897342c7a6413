"""The vehicle's outgoing side: per-link message streams, paced in simulated or wall time.

Every link has its own table of periodic messages (:class:`LinkState`). The four sample
messages (HIGHRES_IMU, ATTITUDE, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET) and
ACTUATOR_OUTPUT_STATUS are paced in *simulated* time: each firmware step is one opportunity,
so a simulated second carries exactly the configured count whatever the wall clock does.
HEARTBEAT and SYS_STATUS are paced in *wall* time, so peers keep the link alive while a
lockstep run waits or crawls. MAV_CMD_SET_MESSAGE_INTERVAL and MAV_CMD_GET_MESSAGE_INTERVAL
change and read one link's table (:meth:`Publisher.set_interval`,
:meth:`Publisher.message_interval`).

:class:`Publisher` owns the links' states: it queues what is due, broadcasts STATUSTEXT and
flushes; it never sleeps (the vehicle's loops decide when to call it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from aftc_companion.core.samples import ImuSample
from aftc_companion.io.link import Link, MavlinkEndpoint
from aftc_companion.io.mavlink_codec import (
    SAMPLE_MESSAGE_IDS,
    actuator_control_target_message,
    actuator_output_status_message,
    attitude_message,
    attitude_target_message,
    highres_imu_message,
    mavlink,
    time_usec_of,
)
from sitl_shim.mavlink.config import LinkRole, MavlinkVehicleConfig, param_int

__all__ = ["SIM_STREAM_IDS", "WALL_STREAM_IDS", "Stream", "LinkState", "Publisher", "sample_message", "interval_us"]

log = logging.getLogger(__name__)

#: Streams paced in simulated time (one opportunity per firmware step).
SIM_STREAM_IDS = (*SAMPLE_MESSAGE_IDS, mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)
#: Streams paced in wall time.
WALL_STREAM_IDS = (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS)


@dataclass
class Stream:
    """One periodic message on one link: interval (-1 = disabled) and next due time."""

    default_us: int
    interval_us: int
    next_due: float = 0.0  # us of simulated time, or seconds of wall clock


@dataclass
class LinkState:
    """One link: its role, its MAVLink endpoint and its streams by message id."""

    role: LinkRole
    endpoint: MavlinkEndpoint
    streams: dict[int, Stream] = field(default_factory=dict)

    def sim_due(self, mid: int, t_us: int) -> bool:
        """Is message ``mid`` due at simulated time ``t_us``? If so, the next one is scheduled."""
        s = self.streams[mid]
        if s.interval_us < 0 or t_us < s.next_due:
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


def _link_state(role: LinkRole, link: Link, config: MavlinkVehicleConfig) -> LinkState:
    ls = LinkState(role, MavlinkEndpoint(link, config.system_id, config.component_id))
    onboard = role is LinkRole.ONBOARD
    sample_iv = interval_us(config.onboard_rate_hz if onboard else config.gcs_rate_hz)
    for mid in SAMPLE_MESSAGE_IDS:
        ls.streams[mid] = Stream(sample_iv, sample_iv)
    aos_iv = interval_us(config.onboard_actuator_output_rate_hz if onboard else config.gcs_actuator_output_rate_hz)
    ls.streams[mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS] = Stream(aos_iv, aos_iv)
    for mid in WALL_STREAM_IDS:
        iv = interval_us(config.heartbeat_rate_hz)
        ls.streams[mid] = Stream(iv, iv, next_due=-math.inf)
    return ls


def sample_message(mid: int, sample: ImuSample, altitude_m: float) -> mavlink.MAVLink_message:
    """One of the four sample messages of ``sample`` (see :mod:`aftc_companion.io.mavlink_codec`)."""
    if mid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
        return highres_imu_message(sample, altitude_m)
    if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
        return attitude_message(sample)
    if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
        return attitude_target_message(sample)
    return actuator_control_target_message(sample)


class Publisher:
    """Every link's streams: what is due is queued, :meth:`flush` sends it.

    Parameters
    ----------
    links : one link per role.
    config : stream rates and the vehicle's MAVLink identity.
    dt_us : firmware step (us of simulated time).
    """

    def __init__(self, links: Mapping[LinkRole, Link], config: MavlinkVehicleConfig, dt_us: int) -> None:
        self.links = [_link_state(role, link, config) for role, link in links.items()]
        self._dt_us = dt_us
        self.last_sample: tuple[ImuSample, float] | None = None  # the newest sample and its altitude (m)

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
        """Queue the sample messages due at the sample's time on each link; returns that time (us)."""
        self.last_sample = (sample, altitude_m)
        t_us = time_usec_of(sample)
        built: dict[int, mavlink.MAVLink_message] = {}
        for ls in self.links:
            for mid in SAMPLE_MESSAGE_IDS:
                if ls.sim_due(mid, t_us):
                    msg = built.get(mid)
                    if msg is None:
                        msg = built[mid] = sample_message(mid, sample, altitude_m)
                    ls.endpoint.queue(msg)
        return t_us

    def publish_actuator_outputs(self, t_us: int, rotor_cmd_rad_s) -> None:
        """Queue ACTUATOR_OUTPUT_STATUS of the step at ``t_us`` where it is due."""
        aos = mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
        msg = None
        for ls in self.links:
            if ls.sim_due(aos, t_us):
                msg = msg or actuator_output_status_message(t_us, rotor_cmd_rad_s)
                ls.endpoint.queue(msg)

    def current_sample_message(self, mid: int) -> mavlink.MAVLink_message | None:
        """Sample message ``mid`` of the newest sample; None before the first one."""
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

    async def flush(self) -> None:
        """Send what is queued, link by link."""
        for ls in self.links:
            if ls.endpoint.pending:
                await ls.endpoint.flush()

    # --- MAV_CMD_SET_MESSAGE_INTERVAL / MAV_CMD_GET_MESSAGE_INTERVAL --------------------

    def set_interval(self, ls: LinkState, msg_id: float, interval: float) -> int:
        """Change one stream of ``ls`` (interval in us, -1 disables, 0 restores the default); MAV_RESULT."""
        mid, iv = param_int(msg_id), param_int(interval)
        st = ls.streams.get(mid) if mid is not None else None
        if st is None or iv is None or iv < -1:
            return mavlink.MAV_RESULT_DENIED
        st.interval_us = st.default_us if iv == 0 else iv
        if mid in SIM_STREAM_IDS:
            st.next_due = time_usec_of(self.last_sample[0]) + self._dt_us if self.last_sample else 0
        else:
            st.next_due = -math.inf
        log.info("%s link: message %d interval %s", ls.role.value, mid, "disabled" if st.interval_us < 0 else f"{st.interval_us} us")
        return mavlink.MAV_RESULT_ACCEPTED

    def message_interval(self, ls: LinkState, msg_id: float) -> tuple[int, mavlink.MAVLink_message | None]:
        """(MAV_RESULT, MESSAGE_INTERVAL) of one stream of ``ls``: -1 disabled, 0 not available."""
        mid = param_int(msg_id)
        if mid is None or not 0 <= mid < 2**24:
            return mavlink.MAV_RESULT_DENIED, None
        st = ls.streams.get(mid)
        return mavlink.MAV_RESULT_ACCEPTED, mavlink.MAVLink_message_interval_message(mid, 0 if st is None else st.interval_us)
