"""The simulated vehicle over MAVLink: in process on memory links, then as a process over UDP."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import heapq
import itertools
import json
import math
import re
import select
import time

import numpy as np
import pytest

from aftc_companion.io import mavlink_codec as codec
from aftc_companion.io.link import MavlinkEndpoint, memory_pair
from aftc_companion.io.mavlink_codec import mavlink
from aftc_companion.core.samples import correction_roundtrip, quantize_sample
from sitl_shim import kernel as K
from aftc_companion.core.faults import FaultSpec, parse_fault
from sitl_shim.mavlink import (
    DEFAULT_FAULT_SIZES,
    DEFAULT_IMU_FAULT_SIZES,
    ClearFaults,
    ImuOff,
    LinkRole,
    MavlinkVehicle,
    MavlinkVehicleConfig,
    fault_from_failure,
    main,
    run_sitl,
)
from sitl_shim.mavlink.cli import build_parser
from sitl_shim.mavlink.summary import vehicle_summary
from sitl_shim.metrics import compute_metrics, fault_effect_settling
from sitl_shim.params import SimulationParams
from sitl_shim.scenario import DEFAULT_REFERENCE, ScenarioConfig, run_scenario
from sitl_shim.vehicle import Vehicle

from tests.conftest import DEG, DT_S
from tests.mavlink_peers import LOCALHOST, SitlProcess, UdpPeer, command_long

SEED = 7
RUN_TIMEOUT_S = 20.0  # bound on any one in-process run
REFERENCE = tuple((r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE)
NAN = math.nan
ACCEL = mavlink.FAILURE_UNIT_SENSOR_ACCEL
GYRO = mavlink.FAILURE_UNIT_SENSOR_GYRO
ATT = mavlink.FAILURE_UNIT_SENSOR_VIO  # the attitude output (our mapping)
CORRECTION_OFFSET_RAD = 1e-3  # the test companion's "compensation": measured pitch + 1 mrad
LONG_TIMEOUT_MS = 5000  # lockstep wait where a timeout would be a test failure, not the behaviour under test


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, RUN_TIMEOUT_S))


def _heartbeat(mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
    return mavlink.MAVLink_heartbeat_message(mav_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)


def _inject(ftype, size=0.0, unit=ATT, as_int=False, target=(1, 1)):
    if as_int:
        return mavlink.MAVLink_command_int_message(target[0], target[1], 0, mavlink.MAV_CMD_INJECT_FAILURE, 0, 0, unit, ftype, 0, size, 0, 0, 0.0)
    return command_long(mavlink.MAV_CMD_INJECT_FAILURE, unit, ftype, 0, size, target=target)


def _twin(n_steps, faults, answers, before_sense=None):
    """The in-process twin: the same Vehicle stepped as the MAVLink vehicle steps it.

    ``answers(k, qs)`` gives the correction pitch the companion sent for step k
    (computed from the quantized sample ``qs``, exactly what it received), or
    None when the step went without one; the twin then hands the firmware
    ``correction_roundtrip(pitch, roll, yaw)`` stamped with ``qs.time_s``,
    which is what the vehicle decodes from the ODOMETRY quaternion.
    ``before_sense(k, vehicle)`` may change the vehicle before step k's sense.
    """
    veh = Vehicle(seed=SEED, reference=REFERENCE, faults=faults)
    rows = []
    for k in range(n_steps):
        if before_sense is not None:
            before_sense(k, veh)
        veh.sense()
        qs = quantize_sample(veh.sample())
        pitch = answers(k, qs)
        if pitch is None:
            rows.append(veh.actuate().copy())
        else:
            rows.append(veh.actuate(correction_roundtrip(pitch, qs.roll_rad, qs.yaw_rad), qs.time_s).copy())
    return np.array(rows)


class VirtualClock:
    """A wall clock that moves only while every task waits: the vehicle's ``clock`` and ``sleep`` in one.

    ``sleep(d)`` parks the caller until the virtual time reaches now + d (at least
    ``TICK_S`` on: a real clock always moves). :meth:`run`, a task of its own, lets every
    other task run for ``IDLE_TURNS`` turns of the event loop (a datagram's round trip over
    memory links takes a few), then moves the time to the earliest deadline and wakes that
    sleeper. What happens in a virtual millisecond thus never depends on the machine's load.
    :meth:`stall` jumps the time, as a descheduled process sees it.
    """

    IDLE_TURNS = 20
    TICK_S = 1e-6

    def __init__(self) -> None:
        self.now_s = 0.0
        self._sleepers: list = []
        self._order = itertools.count()

    def __call__(self) -> float:
        return self.now_s

    async def sleep(self, delay_s: float) -> None:
        woken = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (self.now_s + max(delay_s, self.TICK_S), next(self._order), woken))
        await woken

    def stall(self, dt_s: float) -> None:
        self.now_s += dt_s

    async def run(self) -> None:
        while True:
            for _ in range(self.IDLE_TURNS):
                await asyncio.sleep(0)
            while self._sleepers and self._sleepers[0][2].done():  # cancelled
                heapq.heappop(self._sleepers)
            if self._sleepers:
                t_s, _, woken = heapq.heappop(self._sleepers)
                self.now_s = max(self.now_s, t_s)
                woken.set_result(None)


class Harness:
    """A MavlinkVehicle on two memory links, with a companion end and a GCS end."""

    def __init__(self, vehicle: Vehicle, config: MavlinkVehicleConfig, clock: VirtualClock | None = None) -> None:
        onboard_v, onboard = memory_pair()
        gcs_v, gcs = memory_pair()
        paced = {} if clock is None else {"clock": clock, "sleep": clock.sleep}
        self.mv = MavlinkVehicle(vehicle, {LinkRole.ONBOARD: onboard_v, LinkRole.GCS: gcs_v}, config, **paced)
        self.companion = MavlinkEndpoint(onboard, 1, codec.COMPANION_COMPONENT_ID)
        self.gcs = MavlinkEndpoint(gcs, 255, 190)
        self.gcs_log: list = []
        self._unread: dict[int, list] = {}

    async def until(self, ep: MavlinkEndpoint, pred):
        """The next message on ``ep`` matching ``pred`` (messages of one datagram are not lost)."""
        unread = self._unread.setdefault(id(ep), [])
        while True:
            if not unread:
                unread.extend(await ep.recv())
                if ep is self.gcs:
                    self.gcs_log.extend(unread)
            m = unread.pop(0)
            if pred(m):
                return m

    async def gcs_until(self, pred):
        return await self.until(self.gcs, pred)

    async def drain_gcs(self):
        while True:
            self.gcs_log.extend(await self.gcs.recv())


async def _echo_companion(h: Harness, plan=lambda k, s: ("echo",)):
    """Answer every assembled sample; ``plan(k, sample)`` returns a list of actions."""
    asm = codec.SampleAssembler(system_id=1, component_id=1)
    await h.companion.send(_heartbeat())
    while True:
        for m in await h.companion.recv():
            s = asm.add(m)
            if s is None:
                continue
            k = round(s.time_s / DT_S)
            for action in plan(k, s):
                if action == "echo":
                    h.companion.queue(codec.correction_message(codec.time_usec_of(s), s.pitch_rad + CORRECTION_OFFSET_RAD, s.roll_rad, s.yaw_rad))
                elif isinstance(action, tuple) and action[0] == "raw":
                    h.companion.queue_raw(action[1])
                elif action == "failed":
                    h.companion.queue(codec.correction_message(codec.time_usec_of(s), s.pitch_rad, quality=-1))
                else:
                    h.companion.queue(action)
        await h.companion.flush()


def _fly_echoed(h: Harness, plan=lambda k, s: ("echo",)):
    """Run the vehicle of ``h`` to its end, answered by :func:`_echo_companion` with ``plan``,
    the GCS link drained; its stats."""

    async def scenario():
        comp = asyncio.ensure_future(_echo_companion(h, plan))
        gcs = asyncio.ensure_future(h.drain_gcs())
        async with h.mv:
            stats = await h.mv.run()
        comp.cancel()
        gcs.cancel()
        return stats

    return _run(scenario())


# --- in process ------------------------------------------------------------------

IN_PROCESS_STEPS = 300
IN_PROCESS_SCRIPTED = "stuck:hold@0.1"


@pytest.fixture(scope="module")
def lockstep_in_process():
    """A lockstep flight on memory links: a scripted stuck fault at 0.1 s, a hard-over injected at step 100, a clear at step 200."""
    n = IN_PROCESS_STEPS
    veh = Vehicle(seed=SEED, reference=REFERENCE, faults=[parse_fault(IN_PROCESS_SCRIPTED)])
    # a generous timeout: a timed-out step would (rightly) break the twin; timeouts have their own test
    # the hold off: its 'failed' answer is flown on the own measurement, as the twin does (the
    # hold of a compensation through a failed answer has its own test)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=n * DT_S, record_trace=True, lockstep_timeout_ms=LONG_TIMEOUT_MS, correction_hold_s=0))

    def plan(k, s):
        if k == 100:
            return [_inject(mavlink.FAILURE_TYPE_WRONG, 3.0, as_int=True), "echo"]  # applies from step 101
        if k == 150:
            return ["failed"]  # quality -1: the firmware flies on its own measurement
        if k == 200:
            return [_inject(mavlink.FAILURE_TYPE_OK), "echo"]  # clears both faults from step 201
        return ["echo"]

    return h, _fly_echoed(h, plan)


def test_lockstep_in_process_matches_the_twin_bit_for_bit(lockstep_in_process):
    h, stats = lockstep_in_process
    n = IN_PROCESS_STEPS
    assert (stats.steps, stats.corrections_used, stats.corrections_rejected, stats.lockstep_timeouts, stats.faults_injected) == (n, n - 1, 1, 0, 1)

    def runtime_commands(k, twin_vehicle):
        if k == 101:
            twin_vehicle.inject_fault(FaultSpec.from_display("hard_over", 3.0, twin_vehicle.time_s))
        if k == 201:
            twin_vehicle.clear_faults()

    twin = _twin(n, [parse_fault(IN_PROCESS_SCRIPTED)], lambda k, qs: None if k == 150 else qs.pitch_rad + CORRECTION_OFFSET_RAD, runtime_commands)
    np.testing.assert_array_equal(h.mv.trace().data, twin)
    texts = [(m.severity, m.text) for m in h.gcs_log if m.get_type() == "STATUSTEXT"]
    assert texts == [
        (mavlink.MAV_SEVERITY_WARNING, "Pitch fault: stuck hold @ 0.100 s"),
        (mavlink.MAV_SEVERITY_WARNING, "Pitch fault: hard_over 3 deg @ 0.101 s"),
        (mavlink.MAV_SEVERITY_NOTICE, "Pitch faults cleared @ 0.201 s"),
    ]
    acks = [m for m in h.gcs_log if m.get_type() == "COMMAND_ACK"]
    assert acks == []  # the companion's command was answered on the onboard link only


# --- the px4 profile (in process) ---------------------------------------------------------

PX4_STEPS = 1000  # one simulated second
PX4_RATE_HZ = 250.0
PX4_SIM = SimulationParams(profile="px4", rate_hz=PX4_RATE_HZ)
PX4_SCRIPTED = "outlier:20@0.3"
SAMPLE_TYPES = ("HIGHRES_IMU", "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ATTITUDE")


def _px4_twin(sim, n_steps, faults, offset_rad):
    """The px4 profile's in-process twin: corrections for the published samples only, as a companion sends them."""
    veh = Vehicle(sim, seed=SEED, reference=REFERENCE, faults=faults)
    rows = []
    for _ in range(n_steps):
        veh.sense()
        if veh.published:
            qs = quantize_sample(veh.sample())
            rows.append(veh.actuate(correction_roundtrip(qs.pitch_rad + offset_rad, qs.roll_rad, qs.yaw_rad), qs.time_s).copy())
        else:
            rows.append(veh.actuate().copy())
    return np.array(rows)


@pytest.fixture(scope="module")
def px4_lockstep_in_process():
    """A px4 lockstep flight at 250 Hz on memory links. Before the companion's first HEARTBEAT the GCS asks for
    faster and slower streams and for messages the profile lacks; the companion logs what it receives and answers
    every sample it assembles with its pitch + 1 mrad."""
    veh = Vehicle(PX4_SIM, seed=SEED, reference=REFERENCE, faults=[parse_fault(PX4_SCRIPTED)])
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=PX4_STEPS * DT_S, record_trace=True, lockstep_timeout_ms=LONG_TIMEOUT_MS))
    set_iv, get_iv, request = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE
    before = [
        command_long(set_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE, 1000),  # 1 kHz asked: capped at the 250 Hz the estimate is published at
        command_long(set_iv, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 20_000),  # 50 Hz
        command_long(set_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 1),  # capped at the setpoint's 100 Hz
        command_long(set_iv, mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET, 1000),  # not streamed by PX4 1.14+: DENIED
        command_long(request, mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET),  # DENIED
    ]
    received: list = []

    async def companion():
        asm = codec.SampleAssembler(system_id=1, component_id=1)
        await h.companion.send(_heartbeat())
        while True:
            msgs = await h.companion.recv()
            received.extend(msgs)
            for m in msgs:
                smp = asm.add(m)
                if smp is not None:
                    h.companion.queue(codec.correction_message(codec.time_usec_of(smp), smp.pitch_rad + CORRECTION_OFFSET_RAD, smp.roll_rad, smp.yaw_rad))
            await h.companion.flush()

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            acks = []
            for cmd in before:
                await h.gcs.send(cmd)
                acks.append((await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")).result)
            await h.gcs.send(command_long(get_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE))
            interval = await h.gcs_until(lambda m: m.get_type() == "MESSAGE_INTERVAL")
            comp = asyncio.ensure_future(companion())
            gcs = asyncio.ensure_future(h.drain_gcs())
            stats = await run
            comp.cancel()
            gcs.cancel()
            return stats, acks, interval

    stats, acks, interval = _run(scenario())
    return {"h": h, "stats": stats, "acks": acks, "interval": interval, "onboard": received}


def _counts(log):
    return {t: sum(1 for m in log if m.get_type() == t) for t in (*SAMPLE_TYPES, "ACTUATOR_OUTPUT_STATUS")}


def test_px4_streams_like_px4_with_rates_capped_at_the_topics(px4_lockstep_in_process):
    run = px4_lockstep_in_process
    assert run["acks"] == [mavlink.MAV_RESULT_ACCEPTED] * 3 + [mavlink.MAV_RESULT_DENIED] * 2
    assert (run["interval"].message_id, run["interval"].interval_us) == (mavlink.MAVLINK_MSG_ID_ATTITUDE, 4000)  # as capped
    # onboard by default: every sample (250 Hz), the setpoint at 100 Hz, no ACTUATOR_CONTROL_TARGET
    assert _counts(run["onboard"]) == {"HIGHRES_IMU": 250, "ATTITUDE_TARGET": 100, "ACTUATOR_CONTROL_TARGET": 0, "ATTITUDE": 250, "ACTUATOR_OUTPUT_STATUS": 50}
    assert _counts(run["h"].gcs_log) == {"HIGHRES_IMU": 50, "ATTITUDE_TARGET": 100, "ACTUATOR_CONTROL_TARGET": 0, "ATTITUDE": 250, "ACTUATOR_OUTPUT_STATUS": 10}


def test_px4_attitude_is_the_last_sample_message_of_its_step_and_stamped_at_publication(px4_lockstep_in_process):
    samples = [m for m in px4_lockstep_in_process["onboard"] if m.get_type() in SAMPLE_TYPES]
    step_ms = [m.time_usec // 1000 if m.get_type() == "HIGHRES_IMU" else m.time_boot_ms for m in samples]
    latency_us = round(PX4_SIM.px4.attitude_latency_s * 1e6)
    done: set[int] = set()
    for m, key in zip(samples, step_ms):
        assert key not in done, f"{m.get_type()} after the ATTITUDE of its step ({key} ms)"
        if m.get_type() == "ATTITUDE":
            done.add(key)
    imu = [m for m in samples if m.get_type() == "HIGHRES_IMU"]
    att = [m for m in samples if m.get_type() == "ATTITUDE"]
    assert [m.time_usec for m in imu] == [k * 4000 for k in range(250)]  # the IMU sample time
    assert [m.time_boot_ms for m in att] == [(m.time_usec + latency_us) // 1000 for m in imu]  # the estimate's publication time
    pitch = np.array([m.pitch for m in att])
    assert np.all(np.diff(pitch[:70]) != 0.0)  # no exact repeats before the outlier


def test_px4_lockstep_waits_for_published_samples_only_and_matches_its_twin(px4_lockstep_in_process):
    run = px4_lockstep_in_process
    stats = run["stats"]
    assert (stats.steps, stats.corrections_used, stats.lockstep_timeouts, stats.corrections_stale) == (PX4_STEPS, 250, 0, 0)
    # a correction is flown until the next sample is due and a little beyond: on every step here
    assert stats.steps_on_correction == PX4_STEPS
    twin = _px4_twin(PX4_SIM, PX4_STEPS, [parse_fault(PX4_SCRIPTED)], CORRECTION_OFFSET_RAD)
    trace = run["h"].mv.trace()
    assert trace.names == K.TRACE_NAMES_PX4
    np.testing.assert_array_equal(trace.data, twin)


def test_px4_summary_records_the_profile_and_rate(px4_lockstep_in_process):
    h = px4_lockstep_in_process["h"]
    doc = vehicle_summary(h.mv, REFERENCE)
    assert (doc["profile"], doc["rate_hz"]) == ("px4", PX4_RATE_HZ)
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc
    data = h.mv.trace().data
    twin = run_scenario(ScenarioConfig(seed=SEED, duration_s=PX4_STEPS * DT_S, sim=PX4_SIM)).trace.data
    effect = fault_effect_settling(data[:, K.T_PITCH_TRUE], twin[:, K.T_PITCH_TRUE], data[:, K.T_REF], 0.3, DT_S, max(abs(r) for _, r in REFERENCE))
    assert doc["metrics"]["fault_effect_settling_s"] == effect
    assert vehicle_summary(MavlinkVehicle(Vehicle(), {}), REFERENCE)["profile"] == "paper"


def test_px4_at_a_rate_that_does_not_divide_the_steps():
    """At 225 Hz the samples are 4 or 5 ms apart, 225 of them in a simulated second."""
    n = PX4_STEPS
    veh = Vehicle(SimulationParams(profile="px4", rate_hz=225.0), seed=SEED, reference=REFERENCE)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=n * DT_S, lockstep_timeout_ms=LONG_TIMEOUT_MS))

    stats = _fly_echoed(h)
    assert (stats.steps, stats.corrections_used, stats.lockstep_timeouts) == (n, 225, 0)
    onboard = h.companion.stats.by_type
    assert [onboard.get(t, 0) for t in SAMPLE_TYPES] == [225, 100, 0, 225]
    imu_us = [m.time_usec for m in h.gcs_log if m.get_type() == "HIGHRES_IMU"]
    assert len(imu_us) == 50 and set(np.diff(imu_us)) <= {18_000, 22_000}  # 50 Hz on the GCS link: the samples nearest the 20 ms grid, 4 or 5 apart


def test_extended_sys_state_says_on_ground_until_the_flight_starts(px4_lockstep_in_process):
    h = Harness(Vehicle(PX4_SIM, seed=SEED), MavlinkVehicleConfig(lockstep=True))  # never starts: no companion

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            await h.gcs.send(command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE))
            state = await h.gcs_until(lambda m: m.get_type() == "EXTENDED_SYS_STATE")
            run.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await run
            return state

    assert _run(scenario()).landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND  # waiting for the companion: not flying yet
    # in lockstep the companion learns that the vehicle is armed and in the air before the first sample
    onboard = px4_lockstep_in_process["onboard"]
    first_sample = next(i for i, m in enumerate(onboard) if m.get_type() == "ATTITUDE")
    phase = [m for m in onboard[:first_sample] if m.get_type() == "EXTENDED_SYS_STATE"]
    heartbeat = [m for m in onboard[:first_sample] if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert phase[-1].landed_state == mavlink.MAV_LANDED_STATE_IN_AIR and heartbeat[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


# --- the summary JSON (in process) ---------------------------------------------------

def test_summary_lists_every_fault_with_its_source_and_clear(lockstep_in_process):
    h, stats = lockstep_in_process
    doc = vehicle_summary(h.mv, REFERENCE)
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc  # plain JSON, no NaN
    assert doc["faults"] == [
        {"kind": "stuck", "size": None, "sensor": "pitch", "imu": None, "unit": "deg", "t_s": 0.1, "source": "scripted", "cleared_t_s": 0.201},
        {"kind": "hard_over", "size": pytest.approx(3.0), "sensor": "pitch", "imu": None, "unit": "deg", "t_s": 0.101, "source": "command", "cleared_t_s": 0.201},
    ]
    assert doc["stats"] == {**dataclasses.asdict(stats), "real_time_factor": stats.real_time_factor, "cpu_fraction": stats.cpu_fraction}


def test_summary_metrics_are_the_flown_trace_and_the_twin_without_the_fault(lockstep_in_process):
    h, _ = lockstep_in_process
    metrics = vehicle_summary(h.mv, REFERENCE)["metrics"]
    data = h.mv.trace().data
    onsets = [0.1, 0.101]
    expected = compute_metrics(data[:, K.T_TIME], data[:, K.T_PITCH_TRUE], data[:, K.T_REF], data[:, K.T_REF_TD], list(REFERENCE), onsets, DT_S).to_json()
    twin = run_scenario(ScenarioConfig(seed=SEED, duration_s=IN_PROCESS_STEPS * DT_S)).trace.data  # the same flight without the faults
    effect = fault_effect_settling(data[:, K.T_PITCH_TRUE], twin[:, K.T_PITCH_TRUE], data[:, K.T_REF], 0.1, DT_S, max(abs(r) for _, r in REFERENCE))
    assert metrics == {**expected, "fault_effect_settling_s": effect}


def test_summary_has_no_metrics_without_a_trace():
    h = Harness(Vehicle(seed=SEED, reference=REFERENCE, faults=[parse_fault("hard_over:2@0")]), MavlinkVehicleConfig(lockstep=True, duration_s=3 * DT_S, lockstep_timeout_ms=2))

    async def scenario():
        async with h.mv:
            await h.companion.send(_heartbeat())
            return await h.mv.run()

    _run(scenario())
    doc = vehicle_summary(h.mv, REFERENCE)
    assert doc["metrics"] is None and doc["stats"]["steps"] == 3
    assert doc["faults"] == [{"kind": "hard_over", "size": pytest.approx(2.0), "sensor": "pitch", "imu": None, "unit": "deg", "t_s": 0.0, "source": "scripted", "cleared_t_s": None}]


def test_fault_effect_settling_is_the_time_the_effect_leaves_the_band_for_good():
    dt = 0.1
    reference = np.full(8, 1.0)  # band 0.02
    twin = np.zeros(8)
    theta = np.array([0.0, 0.0, 0.5, 0.03, 0.01, 0.03, 0.0, 0.0])  # fault at t=0.2: outside at k 2, 3 and 5
    assert fault_effect_settling(theta, twin, reference, 0.2, dt, 1.0) == pytest.approx(0.4)  # last outside k=5: 4 steps after k=2
    assert fault_effect_settling(twin, twin, reference, 0.2, dt, 1.0) == 0.0  # never leaves
    assert fault_effect_settling(np.full(8, 0.5), twin, reference, 0.2, dt, 1.0) is None  # outside at the end


def test_stream_intervals_are_per_link_and_counted_in_simulated_time():
    n = 1000  # one simulated second
    veh = Vehicle(seed=SEED, reference=REFERENCE)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=n * DT_S))
    set_iv = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    requests = [
        (command_long(set_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE, 10_000), mavlink.MAV_RESULT_ACCEPTED),  # 100 Hz
        (command_long(set_iv, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1), mavlink.MAV_RESULT_ACCEPTED),  # off
        (command_long(set_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 1), mavlink.MAV_RESULT_ACCEPTED),  # faster than the steps: every step
        (command_long(set_iv, mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 0), mavlink.MAV_RESULT_ACCEPTED),  # default, 10 Hz
        (command_long(set_iv, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 100_000), mavlink.MAV_RESULT_DENIED),
        (command_long(set_iv, NAN, 100_000), mavlink.MAV_RESULT_DENIED),
        (command_long(set_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE, -2), mavlink.MAV_RESULT_DENIED),
    ]

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            for cmd, expected in requests:
                await h.gcs.send(cmd)
                ack = await h.gcs_until(lambda m: m.get_type() == "COMMAND_ACK")
                assert ack.result == expected, (cmd, ack)
            await h.gcs.send(command_long(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE))
            interval = await h.gcs_until(lambda m: m.get_type() == "MESSAGE_INTERVAL")
            assert (interval.message_id, interval.interval_us) == (mavlink.MAVLINK_MSG_ID_ATTITUDE, 10_000)
            comp = asyncio.ensure_future(_echo_companion(h))
            gcs = asyncio.ensure_future(h.drain_gcs())
            stats = await run
            comp.cancel()
            gcs.cancel()
            return stats

    stats = _run(scenario())
    assert stats.steps == n
    counts = {t: sum(1 for m in h.gcs_log if m.get_type() == t) for t in ("ATTITUDE", "HIGHRES_IMU", "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS")}
    assert counts == {"ATTITUDE": 100, "HIGHRES_IMU": 0, "ATTITUDE_TARGET": 1000, "ACTUATOR_CONTROL_TARGET": 50, "ACTUATOR_OUTPUT_STATUS": 10}
    onboard = h.companion.stats.by_type
    assert [onboard[t] for t in ("ATTITUDE", "HIGHRES_IMU", "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS")] == [1000, 1000, 1000, 1000, 50]


def test_lockstep_without_answers_times_out_and_flies_on_its_own_measurement():
    n = 4
    veh = Vehicle(seed=SEED, reference=REFERENCE)
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=n * DT_S, lockstep_timeout_ms=2, record_trace=True))

    async def scenario():
        async with h.mv:
            await h.companion.send(_heartbeat())
            return await h.mv.run()

    stats = _run(scenario())
    assert (stats.steps, stats.lockstep_timeouts, stats.corrections_used) == (n, n, 0)
    np.testing.assert_array_equal(h.mv.trace().data, _twin(n, [], lambda k, qs: None))


REAL_TIME_STEPS = 200
STALL_S = 0.1  # longer than max_lag_ms (50 ms): a backlog to skip


def _real_time_flight(plan=lambda k, s, clock: ("echo",), sim=None, faults=()):
    """A real-time flight of REAL_TIME_STEPS on a virtual clock with an echoing companion."""
    clock = VirtualClock()
    h = Harness(Vehicle(sim, seed=SEED, reference=REFERENCE, faults=list(faults)), MavlinkVehicleConfig(duration_s=REAL_TIME_STEPS * DT_S, record_trace=True), clock)

    async def scenario():
        ticking = asyncio.ensure_future(clock.run())
        comp = asyncio.ensure_future(_echo_companion(h, lambda k, s: plan(k, s, clock)))
        gcs = asyncio.ensure_future(h.drain_gcs())
        async with h.mv:
            stats = await h.mv.run()
        for t in (comp, gcs, ticking):
            t.cancel()
        return stats

    return h, _run(scenario()), clock


def test_real_time_flies_on_corrections_carried_over_as_offsets():
    """Real-time mode flies on the companion's corrections. They arrive for the sample a step before; the firmware applies their offset
    (corrected minus measured pitch of that sample) to its newest measurement."""
    h, stats, clock = _real_time_flight()
    n = REAL_TIME_STEPS
    # the companion answers within the virtual millisecond: every step but the first flies on the previous sample's correction
    assert (stats.steps, stats.corrections_used, stats.steps_on_correction, stats.overruns) == (n, n - 1, n - 1, 0)
    assert stats.wall_time_s == pytest.approx(n * DT_S, abs=2 * DT_S) and stats.real_time_factor == pytest.approx(1.0, rel=0.01)
    rows = h.mv.trace().data
    used = rows[:, K.T_EXT_USED] == 1.0
    assert not used[0] and used[1:].all()
    offset = rows[used, K.T_PITCH_FEEDBACK] - rows[used, K.T_PITCH_MEAS]
    np.testing.assert_allclose(offset, CORRECTION_OFFSET_RAD, atol=1e-6)  # float32 wire precision


def test_the_firmware_refuses_forged_and_implausible_corrections_and_flies_on():
    """What the firmware takes: the companion's ODOMETRY for a sample it published lately, near
    its own measurement of it. A correction stamped 2^62 (which once froze out every later one),
    one 30 deg off, one for a sample never sent and one from another component are refused and
    counted; the firmware keeps flying on the companion's good corrections."""
    foreign = mavlink.MAVLink(None, 1, 200)

    def plan(k, s, clock):
        t_us, off = codec.time_usec_of(s), math.radians(30.0)
        if k == 50:
            return [codec.correction_message(2**62, s.pitch_rad), "echo"]
        if k == 60:
            return [codec.correction_message(t_us, s.pitch_rad + off, s.roll_rad, s.yaw_rad)]
        if k == 70:
            return [codec.correction_message(t_us + 500_000, s.pitch_rad), "echo"]
        if k == 80:
            return [("raw", codec.correction_message(t_us, s.pitch_rad + off).pack(foreign)), "echo"]
        return ["echo"]

    h, stats, _ = _real_time_flight(plan)
    n = REAL_TIME_STEPS
    assert (stats.corrections_unknown, stats.corrections_implausible, stats.corrections_foreign) == (2, 1, 1)
    assert stats.corrections_used == n - 1 and stats.steps_on_correction == n - 1  # the step after 60 flew on 59's offset
    rows = h.mv.trace().data
    used = rows[:, K.T_EXT_USED] == 1.0
    offset = rows[used, K.T_PITCH_FEEDBACK] - rows[used, K.T_PITCH_MEAS]
    np.testing.assert_allclose(offset, CORRECTION_OFFSET_RAD, atol=1e-6)  # nothing forged was ever flown


def test_an_outlier_is_not_flown_through_a_carried_over_offset():
    """A 25 deg outlier at step 100 in real time: its own correction comes a step late, and a
    gating answer 25 deg from the measurement is refused anyway (correction_max_offset_deg).
    Carrying the previous sample's offset onto the outlier flew it, as without a companion; the
    measurement jumped while the gyro did not, so the firmware does not carry it and holds its
    last external pitch (5 ms) for that step instead."""
    onset_k = 100

    def plan(k, s, clock):
        if k == onset_k:  # what a gating companion answers: the outlier taken out
            return [codec.correction_message(codec.time_usec_of(s), s.pitch_rad - math.radians(25), s.roll_rad, s.yaw_rad)]
        return ["echo"]

    h, stats, _ = _real_time_flight(plan, faults=[parse_fault(f"outlier:25@{onset_k * DT_S:g}")])
    rows = h.mv.trace().data
    flown_error = np.degrees(np.abs(rows[:, K.T_PITCH_FEEDBACK] - rows[:, K.T_PITCH_TRUE]))
    assert np.degrees(rows[onset_k, K.T_PITCH_MEAS] - rows[onset_k, K.T_PITCH_TRUE]) > 20  # the outlier was there
    assert stats.corrections_not_carried == 1 and stats.corrections_implausible == 1
    assert flown_error[onset_k - 5 : onset_k + 5].max() < 2.0  # never flown: at most noise and the 1 mrad


def test_px4_real_time_carries_each_correction_over_to_the_newest_sample():
    """px4 profile in real time: a correction arrives a step after its sample and is flown, as an offset on the newest
    sample carried forward by the estimate, until the next one; the firmware never falls back in a healthy stream."""
    h, stats, _ = _real_time_flight(sim=SimulationParams(profile="px4", rate_hz=100.0))
    n = REAL_TIME_STEPS
    assert (stats.steps, stats.corrections_used, stats.overruns) == (n, n - 1, 0)  # every step after the first correction brings the newest
    rows = h.mv.trace().data
    used = rows[:, K.T_EXT_USED] == 1.0
    assert not used[0] and used[1:].all()
    np.testing.assert_allclose(rows[used, K.T_PITCH_FEEDBACK] - rows[used, K.T_PITCH_EST], CORRECTION_OFFSET_RAD, atol=1e-6)  # float32 wire precision


def test_real_time_skips_a_backlog_as_one_overrun():
    def stall_at_100(k, s, clock):
        if k == 100:
            clock.stall(STALL_S)  # the process is descheduled for 100 ms after step 100
        return ("echo",)

    _, stats, _ = _real_time_flight(stall_at_100)
    assert (stats.steps, stats.overruns) == (REAL_TIME_STEPS, 1)
    # skipped, not caught up: the flight takes the stall longer in wall time
    assert stats.wall_time_s == pytest.approx(REAL_TIME_STEPS * DT_S + STALL_S, abs=2 * DT_S)


def test_stop_event_ends_an_open_ended_run_paced_by_the_clock():
    clock = VirtualClock()
    h = Harness(Vehicle(seed=SEED), MavlinkVehicleConfig(), clock)
    stop = asyncio.Event()
    stop_after_ms = 1500

    async def scenario():
        ticking = asyncio.ensure_future(clock.run())
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run(stop))
            await h.gcs_until(lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms >= stop_after_ms)
            stop.set()
            stats = await run
        ticking.cancel()
        return stats

    stats = _run(scenario())
    assert stats.overruns == 0
    assert stop_after_ms < stats.steps <= stop_after_ms + 2  # it stops within the batch that sent the ATTITUDE
    assert stats.steps == pytest.approx(clock.now_s / DT_S, abs=2)  # one step per millisecond of the (virtual) wall clock
    # HEARTBEAT, SYS_STATUS and EXTENDED_SYS_STATE at 1 Hz of wall time: at 0 s and 1 s; HEARTBEAT and
    # EXTENDED_SYS_STATE also once when the flight starts, ahead of its first sample
    assert [sum(1 for m in h.gcs_log if m.get_type() == t) for t in ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE")] == [3, 2, 3]
    phase = [m for m in h.gcs_log if m.get_type() == "EXTENDED_SYS_STATE"]
    assert phase[-1].landed_state == mavlink.MAV_LANDED_STATE_IN_AIR and phase[-1].vtol_state == mavlink.MAV_VTOL_STATE_UNDEFINED
    armed = [bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) for m in h.gcs_log if m.get_type() == "HEARTBEAT"]
    assert armed[-1]


def test_commands_params_ping_and_timesync_in_process():
    h = Harness(Vehicle(seed=SEED), MavlinkVehicleConfig(lockstep=True))  # never starts: no companion

    async def ask(msg, pred):
        await h.gcs.send(msg)
        return await h.gcs_until(pred)

    async def scenario():
        async with h.mv:
            run = asyncio.ensure_future(h.mv.run())
            hb = await h.gcs_until(lambda m: m.get_type() == "HEARTBEAT")
            assert hb.system_status == mavlink.MAV_STATE_STANDBY  # waiting for the companion
            ack = await ask(command_long(mavlink.MAV_CMD_NAV_TAKEOFF), lambda m: m.get_type() == "COMMAND_ACK")
            assert (ack.command, ack.result, ack.target_system, ack.target_component) == (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_RESULT_UNSUPPORTED, 255, 190)
            ack = await ask(command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_ATTITUDE), lambda m: m.get_type() == "COMMAND_ACK")
            assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no sample yet
            ver = await ask(command_long(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1), lambda m: m.get_type() == "AUTOPILOT_VERSION")
            assert ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            pong = await ask(mavlink.MAVLink_ping_message(123, 7, 0, 0), lambda m: m.get_type() == "PING")
            assert (pong.time_usec, pong.seq, pong.target_system, pong.target_component) == (123, 7, 255, 190)
            ts = await ask(mavlink.MAVLink_timesync_message(0, 555), lambda m: m.get_type() == "TIMESYNC")
            assert ts.ts1 == 555 and ts.tc1 > 0
            await h.gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
            params = [await h.gcs_until(lambda m: m.get_type() == "PARAM_VALUE") for _ in range(2)]
            assert {p.param_id: (p.param_count, p.param_type) for p in params} == {"MAV_SYS_ID": (2, mavlink.MAV_PARAM_TYPE_INT32), "SYS_FAILURE_EN": (2, mavlink.MAV_PARAM_TYPE_INT32)}
            one = await ask(mavlink.MAVLink_param_request_read_message(1, 1, b"SYS_FAILURE_EN", -1), lambda m: m.get_type() == "PARAM_VALUE")
            assert one.param_index == 1
            # a command for another component is not ours to answer, but is forwarded
            await h.gcs.send(command_long(mavlink.MAV_CMD_NAV_TAKEOFF, target=(1, 191)), command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYS_STATUS))
            status = await h.gcs_until(lambda m: m.get_type() == "SYS_STATUS")
            assert status.onboard_control_sensors_health == status.onboard_control_sensors_present
            forwarded = await h.until(h.companion, lambda m: m.get_type() == "COMMAND_LONG")
            run.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await run
            return forwarded, h.gcs_log

    forwarded, log = _run(scenario())
    assert (forwarded.command, forwarded.target_component, forwarded.get_srcComponent()) == (mavlink.MAV_CMD_NAV_TAKEOFF, 191, 190)
    # acknowledged once: the command for component 191 is the companion's to answer
    assert sum(1 for m in log if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_NAV_TAKEOFF) == 1


@pytest.mark.parametrize(
    "unit, ftype, instance, size, result, kind, value",
    [
        (ATT, mavlink.FAILURE_TYPE_WRONG, 0, 0.0, mavlink.MAV_RESULT_ACCEPTED, "hard_over", 2.0),
        (ATT, mavlink.FAILURE_TYPE_WRONG, 1, -1.5, mavlink.MAV_RESULT_ACCEPTED, "hard_over", -1.5),
        (ATT, mavlink.FAILURE_TYPE_STUCK, 0, NAN, mavlink.MAV_RESULT_ACCEPTED, "stuck", None),
        (ATT, mavlink.FAILURE_TYPE_STUCK, 0, 5.0, mavlink.MAV_RESULT_ACCEPTED, "stuck", 5.0),
        (ATT, mavlink.FAILURE_TYPE_SLOW, 0, 0.0, mavlink.MAV_RESULT_ACCEPTED, "slow_varying", 0.94),
        (ATT, mavlink.FAILURE_TYPE_GARBAGE, 0, 0.0, mavlink.MAV_RESULT_ACCEPTED, "outlier", 40.0),
        (ATT, mavlink.FAILURE_TYPE_OK, 0, 0.0, mavlink.MAV_RESULT_ACCEPTED, "clear", None),
        (ATT, mavlink.FAILURE_TYPE_OFF, 0, 0.0, mavlink.MAV_RESULT_UNSUPPORTED, None, None),
        (ATT, mavlink.FAILURE_TYPE_INTERMITTENT, 0, 0.0, mavlink.MAV_RESULT_UNSUPPORTED, None, None),
        (mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_WRONG, 0, 0.0, mavlink.MAV_RESULT_UNSUPPORTED, None, None),
        (ATT, mavlink.FAILURE_TYPE_WRONG, 4, 0.0, mavlink.MAV_RESULT_DENIED, None, None),
        (ATT, mavlink.FAILURE_TYPE_SLOW, 0, 11.0, mavlink.MAV_RESULT_DENIED, None, None),
        (NAN, mavlink.FAILURE_TYPE_WRONG, 0, 0.0, mavlink.MAV_RESULT_DENIED, None, None),
    ],
)
def test_failure_injection_mapping(unit, ftype, instance, size, result, kind, value):
    got, actions = fault_from_failure(unit, ftype, instance, size)
    assert got == result
    if kind is None:
        assert actions == ()
        return
    (action,) = actions
    if kind == "clear":
        assert isinstance(action, ClearFaults) and action.sensors == {("pitch", None), ("roll", None), ("yaw", None)}
    else:
        assert action.sensor == "pitch" and action.kind.label == kind
        assert action.display_size() == pytest.approx(value) if value is not None else action.value is None


@pytest.mark.parametrize("instance, sensor", [(2, "roll"), (3, "yaw")])
def test_the_attitude_units_instance_names_the_angle(instance, sensor):
    _, (action,) = fault_from_failure(ATT, mavlink.FAILURE_TYPE_WRONG, instance, 3.0)
    assert (action.sensor, action.imu, action.display_size()) == (sensor, None, pytest.approx(3.0))


@pytest.mark.parametrize(
    "unit, ftype, instance, size, axis, result, kinds",
    [
        (GYRO, mavlink.FAILURE_TYPE_STUCK, 1, 0.0, 0, mavlink.MAV_RESULT_ACCEPTED, [("gyro_x", 0, "stuck", None), ("gyro_y", 0, "stuck", None), ("gyro_z", 0, "stuck", None)]),
        (ACCEL, mavlink.FAILURE_TYPE_WRONG, 2, 0.0, 3, mavlink.MAV_RESULT_ACCEPTED, [("accel_z", 1, "hard_over", 1.5)]),
        (GYRO, mavlink.FAILURE_TYPE_WRONG, 0, 5.0, 2, mavlink.MAV_RESULT_ACCEPTED, [("gyro_y", 0, "hard_over", 5.0), ("gyro_y", 1, "hard_over", 5.0)]),  # 0: every IMU
        (GYRO, mavlink.FAILURE_TYPE_SLOW, 1, 0.0, 1, mavlink.MAV_RESULT_ACCEPTED, [("gyro_x", 0, "drift", 1.0)]),
        (ACCEL, mavlink.FAILURE_TYPE_GARBAGE, 1, 0.0, 2, mavlink.MAV_RESULT_ACCEPTED, [("accel_y", 0, "noise", 20.0)]),
        (GYRO, mavlink.FAILURE_TYPE_INTERMITTENT, 1, 0.0, 1, mavlink.MAV_RESULT_ACCEPTED, [("gyro_x", 0, "outlier", 200.0)]),
        (GYRO, mavlink.FAILURE_TYPE_DELAYED, 1, 0.0, 0, mavlink.MAV_RESULT_UNSUPPORTED, []),
        (GYRO, mavlink.FAILURE_TYPE_WRONG, 3, 0.0, 0, mavlink.MAV_RESULT_DENIED, []),  # IMU 2 of a vehicle with 2
        (GYRO, mavlink.FAILURE_TYPE_WRONG, 1, 0.0, 4, mavlink.MAV_RESULT_DENIED, []),  # no fourth axis
    ],
)
def test_imu_failures_map_to_faults_of_the_instance_and_axis(unit, ftype, instance, size, axis, result, kinds):
    got, actions = fault_from_failure(unit, ftype, instance, size, axis, imus=2)
    assert got == result
    assert [(a.sensor, a.imu, a.kind.label, a.display_size()) for a in actions] == [(s, i, k, v if v is None else pytest.approx(v)) for s, i, k, v in kinds]


def test_imu_off_and_ok_act_on_the_instance_as_px4s_sitl_does():
    _, (off,) = fault_from_failure(GYRO, mavlink.FAILURE_TYPE_OFF, 2, 0.0, imus=2)
    assert isinstance(off, ImuOff) and (off.sensor, off.imus) == ("gyro", (1,))
    _, (ok,) = fault_from_failure(ACCEL, mavlink.FAILURE_TYPE_OK, 0, 0.0, imus=2)
    assert isinstance(ok, ClearFaults) and ok.imus_on == ((0, "accel"), (1, "accel"))
    assert ok.sensors == {(f"accel_{a}", i) for a in "xyz" for i in (0, 1)}


def test_default_sizes_are_documented_values():
    assert {k.label: v for k, v in DEFAULT_FAULT_SIZES.items()} == {"hard_over": 2.0, "stuck": None, "slow_varying": 0.94, "outlier": 40.0}
    assert {s: {k.label: v for k, v in d.items()} for s, d in DEFAULT_IMU_FAULT_SIZES.items()} == {
        "gyro": {"hard_over": 20.0, "stuck": None, "drift": 1.0, "noise": 20.0, "outlier": 200.0},
        "accel": {"hard_over": 1.5, "stuck": None, "drift": 0.1, "noise": 20.0, "outlier": 30.0},
    }


def test_vehicle_refuses_steps_below_a_millisecond():
    from sitl_shim.params import FirmwareParams, SimulationParams

    veh = Vehicle(sim=SimulationParams(firmware=FirmwareParams(dt_s=5e-4)))
    with pytest.raises(ValueError, match="1 ms"):
        MavlinkVehicle(veh, {})


# --- command line --------------------------------------------------------------------

@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--speed", "0"], "argument --speed"),
        (["--fault", "bogus:1@2"], "argument --fault"),
        (["--reference", "90@0"], "argument --reference"),
        (["--gcs-port", "0"], "argument --gcs-port"),
        (["--lockstep-timeout-ms", "x"], "argument --lockstep-timeout-ms"),
        (["--lockstep", "--speed", "2"], "argument --speed"),
        (["--profile", "ardupilot"], "argument --profile"),
        (["--profile", "px4", "--rate-hz", "20"], "argument --rate-hz"),
        (["--rate-hz", "250"], "argument --rate-hz"),  # the paper profile streams every 1 kHz step
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(argv, needle, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err and err.count("\n") == 1


def test_port_in_use_is_a_one_line_error(capsys):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCALHOST, 0))
        port = s.getsockname()[1]
        args = build_parser().parse_args(["--gcs-local-port", str(port), "--onboard-local-port", "0", "--duration", "0.01"])
        code = run_sitl(args)
    err = capsys.readouterr().err
    assert code == 1 and f"cannot bind UDP 127.0.0.1:{port}" in err


# --- as a process, over UDP ---------------------------------------------------------

LOCKSTEP_STEPS = 1000
INJECT_AT_STEP = 300
SCRIPTED = "stuck:hold@0.7"


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """One lockstep flight of the vehicle process with this test as companion and GCS.

    Before the companion's first HEARTBEAT the GCS changes two intervals on
    its link; during the flight it injects a hard-over through
    MAV_CMD_INJECT_FAILURE, the companion sends a NAMED_VALUE_FLOAT, and both
    links get garbage. Every sample is answered with ODOMETRY = measured
    pitch + 1 mrad.
    """
    tmp = tmp_path_factory.mktemp("lockstep")
    gcs, onboard = UdpPeer(255, 190), UdpPeer(1, codec.COMPANION_COMPONENT_ID)
    trace, summary = tmp / "trace.npz", tmp / "vehicle_summary.json"
    proc = SitlProcess(
        tmp, "--lockstep", "--lockstep-timeout-ms", LONG_TIMEOUT_MS, "--duration", LOCKSTEP_STEPS * DT_S, "--seed", SEED, "--fault", SCRIPTED, "--trace", trace,
        "--summary-json", summary,
        "--gcs-port", gcs.port, "--gcs-local-port", 0, "--onboard-port", onboard.port, "--onboard-local-port", 0, "--log-level", "warning",
    )
    try:
        gcs.wait_type("HEARTBEAT", 10.0)
        onboard.wait_type("HEARTBEAT", 5.0)
        gcs.send(_heartbeat(mavlink.MAV_TYPE_GCS))
        set_iv = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        gcs.send(command_long(set_iv, mavlink.MAVLINK_MSG_ID_ATTITUDE, 10_000), command_long(set_iv, mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, -1))
        acks = [gcs.wait_type("COMMAND_ACK", 5.0) for _ in range(2)]
        onboard.send(_heartbeat())
        asm = codec.SampleAssembler(system_id=1, component_id=1)
        samples, inject_ack = [], None
        named = mavlink.MAVLink_named_value_float_message(0, b"aftc_p", 0.5)
        named_bytes = b""
        deadline = time.monotonic() + 30.0
        while proc.proc.poll() is None or select.select([gcs, onboard], [], [], 0)[0]:
            left = deadline - time.monotonic()
            assert left > 0, "lockstep flight did not finish in time"
            ready, _, _ = select.select([gcs, onboard], [], [], min(left, 0.5))
            for peer in ready:
                for m in peer.read_ready():
                    if peer is gcs:
                        if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_INJECT_FAILURE:
                            inject_ack = m
                        continue
                    s = asm.add(m)
                    if s is None:
                        continue
                    samples.append(s)
                    k = len(samples) - 1
                    if k == INJECT_AT_STEP:
                        gcs.send(_inject(mavlink.FAILURE_TYPE_WRONG))
                        gcs.send_raw(b"\xfd\x09garbage" + bytes(range(40)))
                        onboard.send_raw(b"\x00\xfe\x05junk")
                        named_bytes = onboard.send(named)
                    onboard.send(codec.correction_message(codec.time_usec_of(s), s.pitch_rad + CORRECTION_OFFSET_RAD, s.roll_rad, s.yaw_rad))
        code = proc.wait()
        yield {
            "code": code, "stdout": proc.stdout, "stderr": proc.stderr, "gcs": gcs.log, "onboard": onboard.log, "samples": samples,
            "acks": acks, "inject_ack": inject_ack, "trace": np.load(trace), "named_bytes": named_bytes,
            "summary": json.loads(summary.read_text(encoding="utf-8")), "files": sorted(p.name for p in tmp.iterdir()),
        }
    finally:
        proc.close()
        gcs.close()
        onboard.close()


def _count(log, type_name):
    return sum(1 for m in log if m.get_type() == type_name)


def test_process_exits_cleanly_with_a_summary(lockstep_run):
    assert lockstep_run["code"] == 0, lockstep_run["stderr"]
    stats = lockstep_run["summary"]["stats"]
    assert (stats["steps"], stats["lockstep_timeouts"], stats["corrections_used"], stats["faults_injected"]) == (LOCKSTEP_STEPS, 0, LOCKSTEP_STEPS, 1)
    assert stats["sim_time_s"] == pytest.approx(LOCKSTEP_STEPS * DT_S) and stats["real_time_factor"] > 0
    assert lockstep_run["stdout"].startswith(f"sitl: {LOCKSTEP_STEPS} steps")  # the human line, still on stdout


def test_process_summary_lists_the_faults_and_the_metrics(lockstep_run):
    doc = lockstep_run["summary"]
    injected_at = _injection_time(lockstep_run)
    assert doc["faults"] == [
        {"kind": "hard_over", "size": pytest.approx(2.0), "sensor": "pitch", "imu": None, "unit": "deg", "t_s": pytest.approx(injected_at, abs=1e-12), "source": "command", "cleared_t_s": None},
        {"kind": "stuck", "size": None, "sensor": "pitch", "imu": None, "unit": "deg", "t_s": 0.7, "source": "scripted", "cleared_t_s": None},
    ]
    trace = lockstep_run["trace"]
    data = np.column_stack([trace[name] for name in K.TRACE_NAMES])
    expected = compute_metrics(data[:, K.T_TIME], data[:, K.T_PITCH_TRUE], data[:, K.T_REF], data[:, K.T_REF_TD], list(REFERENCE), [injected_at, 0.7], DT_S)
    twin = run_scenario(ScenarioConfig(seed=SEED, duration_s=LOCKSTEP_STEPS * DT_S)).trace.data  # the same flight without the faults
    effect = fault_effect_settling(data[:, K.T_PITCH_TRUE], twin[:, K.T_PITCH_TRUE], data[:, K.T_REF], injected_at, DT_S, max(abs(r) for _, r in REFERENCE))
    assert doc["metrics"] == {**expected.to_json(), "fault_effect_settling_s": effect}
    assert lockstep_run["files"] == ["sitl.stderr", "sitl.stdout", "trace.npz", "vehicle_summary.json"]  # written through a temporary file, none left


@pytest.mark.parametrize("option", ["--summary-json", "--trace"])
def test_an_output_path_in_a_missing_folder_is_refused_before_flying(option, tmp_path, capsys):
    code = main([option, str(tmp_path / "missing" / "out.json"), "--duration", "0.01", "--gcs-local-port", "0", "--onboard-local-port", "0"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""  # nothing flew: no summary line
    assert err.count("\n") == 1 and f"argument {option}: no such directory: {tmp_path / 'missing'}" in err


def test_heartbeat_identity(lockstep_run):
    hb = next(m for m in lockstep_run["gcs"] if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1)
    assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type, hb.autopilot) == (1, 1, mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == 7 << 16 and hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_streams_per_simulated_second(lockstep_run):
    gcs, onboard = lockstep_run["gcs"], lockstep_run["onboard"]
    assert [a.result for a in lockstep_run["acks"]] == [mavlink.MAV_RESULT_ACCEPTED] * 2
    assert [_count(onboard, t) for t in ("HIGHRES_IMU", "ATTITUDE", "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS")] == [1000, 1000, 1000, 1000, 50]
    assert [_count(gcs, t) for t in ("HIGHRES_IMU", "ATTITUDE", "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS")] == [50, 100, 50, 50, 0]
    assert len(lockstep_run["samples"]) == LOCKSTEP_STEPS


def test_trace_equals_the_in_process_twin_bit_for_bit(lockstep_run):
    injected_at = _injection_time(lockstep_run)
    trace = lockstep_run["trace"]
    data = np.column_stack([trace[name] for name in K.TRACE_NAMES])
    faults = [parse_fault(SCRIPTED), FaultSpec.from_display("hard_over", 2.0, injected_at)]
    np.testing.assert_array_equal(data, _twin(LOCKSTEP_STEPS, faults, lambda k, qs: qs.pitch_rad + CORRECTION_OFFSET_RAD))
    # and what the companion received is exactly the quantized twin sample
    assert lockstep_run["samples"][0].time_s == 0.0 and lockstep_run["samples"][-1].time_s == (LOCKSTEP_STEPS - 1) * 1e-3


def _injection_time(run) -> float:
    """Onset of the commanded fault, from the STATUSTEXT the ground station received."""
    texts = [m.text for m in run["gcs"] if m.get_type() == "STATUSTEXT" and m.severity == mavlink.MAV_SEVERITY_WARNING]
    hits = [re.fullmatch(r"Pitch fault: hard_over 2 deg @ ([0-9.]+) s", t) for t in texts]
    (t_s,) = [float(h.group(1)) for h in hits if h]
    return round(t_s / DT_S) * DT_S


def test_inject_failure_moves_attitude_pitch_by_two_degrees_against_the_gyro(lockstep_run):
    assert lockstep_run["inject_ack"].result == mavlink.MAV_RESULT_ACCEPTED
    k0 = round(_injection_time(lockstep_run) / DT_S)
    assert INJECT_AT_STEP < k0 <= INJECT_AT_STEP + 3  # applied at the next step or so
    att = [m for m in lockstep_run["onboard"] if m.get_type() == "ATTITUDE"]
    pitch = np.array([m.pitch for m in att])
    gyro_angle = np.cumsum([m.pitchspeed * DT_S for m in att])  # roll ~ 0: pitch rate = gyro y
    offset = pitch - gyro_angle
    window = 30
    jump = offset[k0 : k0 + window].mean() - offset[k0 - window : k0].mean()
    assert jump == pytest.approx(2 * DEG, abs=0.3 * DEG)


def test_statustext_announces_injected_and_scripted_faults(lockstep_run):
    texts = [m.text for m in lockstep_run["gcs"] if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("Pitch fault: hard_over 2 deg @ 0.3") for t in texts)
    assert "Pitch fault: stuck hold @ 0.700 s" in texts


def test_forwarding_between_links(lockstep_run):
    gcs = lockstep_run["gcs"]
    named = [m for m in gcs if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert len(named) == 1 and (named[0].get_srcSystem(), named[0].get_srcComponent()) == (1, 191)
    assert bytes(named[0].get_msgbuf()) == lockstep_run["named_bytes"]  # unchanged, byte for byte
    assert _count(gcs, "ODOMETRY") == LOCKSTEP_STEPS  # the corrections too, as PX4 forwards
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191 for m in gcs)
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 190 for m in lockstep_run["onboard"])
    # the GCS's own command was consumed by the autopilot, not forwarded to the companion
    assert not any(m.get_type() == "COMMAND_LONG" for m in lockstep_run["onboard"])


def test_malformed_bytes_are_counted_not_fatal(lockstep_run):
    assert lockstep_run["summary"]["stats"]["bad_frames"] >= 2


@contextlib.contextmanager
def _realtime_process(tmp_path, *args, wait_on="gcs"):
    """A real-time vehicle process at twice real speed, once its first HEARTBEAT arrives on ``wait_on``:
    (process, GCS peer, onboard peer, summary path); everything closed on the way out."""
    gcs, onboard = UdpPeer(255, 190), UdpPeer(1, 191)
    summary = tmp_path / "vehicle_summary.json"
    proc = SitlProcess(
        tmp_path, *args, "--speed", 2, "--gcs-port", gcs.port, "--gcs-local-port", 0, "--onboard-port", onboard.port, "--onboard-local-port", 0,
        "--log-level", "warning", "--summary-json", summary,
    )
    try:
        (gcs if wait_on == "gcs" else onboard).wait_type("HEARTBEAT", 10.0)
        yield proc, gcs, onboard, summary
    finally:
        proc.close()
        gcs.close()
        onboard.close()


@pytest.fixture
def realtime_vehicle(tmp_path):
    with _realtime_process(tmp_path) as (proc, gcs, _, summary):
        yield proc, gcs, summary


def test_real_time_process_answers_commands_and_stops_on_sigterm(realtime_vehicle):
    proc, gcs, summary = realtime_vehicle
    gcs.send(command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    ack = gcs.wait_type("COMMAND_ACK", command=mavlink.MAV_CMD_REQUEST_MESSAGE)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ver = gcs.wait_type("AUTOPILOT_VERSION")
    assert ver.get_srcComponent() == 1 and ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    gcs.send(command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert gcs.wait_type("COMMAND_ACK", command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_UNSUPPORTED
    # the GCS stream: 50 ATTITUDE per simulated second, whatever the pacing
    first = gcs.wait_type("ATTITUDE")
    t0 = (first.time_boot_ms // 1000 + 1) * 1000
    stamps = []
    gcs.wait_for(lambda m: m.get_type() == "ATTITUDE" and (stamps.append(m.time_boot_ms) or m.time_boot_ms >= t0 + 1000), 10.0)
    assert sum(1 for t in stamps if t0 <= t < t0 + 1000) == 50
    assert proc.stop() == 0
    doc = json.loads(summary.read_text(encoding="utf-8"))  # written at exit on SIGTERM too
    assert doc["stats"]["steps"] > t0 + 1000 and doc["faults"] == [] and doc["metrics"] is None  # flown past the last ATTITUDE seen; no --trace, no metrics


@pytest.fixture
def px4_realtime_vehicle(tmp_path):
    with _realtime_process(tmp_path, "--profile", "px4", wait_on="onboard") as (proc, _, onboard, summary):
        yield proc, onboard, summary


def test_px4_process_streams_like_px4_on_the_onboard_link(px4_realtime_vehicle):
    """``aftc sitl --profile px4`` over UDP: 250 ATTITUDE and HIGHRES_IMU and 100 ATTITUDE_TARGET per simulated
    second, no ACTUATOR_CONTROL_TARGET, the flight phase in EXTENDED_SYS_STATE."""
    proc, onboard, summary = px4_realtime_vehicle
    first = onboard.wait_type("ATTITUDE")
    t0 = (first.time_boot_ms // 1000 + 1) * 1000
    onboard.wait_for(lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms >= t0 + 1000, 10.0)
    onboard.wait_type("EXTENDED_SYS_STATE", 5.0)
    assert proc.stop() == 0
    log = onboard.log

    def count(type_name, stamp):
        return sum(1 for m in log if m.get_type() == type_name and t0 <= stamp(m) < t0 + 1000)

    assert count("ATTITUDE", lambda m: m.time_boot_ms) == 250
    assert count("HIGHRES_IMU", lambda m: m.time_usec // 1000) == 250
    assert count("ATTITUDE_TARGET", lambda m: m.time_boot_ms) == 100
    assert not any(m.get_type() == "ACTUATOR_CONTROL_TARGET" for m in log)
    assert any(m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR for m in log)
    doc = json.loads(summary.read_text(encoding="utf-8"))
    assert (doc["profile"], doc["rate_hz"]) == ("px4", 250.0)


# --- the hold of a compensation through a silent companion --------------------------------

HOLD_STEPS = 1200
HOLD_FAULT = "stuck:hold@0.3"
HOLD_SILENT_FROM = 400  # the companion's last answer is for step 399


def _fly_with_a_witness_companion(hold_s: float, answer=lambda k: k < HOLD_SILENT_FROM):
    """Lockstep, a stuck sensor from 0.3 s, and a companion that flies the vehicle on its own
    gyro witness (the pitch at the onset plus the integrated Euler rate, as the daemon's
    stuck compensation) while ``answer(k)``; otherwise it hands back the measurement (the
    string "measurement") or answers 'failed' (False: what a silent companion leaves too, a
    lockstep timeout, whose wall-clock wait would make the test load-dependent)."""
    veh = Vehicle(seed=SEED, reference=REFERENCE, faults=[parse_fault(HOLD_FAULT)])
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=HOLD_STEPS * DT_S, record_trace=True, lockstep_timeout_ms=LONG_TIMEOUT_MS, correction_hold_s=hold_s))
    witness = {"pitch": None, "rate": 0.0}

    def plan(k, s):
        rate = s.gyro_y_rad_s * math.cos(s.roll_rad) - s.gyro_z_rad_s * math.sin(s.roll_rad)
        w = s.pitch_rad if witness["pitch"] is None or k <= 300 else witness["pitch"] + witness["rate"] * DT_S
        witness["pitch"], witness["rate"] = w, rate
        what = answer(k)
        if what is True:
            return [codec.correction_message(codec.time_usec_of(s), w, s.roll_rad, s.yaw_rad)]
        if what == "measurement":
            return [codec.correction_message(codec.time_usec_of(s), s.pitch_rad, s.roll_rad, s.yaw_rad)]
        return ["failed"]

    stats = _fly_echoed(h, plan)
    data = h.mv.trace().data
    return stats, data


def _worst_error_deg(data, first: int) -> float:
    return float(np.degrees(np.max(np.abs(data[first:, K.T_PITCH_TRUE] - data[first:, K.T_REF]))))


def test_a_compensation_is_held_on_the_gyro_while_the_companion_cannot_answer():
    held, data = _fly_with_a_witness_companion(hold_s=5.0)
    off, data_off = _fly_with_a_witness_companion(hold_s=0.0)
    silent = HOLD_STEPS - HOLD_SILENT_FROM
    assert held.lockstep_timeouts == off.lockstep_timeouts == 0
    assert (held.corrections_rejected, off.corrections_rejected) == (silent, silent)
    assert (held.steps_on_hold, off.steps_on_hold) == (silent, 0)
    # with the hold the vehicle flies on, the stuck sensor set aside; without it, it flies on
    # the stuck sensor again and loses control (as with no companion at all)
    assert _worst_error_deg(data, HOLD_SILENT_FROM) < 1.0
    assert _worst_error_deg(data_off, HOLD_SILENT_FROM) > 10.0
    # what it flew on: the last compensation plus the gyro's turn since, not the measurement
    fb = data[HOLD_SILENT_FROM:, K.T_PITCH_FEEDBACK]
    assert np.all(fb != data[HOLD_SILENT_FROM:, K.T_PITCH_MEAS])


def test_the_hold_ends_after_correction_hold_s_or_at_the_companions_next_word():
    short, _ = _fly_with_a_witness_companion(hold_s=0.2)
    assert short.steps_on_hold == 200  # the last compensation is for step 399: held to step 599
    # the companion back, handing the measurement back: it vouches for it, the hold ends
    back, data = _fly_with_a_witness_companion(hold_s=5.0, answer=lambda k: True if k < HOLD_SILENT_FROM else ("measurement" if k >= 500 else False))
    assert back.steps_on_hold == 100
    np.testing.assert_allclose(data[500:, K.T_PITCH_FEEDBACK], data[500:, K.T_PITCH_MEAS], rtol=0, atol=1e-6)  # its float32 quaternion


def test_a_bias_compensation_is_held_as_its_offset_while_the_measurement_lives():
    """A 3 deg hard-over compensated, then the companion answers 'failed': the measurement still
    moves as the gyro says, so the firmware keeps the compensation's offset on it (no gyro drift
    accumulates), not the dead reckoning of a frozen sensor."""
    bias = math.radians(3.0)
    veh = Vehicle(seed=SEED, reference=REFERENCE, faults=[parse_fault("hard_over:3@0.2")])
    h = Harness(veh, MavlinkVehicleConfig(lockstep=True, duration_s=HOLD_STEPS * DT_S, record_trace=True, lockstep_timeout_ms=LONG_TIMEOUT_MS))

    def plan(k, s):
        if k < HOLD_SILENT_FROM:
            return [codec.correction_message(codec.time_usec_of(s), s.pitch_rad - (bias if k >= 200 else 0.0) + CORRECTION_OFFSET_RAD, s.roll_rad, s.yaw_rad)]
        return ["failed"]

    stats = _fly_echoed(h, plan)
    data = h.mv.trace().data
    assert stats.steps_on_hold == HOLD_STEPS - HOLD_SILENT_FROM
    held = data[HOLD_SILENT_FROM:]
    np.testing.assert_allclose(held[:, K.T_PITCH_FEEDBACK], held[:, K.T_PITCH_MEAS] - bias + CORRECTION_OFFSET_RAD, rtol=0, atol=1e-6)
    assert _worst_error_deg(data, HOLD_SILENT_FROM) < 1.0
