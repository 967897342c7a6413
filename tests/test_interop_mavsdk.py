"""Interoperation with MAVSDK 4 (the ctypes binding, no mavsdk_server) as a ground station."""

from __future__ import annotations

import asyncio
import contextlib
import re

import pytest

from aftc_companion.core.fault_kind import FaultKind
from sitl_shim.mavlink import DEFAULT_FAULT_SIZES

from tests.mavlink_peers import LOCALHOST, SitlProcess, free_udp_port

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.failure.failure import FailureAsync, FailureError, FailureResult, FailureType, FailureUnit  # noqa: E402
from mavsdk.asyncio.plugins.telemetry.telemetry import StatusTextType, TelemetryAsync  # noqa: E402

REFERENCE_DEG = 10.0
SETTLED_TOL_DEG = 1.0
HARD_OVER_DEG = DEFAULT_FAULT_SIZES[FaultKind.HARD_OVER]  # MAVSDK cannot set param4: the default size
SCENARIO_TIMEOUT_S = 30.0


@contextlib.asynccontextmanager
async def _ground_station(port: int):
    """MAVSDK as a ground station listening on ``port``; the first autopilot it finds."""
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://{LOCALHOST}:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield system


async def _flight(port: int) -> dict:
    async with _ground_station(port) as system:
        autopilot = await system.autopilot_type()
        telemetry = TelemetryAsync(system)
        attitudes: list = []
        settled, past = asyncio.Event(), asyncio.Event()
        watch_until_us = [None]

        async def watch_attitude():
            async for att in telemetry.subscribe_attitude_euler():
                attitudes.append(att)
                if abs(att.pitch_deg - REFERENCE_DEG) < SETTLED_TOL_DEG and att.timestamp_us > 600_000:
                    settled.set()
                if watch_until_us[0] is not None and att.timestamp_us > watch_until_us[0]:
                    past.set()

        async def first_fault_text():
            async for st in telemetry.subscribe_status_text():
                if st.text.startswith("Pitch fault"):
                    return st

        watcher = asyncio.ensure_future(watch_attitude())
        texts = asyncio.ensure_future(first_fault_text())
        try:
            await asyncio.wait_for(settled.wait(), 10.0)
            settled_pitch = attitudes[-1].pitch_deg
            result = await FailureAsync(system).inject(FailureUnit.SENSOR_VIO, FailureType.WRONG, 0)
            status = await asyncio.wait_for(texts, 5.0)
            t_fault_s = float(re.search(r"@ ([0-9.]+) s", status.text).group(1))
            watch_until_us[0] = (t_fault_s + 0.1) * 1e6  # 100 ms of simulated time past the fault
            await asyncio.wait_for(past.wait(), 5.0)
        finally:
            watcher.cancel()
            texts.cancel()
            await asyncio.gather(watcher, texts, return_exceptions=True)
    return {"autopilot": autopilot, "settled_pitch": settled_pitch, "result": result, "status": status, "t_fault_s": t_fault_s, "attitudes": attitudes}


def test_mavsdk_sees_attitude_and_injects_a_hard_over(tmp_path):
    port = free_udp_port()
    proc = SitlProcess(
        tmp_path, "--reference", f"{REFERENCE_DEG:g}@0", "--duration", 60, "--gcs-port", port, "--gcs-local-port", 0,
        "--onboard-port", free_udp_port(), "--onboard-local-port", 0, "--log-level", "warning",
    )
    try:
        got = asyncio.run(asyncio.wait_for(_flight(port), SCENARIO_TIMEOUT_S))
    finally:
        proc.close()
    assert got["autopilot"] == Autopilot.PX4
    assert got["settled_pitch"] == pytest.approx(REFERENCE_DEG, abs=SETTLED_TOL_DEG)
    assert got["status"].type == StatusTextType.WARNING
    assert got["status"].text.startswith(f"Pitch fault: hard_over {HARD_OVER_DEG:g} deg @ ")
    # the measured pitch jumps by the hard-over before the firmware pulls it back to the reference
    t0 = got["t_fault_s"] * 1e6
    before = [a.pitch_deg for a in got["attitudes"] if t0 - 100_000 <= a.timestamp_us < t0]
    just_after = [a.pitch_deg for a in got["attitudes"] if t0 <= a.timestamp_us < t0 + 60_000]
    assert before and just_after
    assert max(just_after) - sum(before) / len(before) > 0.7 * HARD_OVER_DEG


# --- the daemon's report, forwarded through the vehicle's GCS link ---------------------------

FLYING_FOR_US = 1_000_000  # the diagnoser needs about a second of history before a fault
DAEMON_TIMEOUT_S = 60.0  # the daemon loads its forests before the lockstep flight starts


async def _watch_daemon_report(port: int) -> dict:
    async with _ground_station(port) as system:
        telemetry = TelemetryAsync(system)
        flying = asyncio.Event()

        async def watch_attitude():
            async for att in telemetry.subscribe_attitude_euler():
                if att.timestamp_us > FLYING_FOR_US:
                    flying.set()

        async def daemon_text():
            async for st in telemetry.subscribe_status_text():
                if st.text.startswith("AFTC:") and "diagnosis" not in st.text:
                    return st

        watcher = asyncio.ensure_future(watch_attitude())
        texts = asyncio.ensure_future(daemon_text())
        try:
            await asyncio.wait_for(flying.wait(), DAEMON_TIMEOUT_S)
            result = await FailureAsync(system).inject(FailureUnit.SENSOR_VIO, FailureType.WRONG, 0)
            status = await asyncio.wait_for(texts, 20.0)
        finally:
            watcher.cancel()
            texts.cancel()
            await asyncio.gather(watcher, texts, return_exceptions=True)
    return {"result": result, "status": status}


def test_mavsdk_sees_the_daemon_fault_statustext(tmp_path):
    from tests.mavlink_peers import DaemonProcess

    gcs_port, onboard_port = free_udp_port(), free_udp_port()
    vehicle = SitlProcess(
        tmp_path, "--lockstep", "--lockstep-timeout-ms", 5000, "--duration", 600, "--gcs-port", gcs_port, "--gcs-local-port", 0,
        "--onboard-port", onboard_port, "--onboard-local-port", 0, "--log-level", "warning",
    )
    daemon = DaemonProcess(tmp_path, "--connection", f"udpin://{LOCALHOST}:{onboard_port}", "--log-level", "warning")
    try:
        got = asyncio.run(asyncio.wait_for(_watch_daemon_report(gcs_port), DAEMON_TIMEOUT_S + 30.0))
    finally:
        vehicle.close()
        daemon.close()
    assert got["status"].type == StatusTextType.ERROR  # QGroundControl pops it up
    assert re.fullmatch(r"AFTC: hard_over \d\.\d\d deg @\d+\.\d{3}s", got["status"].text), got["status"].text


# --- an IMU failure on the px4 profile, as a PX4 user injects it --------------------------------


async def _fail_a_gyro(port: int) -> dict:
    async with _ground_station(port) as system:
        telemetry = TelemetryAsync(system)
        texts: list = []
        failover = asyncio.Event()

        async def watch_texts():
            async for st in telemetry.subscribe_status_text():
                texts.append(st)
                if "fail:" in st.text:
                    failover.set()

        watcher = asyncio.ensure_future(watch_texts())
        try:
            await asyncio.sleep(1.0)  # flying
            stuck = await FailureAsync(system).inject(FailureUnit.SENSOR_GYRO, FailureType.STUCK, 1)  # IMU 0, as PX4 counts
            await asyncio.wait_for(failover.wait(), 10.0)
            accel = await FailureAsync(system).inject(FailureUnit.SENSOR_ACCEL, FailureType.WRONG, 2)  # IMU 1's accelerometer
            try:
                beyond = await FailureAsync(system).inject(FailureUnit.SENSOR_GYRO, FailureType.OFF, 3)
            except FailureError as exc:
                beyond = exc.result
            await asyncio.sleep(0.5)  # the accelerometer's announcements
        finally:
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
    return {"stuck": stuck, "accel": accel, "beyond": beyond, "texts": texts}


def test_mavsdk_fails_a_gyro_and_an_accelerometer_of_a_px4_vehicle_and_sees_the_failover(tmp_path):
    port = free_udp_port()
    proc = SitlProcess(
        tmp_path, "--profile", "px4", "--imus", 2, "--duration", 60, "--gcs-port", port, "--gcs-local-port", 0,
        "--onboard-port", free_udp_port(), "--onboard-local-port", 0, "--log-level", "warning",
    )
    try:
        got = asyncio.run(asyncio.wait_for(_fail_a_gyro(port), SCENARIO_TIMEOUT_S))
    finally:
        proc.close()
    assert (got["stuck"], got["accel"]) == (FailureResult.SUCCESS, FailureResult.SUCCESS)
    assert got["beyond"] == FailureResult.DENIED  # IMU 2 of two: DENIED (PX4 would accept and do nothing)
    announced = [t.text for t in got["texts"] if t.text.startswith("imu")]
    assert [t.split(" fault: ")[0] for t in announced] == ["imu0.gyro_x", "imu0.gyro_y", "imu0.gyro_z", "imu1.accel_x", "imu1.accel_y", "imu1.accel_z"]
    assert announced[0].startswith("imu0.gyro_x fault: stuck hold @ ") and announced[3].startswith("imu1.accel_x fault: hard_over 1.5 m/s^2 @ ")
    (fail,) = [t for t in got["texts"] if "fail:" in t.text]
    assert (fail.type, fail.text.strip()) == (StatusTextType.EMERGENCY, "Gyro #0 fail:  STALE!")
