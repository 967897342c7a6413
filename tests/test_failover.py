"""The opt-in IMU failover's rules: which detection disables which IMU by which parameter, and how
the autopilot's answers (or their absence) end a request."""

from __future__ import annotations

import struct

import pytest

from aftc_companion.io.imu_failover import ImuFailover, priority_parameter
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.io.mavlink_codec import mavlink


def _echo(name: str, value: int) -> mavlink.MAVLink_param_value_message:
    return mavlink.MAVLink_param_value_message(name.encode(), struct.unpack("<f", struct.pack("<i", value))[0], mavlink.MAV_PARAM_TYPE_INT32, 10, 3)


def test_the_parameter_is_the_channels_sensor_of_that_imu():
    assert priority_parameter(1, "gyro_y") == "CAL_GYRO1_PRIO" and priority_parameter(2, "accel_z") == "CAL_ACC2_PRIO"


@pytest.mark.parametrize(
    ("kind", "imu", "imus", "reason"),
    [
        (FaultKind.OUTLIER, 0, (0, 1, 2), "no failover for outlier"),
        (FaultKind.UNKNOWN, 0, (0, 1, 2), "no failover for unknown"),
        (FaultKind.HARD_OVER, None, (0, 1), "which IMU failed is unknown"),
        (FaultKind.HARD_OVER, 2, (0, 1), "imu2 is not among the IMUs streamed"),
        (FaultKind.STUCK, 0, (0,), "imu0 is the last IMU in use"),
    ],
)
def test_no_failover_where_it_cannot_help(kind, imu, imus, reason):
    fo = ImuFailover((1, 1))
    assert fo.consider(kind, "gyro_x", imu, imus, 0.0) is None and fo.last_reason == reason and fo.requests == []


def test_a_failed_imu_is_disabled_once_and_never_the_last_one():
    fo = ImuFailover((1, 1))
    msg = fo.consider(FaultKind.STUCK, "accel_x", 1, (0, 1), 10.0)
    assert (msg.target_system, msg.target_component, msg.param_id, msg.param_type) == (1, 1, "CAL_ACC1_PRIO", mavlink.MAV_PARAM_TYPE_INT32)
    assert struct.unpack("<i", struct.pack("<f", msg.param_value))[0] == 0  # bytewise, as PX4 reads it
    assert fo.consider(FaultKind.NOISE, "gyro_z", 1, (0, 1), 10.5) is None and fo.last_reason == "imu1 is being disabled already"
    assert fo.consider(FaultKind.HARD_OVER, "gyro_z", 0, (0, 1), 11.0) is None and fo.last_reason == "imu0 is the last IMU in use"


def test_the_echo_confirms_or_refuses_and_silence_is_asked_again_then_given_up():
    fo = ImuFailover((1, 1), retry_s=1.0, tries=3)
    fo.consider(FaultKind.HARD_OVER, "gyro_y", 0, (0, 1, 2), 0.0)
    fo.consider(FaultKind.DRIFT, "accel_y", 1, (0, 1, 2), 0.0)
    assert fo.on_param_value(_echo("SYS_ID", 0)) is None
    r = fo.on_param_value(_echo("CAL_ACC1_PRIO", 50))  # PX4 kept another value
    assert (r.imu, r.outcome, r.answered_value) == (1, "refused", 50) and fo.disabled() == {0}
    assert fo.due(0.5) == ([], [])
    again, given_up = fo.due(1.0)
    assert [m.param_id for m in again] == ["CAL_GYRO0_PRIO"] and given_up == []
    fo.due(2.0)
    again, (r,) = fo.due(3.0)
    assert again == [] and (r.parameter, r.tries, r.outcome) == ("CAL_GYRO0_PRIO", 3, "unanswered")
    assert fo.on_param_value(_echo("CAL_GYRO0_PRIO", 0)) is None  # too late: nothing waits for it
    fo2 = ImuFailover((1, 1))
    fo2.consider(FaultKind.STUCK, "gyro_x", 2, (0, 1, 2), 0.0)
    r = fo2.on_param_value(_echo("CAL_GYRO2_PRIO", 0))
    assert (r.outcome, r.to_json()["tries"]) == ("confirmed", 1) and fo2.due(5.0) == ([], [])
