"""An autopilot's SCALED_IMU, SCALED_IMU2 and SCALED_IMU3 into a diagnoser's IMU vote.

One path for the daemon (live, its sample lane or its Python) and for ``aftc replay`` (a tlog
that holds them, as the daemon's own ``tlog`` does): the messages joined into one sample of
every IMU by time (:class:`~aftc_companion.io.mavlink_codec.ImuGroups`), each whole group into
:meth:`Diagnoser.update_imu_array <aftc_companion.core.diagnosis.Diagnoser.update_imu_array>`,
the vote restarted whenever the join learns its IMUs again (one fell silent, was disabled, or
the autopilot restarted), and each event's IMU the autopilot's instance (SCALED_IMU is 0,
SCALED_IMU2 1, SCALED_IMU3 2), not the vote's row.
"""

from __future__ import annotations

import dataclasses

from aftc_companion.io import sample_lane
from aftc_companion.io.mavlink_codec import SCALED_IMU_IDS, ImuGroups

__all__ = ["ImuFeed"]


class ImuFeed:
    """The IMU streams of one autopilot into ``diagnoser``'s vote (module docstring).

    ``groups`` is the join (the daemon shares its with its sample lane); :meth:`add` takes one
    message's fields, :meth:`joined` the group the join (or the lane) completed. Both return the
    vote's events with the autopilot's IMU numbers. ``on_imus(instances)`` is told the IMUs
    each time the vote restarts on a new set.
    """

    def __init__(self, diagnoser, groups: ImuGroups | None = None, on_imus=None) -> None:
        self.diagnoser = diagnoser
        self.groups = groups if groups is not None else ImuGroups()
        self.on_imus = on_imus
        self._seen = (0.0, 0.0)  # the join's restarts and relearns the vote has seen

    def add(self, msgid: int, time_boot_ms: int, accel_mg, gyro_mrad_s) -> tuple:
        """One SCALED_IMU/2/3 message (its id and fields); the vote's events, if it completed a group."""
        if self.groups.add(SCALED_IMU_IDS.index(msgid), time_boot_ms, accel_mg, gyro_mrad_s) is None:
            return ()
        return self.joined()

    def joined(self) -> tuple:
        """The group just completed into the vote; its events with the autopilot's IMU numbers."""
        groups = self.groups
        js = groups.state
        if js[sample_lane.J_RELEARNS] != self._seen[1] or js[sample_lane.J_RESTARTS] != self._seen[0]:
            self._seen = (js[sample_lane.J_RESTARTS], js[sample_lane.J_RELEARNS])
            self.diagnoser.restart_imu_vote()
            if self.on_imus is not None:
                self.on_imus(groups.instances or ())
        events = self.diagnoser.update_imu_array(*groups.joined_array())
        if not events:
            return events
        instances = groups.instances
        if instances is None or all(i == row for row, i in enumerate(instances)):
            return events
        return tuple(dataclasses.replace(e, imu=instances[e.imu]) if e.imu is not None else e for e in events)
