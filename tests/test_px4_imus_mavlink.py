"""The px4 profile's IMUs over MAVLink: SCALED_IMU/2/3 on request, gyro and accelerometer failures injected as on
a PX4 (MAV_CMD_INJECT_FAILURE), the failover reported as PX4 reports it, HIGHRES_IMU from the selected IMU."""

from __future__ import annotations

import asyncio
import json
import math
import struct

import numpy as np
import pytest

from aftc_companion.io import mavlink_codec as codec
from aftc_companion.io.mavlink_codec import mavlink
from sitl_shim import kernel as K
from sitl_shim.mavlink import MavlinkVehicleConfig
from sitl_shim.mavlink.summary import vehicle_summary
from sitl_shim.params import SimulationParams
from sitl_shim.vehicle import Vehicle

from tests.conftest import DT_S
from tests.mavlink_peers import command_long
from tests.test_mavlink_vehicle import LONG_TIMEOUT_MS, REFERENCE, SEED, Harness, _heartbeat, _run

RATE_HZ = 250.0
STEPS = 1500
STUCK_AT_STEP = 600  # the GCS's INJECT_FAILURE goes out on the first sample at or after it
OFF_AT_STEP = 1000
GYRO, ACCEL = mavlink.FAILURE_UNIT_SENSOR_GYRO, mavlink.FAILURE_UNIT_SENSOR_ACCEL


async def _companion(h: Harness, received: list, assembled: list | None = None):
    """The onboard companion: every message it receives kept in ``received`` (the samples it assembles in
    ``assembled``), every sample answered with its own attitude."""
    asm = codec.SampleAssembler(system_id=1, component_id=1)
    await h.companion.send(_heartbeat())
    while True:
        for m in await h.companion.recv():
            received.append(m)
            smp = asm.add(m)
            if smp is not None:
                if assembled is not None:
                    assembled.append(smp)
                h.companion.queue(codec.correction_message(codec.time_usec_of(smp), smp.pitch_rad, smp.roll_rad, smp.yaw_rad))
        await h.companion.flush()


@pytest.fixture(scope="module")
def three_imus():
    """A px4 lockstep flight with three IMUs: the GCS asks for SCALED_IMU2 and SCALED_IMU3 at 50 Hz, then freezes IMU 0's gyro
    (STUCK, instance 1) at 0.6 s and switches IMU 0's accelerometer off (OFF, instance 1) at 1.0 s; the companion answers
    every sample with its pitch."""
    veh = Vehicle(SimulationParams(profile="px4", rate_hz=RATE_HZ, imus=3), seed=SEED, reference=REFERENCE)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=STEPS * DT_S, record_trace=True, lockstep_timeout_ms=LONG_TIMEOUT_MS))
    set_iv = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    acks: list = []
    received: list = []

    async def gcs():
        for mid in (mavlink.MAVLINK_MSG_ID_SCALED_IMU2, mavlink.MAVLINK_MSG_ID_SCALED_IMU3, mavlink.MAVLINK_MSG_ID_SCALED_IMU3 + 1000):
            await h.gcs.send(command_long(set_iv, mid, 20_000))
            acks.append((await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")).result)
        for step, cmd in ((STUCK_AT_STEP, (GYRO, mavlink.FAILURE_TYPE_STUCK, 1, 0)), (OFF_AT_STEP, (ACCEL, mavlink.FAILURE_TYPE_OFF, 1, 0))):
            await h.gcs_until(lambda m, step=step: m.get_type() == "HIGHRES_IMU" and m.time_usec >= step * 1000)
            await h.gcs.send(command_long(mavlink.MAV_CMD_INJECT_FAILURE, *cmd))
            acks.append((await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")).result)
        await h.drain_gcs()

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            tasks = [asyncio.ensure_future(_companion(h, received)), asyncio.ensure_future(gcs())]
            stats = await run
            for t in tasks:
                t.cancel()
            return stats

    stats = _run(scenario())
    highres = [(m.time_usec, m.id) for m in received if m.get_type() == "HIGHRES_IMU"]
    return {"h": h, "stats": stats, "acks": acks, "highres": highres}


def _gcs(run, type_name):
    return [m for m in run["h"].gcs_log if m.get_type() == type_name]


def test_scaled_imus_are_streamed_per_imu_on_request_only(three_imus):
    run = three_imus
    assert run["acks"][:3] == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED]
    assert _gcs(run, "SCALED_IMU") == []  # not asked for
    for type_name in ("SCALED_IMU2", "SCALED_IMU3"):
        stamps = [m.time_boot_ms for m in _gcs(run, type_name)]
        assert 60 <= len(stamps) <= 75 and set(np.diff(stamps)) == {20}  # 50 Hz from when it was asked, on the GCS link
    assert run["h"].companion.stats.by_type.get("SCALED_IMU2", 0) == 0  # the onboard link asked for none


def test_scaled_imu_carries_that_imus_own_sample_in_px4s_units(three_imus):
    run = three_imus
    data = run["h"].mv.trace().data
    by_ms = {round(t * 1000): k for k, t in enumerate(data[:, K.T_TIME])}
    for imu, type_name in ((1, "SCALED_IMU2"), (2, "SCALED_IMU3")):
        for m in _gcs(run, type_name)[:20]:
            row = data[by_ms[m.time_boot_ms]]
            gyro = row[K.T_IMU_PUB + 6 * imu : K.T_IMU_PUB + 6 * imu + 3]
            accel = row[K.T_IMU_PUB + 6 * imu + 3 : K.T_IMU_PUB + 6 * imu + 6]
            assert [m.xgyro, m.ygyro, m.zgyro] == [int(g * 1000) for g in gyro]  # mrad/s, truncated
            assert [m.xacc, m.yacc, m.zacc] == [int(a * 1000 / 9.80665) for a in accel]  # mG
            assert m.zacc == pytest.approx(-1000, abs=150)  # about 1 g up, less in the first step's manoeuvre


def test_a_stuck_gyro_fails_over_as_px4_says_it_and_highres_imu_follows(three_imus):
    run = three_imus
    assert run["acks"][3:] == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_ACCEPTED]
    texts = [(m.severity, m.text) for m in _gcs(run, "STATUSTEXT")]
    failovers = [t for t in texts if "fail:" in t[1]]
    # the gyro's failover; the accelerometer's 0.4 s later is within PX4's 3 s between two such texts
    assert failovers == [(mavlink.MAV_SEVERITY_EMERGENCY, "Gyro #0 fail:  STALE!\t")]
    ids = run["highres"]
    first_1 = next(t for t, i in ids if i == 1)
    assert {i for _, i in ids} == {0, 1} and all(i == 0 for t, i in ids if t < first_1) and all(i == 1 for t, i in ids if t >= first_1)
    assert STUCK_AT_STEP * 1000 + 34 * 4000 <= first_1 <= STUCK_AT_STEP * 1000 + 40 * 4000


def test_the_summary_lists_both_failovers(three_imus):
    doc = vehicle_summary(three_imus["h"].mv, REFERENCE)
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc
    assert doc["imus"] == 3
    events = [(e["kind"], e["sensor"], e["imu"], e["reason"], e["selected"]) for e in doc["imu_events"]]
    assert events == [("failover", "gyro", 0, "STALE", 1), ("failover", "accel", 0, "TIMEOUT", 1)]
    _, accel = doc["imu_events"]
    assert accel["t_s"] > OFF_AT_STEP * DT_S + 0.040 and accel["t_s"] <= OFF_AT_STEP * DT_S + 0.040 + 3 * 4 * DT_S
    assert doc["metrics"]["lost_control_t_s"] is None  # it flew on
    (off,) = doc["imus_off"]
    assert (off["imu"], off["sensor"], off["cleared_t_s"]) == (0, "accel", None) and off["t_s"] == pytest.approx(accel["t_s"] - 0.044, abs=0.005)


def test_an_imu_the_vehicle_lacks_is_denied():
    veh = Vehicle(SimulationParams(profile="px4", rate_hz=RATE_HZ, imus=1), seed=SEED, reference=REFERENCE)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=False, duration_s=0.1))

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            results = []
            for cmd in ((GYRO, mavlink.FAILURE_TYPE_STUCK, 2, 0), (ACCEL, mavlink.FAILURE_TYPE_WRONG, 1, 0.5, 3)):
                await h.gcs.send(command_long(mavlink.MAV_CMD_INJECT_FAILURE, *cmd))
                results.append((await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")).result)
            await h.gcs.send(command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SCALED_IMU2, 20_000))
            results.append((await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")).result)
            await run
            return results

    assert _run(scenario()) == [mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED]
    assert math.isclose(veh.faults[0].display_size(), 0.5) and (veh.faults[0].sensor, veh.faults[0].imu) == ("accel_z", 0)


def test_attitude_target_and_the_sample_carry_the_roll_setpoint_too():
    from aftc_companion.core.samples import quaternion_to_euler

    veh = Vehicle(SimulationParams(profile="px4", rate_hz=RATE_HZ, imus=1), seed=SEED, reference=[(0.0, 0.1, 0.0), (0.1, 0.1, -0.2)])
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=0.2, lockstep_timeout_ms=LONG_TIMEOUT_MS))
    received: list = []
    assembled: list = []

    async def scenario():
        async with h.mv:
            task = asyncio.ensure_future(_companion(h, received, assembled))
            await h.mv.run()
            task.cancel()

    _run(scenario())
    targets = [(m.time_boot_ms, quaternion_to_euler(tuple(m.q))) for m in received if m.get_type() == "ATTITUDE_TARGET"]
    early = [e for t, e in targets if t < 100]
    late = [e for t, e in targets if t >= 100]
    assert early and late
    assert all(r == pytest.approx(0.0, abs=1e-6) and p == pytest.approx(0.1, abs=1e-6) for r, p, _ in early)
    assert all(r == pytest.approx(-0.2, abs=1e-6) and p == pytest.approx(0.1, abs=1e-6) for r, p, _ in late)
    # the companion's sample carries both, as quantize_sample says the wire does
    late_samples = [smp for smp in assembled if smp.time_s > 0.11]
    assert late_samples and all(smp.reference_roll_rad == pytest.approx(-0.2, abs=1e-6) for smp in late_samples)
    early_rolls = [smp.reference_roll_rad for smp in assembled if smp.time_s < 0.09]
    assert 0.0 in early_rolls and all(r == 0.0 or math.isnan(r) for r in early_rolls)  # NaN: no setpoint joined yet


def test_sys_status_says_which_imu_sensor_the_validator_finds_bad():
    from sitl_shim.mavlink.commands import sys_status_message

    gyro, accel = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO, mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    gyro2, accel2 = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO2, mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL2
    paper = sys_status_message(0, 0, 0)
    assert paper.onboard_control_sensors_health == paper.onboard_control_sensors_present and not paper.onboard_control_sensors_present & gyro2
    m = sys_status_message(0, 0, 0, ((True, False), (False, True), (True, True)))  # a third IMU has no bit
    assert m.onboard_control_sensors_present & (gyro | accel | gyro2 | accel2) == gyro | accel | gyro2 | accel2
    assert m.onboard_control_sensors_health & (gyro | accel | gyro2 | accel2) == accel | gyro2


def test_sys_status_of_the_flight_follows_the_failover(three_imus):
    """After the stuck gyro of IMU 0 and its accelerometer switched off, the vehicle's SYS_STATUS says both are unhealthy."""
    mv = three_imus["h"].mv
    st = mv._status_message(mavlink.MAVLINK_MSG_ID_SYS_STATUS)
    bad = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    assert st.onboard_control_sensors_present & bad == bad and st.onboard_control_sensors_health & bad == 0
    good = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO2 | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL2
    assert st.onboard_control_sensors_health & good == good


PRIO_AT_STEP = 600  # the GCS's PARAM_SET goes out on the first sample at or after it


@pytest.fixture(scope="module")
def imu_disabled():
    """A px4 lockstep flight with three IMUs: the GCS asks for SCALED_IMU (IMU 0) at 50 Hz, lists the parameters,
    then sets CAL_GYRO0_PRIO to 0 at 0.6 s, as a PX4 user disables an IMU."""
    veh = Vehicle(SimulationParams(profile="px4", rate_hz=RATE_HZ, imus=3), seed=SEED, reference=REFERENCE)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=STEPS * DT_S, record_trace=True, lockstep_timeout_ms=LONG_TIMEOUT_MS))
    found: dict = {}

    async def gcs():
        await h.gcs.send(command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SCALED_IMU, 20_000))
        await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")
        await h.gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
        listed = [await h.gcs_until(lambda m: m.get_type() == "PARAM_VALUE")]
        while len(listed) < listed[0].param_count:
            listed.append(await h.gcs_until(lambda m: m.get_type() == "PARAM_VALUE"))
        found["listed"] = {m.param_id: struct.unpack("<i", struct.pack("<f", m.param_value))[0] for m in listed}
        await h.gcs_until(lambda m: m.get_type() == "HIGHRES_IMU" and m.time_usec >= PRIO_AT_STEP * 1000)
        zero = struct.unpack("<f", struct.pack("<i", 0))[0]
        await h.gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"CAL_GYRO0_PRIO", zero, mavlink.MAV_PARAM_TYPE_INT32))
        echo = await h.gcs_until(lambda m: m.get_type() == "PARAM_VALUE")
        found["echo"] = (echo.param_id, struct.unpack("<i", struct.pack("<f", echo.param_value))[0])
        await h.gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"SENS_IMU_MODE", zero, mavlink.MAV_PARAM_TYPE_INT32))
        echo = await h.gcs_until(lambda m: m.get_type() == "PARAM_VALUE")
        found["read_only"] = (echo.param_id, struct.unpack("<i", struct.pack("<f", echo.param_value))[0])
        await h.drain_gcs()

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            tasks = [asyncio.ensure_future(_companion(h, [])), asyncio.ensure_future(gcs())]
            await run
            for t in tasks:
                t.cancel()

    _run(scenario())
    return {"h": h, **found}


def test_the_imu_priorities_are_listed_and_writable(imu_disabled):
    listed = imu_disabled["listed"]
    assert {k: v for k, v in listed.items() if "PRIO" in k} == {f"CAL_{s}{i}_PRIO": -1 for s in ("GYRO", "ACC") for i in range(3)}
    assert listed["SENS_IMU_MODE"] == 1
    assert imu_disabled["echo"] == ("CAL_GYRO0_PRIO", 0)
    assert imu_disabled["read_only"] == ("SENS_IMU_MODE", 1)  # answered unchanged


def test_a_priority_of_zero_stops_the_imu_within_a_second_and_the_voter_times_it_out(imu_disabled):
    doc = vehicle_summary(imu_disabled["h"].mv, REFERENCE)
    (off,) = doc["imus_off"]
    assert (off["imu"], off["sensor"], off["cause"], off["t_s"]) == (0, "imu", "CAL_GYRO0_PRIO 0", pytest.approx(1.0, abs=DT_S))  # the next whole second
    events = sorted((e["kind"], e["sensor"], e["imu"], e["reason"], e["selected"]) for e in doc["imu_events"])
    assert events == [("failover", "accel", 0, "TIMEOUT", 1), ("failover", "gyro", 0, "TIMEOUT", 1)]  # the whole IMU stopped
    assert all(1.040 <= e["t_s"] <= 1.040 + 3 * 4 * DT_S for e in doc["imu_events"])  # PX4's 40 ms timeout, on a published step
    stamps = [m.time_boot_ms for m in imu_disabled["h"].gcs_log if m.get_type() == "SCALED_IMU"]
    assert stamps and max(stamps) < 1000  # its SCALED_IMU (from vehicle_imu) went silent
    assert doc["metrics"]["lost_control_t_s"] is None
