"""The sample assembler and the IMU join as they were written in Python (until 2026-12-22), kept
as the tests' oracles for the compiled ones (``aftc_companion.io.sample_lane.assemble`` behind
``mavlink_codec.SampleAssembler``, ``sample_lane.imu_join`` behind ``mavlink_codec.ImuGroups``):
the same samples, groups, counters and drops, message for message."""

from __future__ import annotations

import math

import numpy as np

from aftc_companion.core.samples import PITCH_MOMENT_SCALE_NM, ImuSample, quaternion_to_euler
from aftc_companion.io.mavlink_codec import (
    _ATT_ANGLES,
    _ATT_RATES,
    _ATT_TIME,
    _CTL_CONTROLS,
    _CTL_GROUP,
    _ID_ATTITUDE,
    _ID_CONTROL,
    _ID_IMU,
    _ID_TARGET,
    _IMU_ACC,
    _IMU_GYRO,
    _IMU_TIME,
    _MG_M_S2,
    _MRAD_S,
    _TGT_Q,
    SAMPLE_MESSAGE_IDS,
    mavlink,
    message_values,
)


class PythonSampleAssembler:
    """The old SampleAssembler (see mavlink_codec.SampleAssembler for the rules it implements)."""

    def __init__(
        self,
        system_id: int | None = None,
        component_id: int | None = None,
        *,
        imu_max_age_s: float = 0.05,
        target_max_age_s: float = 0.25,
        control_max_age_s: float = 0.02,
        restart_jump_s: float = 1.0,
        confirm_samples: int = 3,
    ) -> None:
        for name, v in (("imu_max_age_s", imu_max_age_s), ("target_max_age_s", target_max_age_s), ("control_max_age_s", control_max_age_s), ("restart_jump_s", restart_jump_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        self.system_id = system_id
        self.component_id = component_id
        self.max_age_s = {
            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: imu_max_age_s,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: target_max_age_s,
            mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET: control_max_age_s,
        }
        if not (isinstance(confirm_samples, int) and confirm_samples >= 1):
            raise ValueError(f"confirm_samples must be a whole number >= 1, got {confirm_samples!r}")
        self.restart_jump_s = restart_jump_s
        self.confirm_samples = confirm_samples
        self.samples = 0
        self.late = 0
        self.restarts = 0
        self.jumps = 0
        self.off_timeline = 0
        #: the time (us) of the attitude just dropped as off the time line (its sender may await
        #: an answer for it), else None
        self.dropped_time_usec: int | None = None
        #: samples that lacked a stream (message name -> count), by the stream joined
        self.unjoined: dict[str, int] = {"HIGHRES_IMU": 0, "ATTITUDE_TARGET": 0, "ACTUATOR_CONTROL_TARGET": 0}
        self._reset()

    def _reset(self) -> None:
        self._latest: dict[int, tuple[float, tuple]] = {}  # stream -> (its time, its flat values)
        self._last_t = -math.inf
        self._chain: tuple[float, int] | None = None  # off the time line: the newest time, how many in a row

    def add(self, msg: mavlink.MAVLink_message) -> ImuSample | None:
        """Take one message; returns the sample an ATTITUDE completes, or None."""
        self.dropped_time_usec = None
        mid = msg.get_msgId()
        if mid not in SAMPLE_MESSAGE_IDS:
            return None
        if self.system_id is not None and msg.get_srcSystem() != self.system_id:
            return None
        if self.component_id is not None and msg.get_srcComponent() != self.component_id:
            return None
        return self.add_values(mid, message_values(msg))

    def add_values(self, mid: int, v: tuple) -> ImuSample | None:
        """:meth:`add` of a sample message (``mid`` one of SAMPLE_MESSAGE_IDS) from the configured
        source, given as its flat field values (:func:`message_values`): the daemon's path, which
        has checked both already and holds the values as the frame unpacked them."""
        self.dropped_time_usec = None
        if mid != _ID_ATTITUDE:
            self._latest[mid] = (v[0] * 1e-3 if mid == _ID_TARGET else v[0] * 1e-6, v)
            return None
        t_att = v[_ATT_TIME] * 1e-3
        imu = self._joined(_ID_IMU, t_att)
        t_s = t_att
        if imu is not None and abs(imu[0] - t_att) < 1e-3:
            # the estimate of this very IMU sample: its time to the microsecond, and its raw
            # gyro, which the estimator integrated (PX4's ATTITUDE rates are filtered)
            iv = imu[1]
            t_s = int(iv[_IMU_TIME]) * 1e-6
            gyro = (float(iv[_IMU_GYRO]), float(iv[_IMU_GYRO + 1]), float(iv[_IMU_GYRO + 2]))
        else:
            gyro = (float(v[_ATT_RATES]), float(v[_ATT_RATES + 1]), float(v[_ATT_RATES + 2]))
        if not self._on_timeline(t_s):
            return None
        self._last_t = t_s
        target = self._joined(_ID_TARGET, t_att)
        control = self._joined(_ID_CONTROL, t_att)
        if control is not None and (control[1][_CTL_GROUP] != 0 or not math.isfinite(control[1][_CTL_CONTROLS + 1])):
            control = None
        reference = reference_roll = math.nan
        if target is not None:
            try:
                reference_roll, reference, _ = quaternion_to_euler(target[1][_TGT_Q : _TGT_Q + 4])
            except ValueError:
                target = None
        unjoined = self.unjoined
        if imu is None:
            unjoined["HIGHRES_IMU"] += 1
        if target is None:
            unjoined["ATTITUDE_TARGET"] += 1
        if control is None:
            unjoined["ACTUATOR_CONTROL_TARGET"] += 1
        self.samples += 1
        nan = math.nan
        if imu is not None:
            iv = imu[1]
            acc = (float(iv[_IMU_ACC]), float(iv[_IMU_ACC + 1]), float(iv[_IMU_ACC + 2]))
        else:
            acc = (nan, nan, nan)
        return ImuSample(
            t_s,
            float(v[_ATT_ANGLES + 1]),
            float(v[_ATT_ANGLES]),
            float(v[_ATT_ANGLES + 2]),
            gyro[0],
            gyro[1],
            gyro[2],
            acc[0],
            acc[1],
            acc[2],
            reference,
            float(control[1][_CTL_CONTROLS + 1]) * PITCH_MOMENT_SCALE_NM if control is not None else nan,
            reference_roll,
        )

    def _on_timeline(self, t_s: float) -> bool:
        """Whether a sample at ``t_s`` is taken (see the class docstring); counts what is not."""
        last, jump = self._last_t, self.restart_jump_s
        if last < t_s <= last + jump or last == -math.inf:
            self._chain = None  # the old time line goes on: whatever was off it was an outlier
            return True
        if last - jump <= t_s <= last:
            self.late += 1
            return False
        chain = self._chain
        n = chain[1] + 1 if chain is not None and chain[0] < t_s <= chain[0] + jump else 1
        if n < self.confirm_samples:
            self._chain = (t_s, n)
            self.off_timeline += 1
            self.dropped_time_usec = round(t_s * 1e6) if 0.0 <= t_s < 1.8e13 else None
            return False
        # a new time line: the autopilot's boot clock began again, or the stream resumed after a
        # gap; the parts kept from before lie outside the new time's joining window
        self._chain = None
        if t_s < last:
            self.restarts += 1
        else:
            self.jumps += 1
        return True

    def _joined(self, mid: int, t_att: float) -> tuple[float, tuple] | None:
        """The newest message of a stream if it is recent enough for an attitude at ``t_att``."""
        part = self._latest.get(mid)
        if part is None or t_att - part[0] > self.max_age_s[mid] or part[0] - t_att > 1e-3:
            return None
        return part


class PythonImuGroups:
    """ImuGroups as it was written in Python: the same groups and counters (its docstring says the rules)."""

    _SCALE = np.array([_MRAD_S] * 3 + [_MG_M_S2] * 3)  # SCALED_IMU's units to SI, gyro then accelerometer

    def __init__(self, settle_s: float = 1.0) -> None:
        self.settle_s = settle_s
        self.groups = self.incomplete = self.unexpected = self.restarts = self.relearns = 0
        self._start()

    def _start(self) -> None:
        """A new time line: which IMUs are there is learnt again."""
        self.instances: tuple[int, ...] | None = None
        self._row: dict[int, int] = {}
        self._seen: set[int] = set()
        self._t0_ms: int | None = None
        self._t_ms: int | None = None
        self._have = 0  # rows filled for the time _t_ms
        self._raw = np.zeros((0, 6))
        self._si = np.zeros((0, 6))
        self._last_ms = -1
        self._whole_ms = -1  # the last whole time, or the settling's end

    def add(self, instance: int, time_ms: int, accel_mg, gyro_mrad_s) -> tuple[float, np.ndarray, np.ndarray] | None:
        if self._last_ms >= 0 and time_ms < self._last_ms - 1000:
            self.restarts += 1
            self._start()
        elif self.instances is not None and time_ms - self._whole_ms > 1000:  # an IMU fell silent
            self.relearns += 1
            self._start()
        if self.instances is None:
            if self._t0_ms is None:
                self._t0_ms = time_ms
            self._seen.add(instance)
            if time_ms - self._t0_ms < 1000 * self.settle_s:
                return None
            self.instances = tuple(sorted(self._seen))
            self._whole_ms = time_ms
            self._row = {i: r for r, i in enumerate(self.instances)}
            self._raw = np.zeros((len(self.instances), 6))
            self._si = np.zeros((len(self.instances), 6))
        row = self._row.get(instance)
        if row is None:
            self.unexpected += 1
            return None
        if self._t_ms != time_ms:
            if self._t_ms is not None and time_ms < self._t_ms:
                return None  # late: its time was given up already
            if self._have:
                self.incomplete += 1  # the last time never became whole
            self._t_ms, self._have = time_ms, 0
        raw = self._raw[row]
        raw[0], raw[1], raw[2] = gyro_mrad_s
        raw[3], raw[4], raw[5] = accel_mg
        self._have |= 1 << row
        if self._have != (1 << len(self.instances)) - 1:
            return None
        self._have = 0
        self._last_ms = time_ms
        self._whole_ms = time_ms
        self.groups += 1
        si = self._si
        np.multiply(self._raw, self._SCALE, out=si)
        return time_ms * 1e-3, si[:, :3], si[:, 3:]
