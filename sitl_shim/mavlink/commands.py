"""What the autopilot answers: commands, parameters, TIMESYNC and PING, and the messages that say who it is.

:class:`CommandHandler` answers, on the link a request came in on, COMMAND_LONG and
COMMAND_INT (REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, SET/GET_MESSAGE_INTERVAL,
INJECT_FAILURE; every other command UNSUPPORTED), PARAM_REQUEST_LIST/READ/SET (a few INT32
parameters: MAV_SYS_ID and SYS_FAILURE_EN read-only; in the px4 profile SENS_IMU_MODE 1,
read-only, and each IMU's CAL_GYROn_PRIO and CAL_ACCn_PRIO, writable: a priority of 0 stops the
IMU as PX4's VehicleIMU does, :meth:`~sitl_shim.vehicle.Vehicle.set_imu_priority`), TIMESYNC
requests and PING requests (``docs/mavlink.md``, "Other protocol"). :func:`heartbeat_message`, :func:`sys_status_message`,
:func:`extended_sys_state_message` and :func:`autopilot_version_message` build the identity
and flight-phase messages from plain values.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from aftc_companion import __version__
from aftc_companion.core.faults import priority_parameter
from aftc_companion.io.mavlink_codec import bytewise_int32, int32_bytewise, mavlink
from sitl_shim.mavlink.config import MavlinkVehicleConfig, param_int
from sitl_shim.mavlink.failures import FaultInjector, fault_from_failure
from sitl_shim.mavlink.streams import LinkState, Publisher

__all__ = ["CommandHandler", "heartbeat_message", "sys_status_message", "extended_sys_state_message", "autopilot_version_message", "STATUS_MESSAGE_IDS"]

log = logging.getLogger(__name__)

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
_PARAM_MESSAGE_IDS = (mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_PARAM_SET)
_COMMAND_MESSAGE_IDS = (mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT)
#: The messages that say what the vehicle is and does, built on request by the vehicle's ``status_message``.
STATUS_MESSAGE_IDS = (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)


def heartbeat_message(flying: bool) -> mavlink.MAVLink_heartbeat_message:
    """PX4 quadrotor in STABILIZED; armed and ACTIVE while ``flying``, STANDBY before."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if flying:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    state = mavlink.MAV_STATE_ACTIVE if flying else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, _PX4_MAIN_MODE_STABILIZED << 16, state, 3)


def extended_sys_state_message(flying: bool) -> mavlink.MAVLink_extended_sys_state_message:
    """EXTENDED_SYS_STATE: a multirotor (VTOL state undefined), in the air while ``flying``, on the ground before.

    The simulated flight starts airborne; "flying" is from its first step on, as the armed
    flag of HEARTBEAT.
    """
    landed = mavlink.MAV_LANDED_STATE_IN_AIR if flying else mavlink.MAV_LANDED_STATE_ON_GROUND
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)


#: SYS_STATUS's bits of the gyro and accelerometer of IMU 0 and IMU 1 (MAVLink has none for a third), as PX4's
#: commander sets them (v1.12: SUBSYSTEM_TYPE_GYRO, _GYRO2, _ACC, _ACC2).
IMU_SENSOR_BITS = (
    (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO, mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
    (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO2, mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL2),
)


def sys_status_message(load_permille: int, bad_frames: int, lockstep_timeouts: int, imus_bad: tuple[tuple[bool, bool], ...] = ()) -> mavlink.MAVLink_sys_status_message:
    """SYS_STATUS: CPU load, bad frames (errors_comm), lockstep timeouts (errors_count1), the sensors present and healthy.

    ``imus_bad`` is (gyro bad, accelerometer bad) per IMU of the px4 profile, as its DataValidator says (no data,
    stale, timed out): the second IMU's sensors are present as GYRO2 / ACCEL2, and a bad sensor's health bit is
    cleared. A fault the validator does not see (a bias, a gain) leaves the health set: the firmware has no
    detector of its own, which is the companion's job.
    """
    present = health = _SENSORS
    for (gyro_bit, accel_bit), (gyro_bad, accel_bad) in zip(IMU_SENSOR_BITS, imus_bad):
        present |= gyro_bit | accel_bit
        health = (health | gyro_bit | accel_bit) & ~((gyro_bit if gyro_bad else 0) | (accel_bit if accel_bad else 0))
    return mavlink.MAVLink_sys_status_message(
        present, present, health,
        load_permille, 0xFFFF, -1, -1, 0, min(bad_frames, 0xFFFF),
        min(lockstep_timeouts, 0xFFFF), 0, 0, 0,
    )


def autopilot_version_message(system_id: int) -> mavlink.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION: MAVLink 2, COMMAND_INT, bytewise parameters; the package version as a dev build."""
    major, minor, patch = (int(p) for p in [*__version__.split("."), "0", "0"][:3])
    sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
    return mavlink.MAVLink_autopilot_version_message(_CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, _UID | system_id, [0] * 18)


def imu_priority_names(imus: int) -> list[tuple[str, int, str]]:
    """The IMU priority parameters of a vehicle with ``imus`` IMUs: (name, IMU, sensor), e.g.
    ("CAL_GYRO1_PRIO", 1, "gyro")."""
    return [(priority_parameter(i, sensor), i, sensor) for sensor in ("gyro", "accel") for i in range(imus)]


class CommandHandler:
    """Answers the requests addressed to the autopilot (see the module docstring).

    Parameters
    ----------
    config : the vehicle's identity (system and component id).
    publisher : the links' streams (message intervals, the newest sample).
    faults : where MAV_CMD_INJECT_FAILURE's accepted actions go.
    status_message : the current HEARTBEAT, SYS_STATUS or EXTENDED_SYS_STATE, by message id.
    clock : monotonic wall clock in seconds (TIMESYNC answers time since :attr:`boot_wall_s`).
    """

    def __init__(
        self,
        config: MavlinkVehicleConfig,
        publisher: Publisher,
        faults: FaultInjector,
        status_message: Callable[[int], mavlink.MAVLink_message],
        clock: Callable[[], float],
    ) -> None:
        self.config = config
        self.publisher = publisher
        self.faults = faults
        self._status_message = status_message
        self._clock = clock
        self.boot_wall_s = clock()
        self._params: list[list] = [
            ["MAV_SYS_ID", config.system_id],
            ["SYS_FAILURE_EN", 1],  # PX4's switch for MAV_CMD_INJECT_FAILURE: always on here
        ]
        #: the writable ones: name -> (IMU, sensor) of an IMU priority
        self._priorities: dict[str, tuple[int, str]] = {}
        sim = faults.vehicle.sim
        if sim.profile == "px4":
            self._params.append(["SENS_IMU_MODE", 1])  # PX4's hardware default: one estimator on the voted IMU
            for name, imu, sensor in imu_priority_names(sim.imu_count):
                self._params.append([name, -1])  # unset: the driver's default priority
                self._priorities[name] = (imu, sensor)

    def _for_us(self, target: tuple[int, int]) -> bool:
        return target[0] in (0, self.config.system_id) and target[1] in (0, self.config.component_id)

    def handle(self, ls: LinkState, m: mavlink.MAVLink_message, src: tuple[int, int], target: tuple[int, int]) -> None:
        """Answer ``m`` from ``src`` (system, component) on ``ls`` when it is a request for us; ignore it otherwise."""
        mid = m.get_msgId()
        if mid in _COMMAND_MESSAGE_IDS:
            if self._for_us(target):
                self._on_command(ls, m, src)
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:  # a request: answer with our boot time in ns (wall clock)
                now_ns = int((self._clock() - self.boot_wall_s) * 1e9) + 1
                ls.endpoint.queue(mavlink.MAVLink_timesync_message(now_ns, m.ts1))
        elif mid == mavlink.MAVLINK_MSG_ID_PING:
            if target == (0, 0):  # a request; a targeted one is an answer to someone
                ls.endpoint.queue(mavlink.MAVLink_ping_message(m.time_usec, m.seq, src[0], src[1]))
        elif mid in _PARAM_MESSAGE_IDS:
            if self._for_us(target):
                self._on_param(ls, m)

    def _on_command(self, ls: LinkState, m: mavlink.MAVLink_message, src: tuple[int, int]) -> None:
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
            replies.append(autopilot_version_message(self.config.system_id))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.publisher.set_interval(ls, params[0], params[1])
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result, reply = self.publisher.message_interval(ls, params[0])
            if reply is not None:
                replies.append(reply)
        elif cmd == mavlink.MAV_CMD_INJECT_FAILURE:
            result, actions = fault_from_failure(*params[:5], imus=self.faults.vehicle.sim.imu_count)
            if actions:
                result = self.faults.request(actions)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        log.debug("command %d (param1 %g) from %s on the %s link: result %d", cmd, params[0], src, ls.role.value, result)
        ls.endpoint.queue(mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))
        for r in replies:
            ls.endpoint.queue(r)

    def _request_message(self, msg_id: float, replies: list) -> int:
        mid = param_int(msg_id)
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            replies.append(autopilot_version_message(self.config.system_id))
        elif mid in STATUS_MESSAGE_IDS:
            replies.append(self._status_message(mid))
        elif mid in self.publisher.sample_ids:
            msg = self.publisher.current_sample_message(mid)
            if msg is None:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            replies.append(msg)
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_param(self, ls: LinkState, m: mavlink.MAVLink_message) -> None:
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
                self._set_param(indices[0], name, float(m.param_value))
        for i in indices:
            pid, value = self._params[i]
            ls.endpoint.queue(mavlink.MAVLink_param_value_message(pid.encode(), int32_bytewise(value), mavlink.MAV_PARAM_TYPE_INT32, n, i))

    def _set_param(self, index: int, name: str, value: float) -> None:
        """PARAM_SET of parameter ``index``: an IMU priority takes the int32 of the value's bytes
        (PX4 copies them, whatever the message's param_type; no range check, armed or not) and
        goes through the fault injector to the vehicle, which applies it as VehicleIMU does; the others are
        read-only (answered with their value unchanged)."""
        where = self._priorities.get(name)
        if where is None:
            log.info("PARAM_SET %s ignored: read-only", name)
            return
        v = bytewise_int32(value)
        self._params[index][1] = v
        self.faults.set_priority(*where, v)
        log.info("PARAM_SET %s = %d", name, v)
