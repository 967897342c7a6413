"""The companion daemon: settings, and the Companion on memory links (fake autopilot and MavlinkVehicle)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import re

import pytest
from pydantic import ValidationError

from aftc_companion.apps import cli
from aftc_companion.io import mavlink_codec as codec
from aftc_companion.apps.daemon import (
    CORRECTION_QUALITY_FAILED,
    STATUSTEXT_SEVERITY,
    CompanionSettings,
    detection_text,
    load_settings,
    statustext_messages,
)
from aftc_companion.apps.daemon.companion import SAMPLES_STALE_S, Companion
from aftc_companion.apps.daemon.reports import detection_severity
from aftc_companion.core.diagnosis import Detection, Diagnoser, DiagnoserConfig
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.io.link import MavlinkEndpoint, memory_pair
from aftc_companion.io.mavlink_codec import mavlink
from aftc_companion.core.samples import quantize_sample
from aftc_companion.core.faults import parse_fault
from sitl_shim.mavlink import LinkRole, MavlinkVehicle, MavlinkVehicleConfig
from sitl_shim.scenario import DEFAULT_REFERENCE
from sitl_shim.vehicle import Vehicle

from tests.conftest import DT_S

SEED = 5
RUN_TIMEOUT_S = 30.0  # bound on any one in-process run
WAIT_S = 5.0  # bound on waiting for one answer
REFERENCE = tuple((r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE)
FLIGHT_S = 1.8  # the fault at 1.5 s is confirmed about 20 ms later
FAULT = "hard_over:2@1.5"
NAMED_VALUE_RATE_HZ = 10.0
SPOOF_STEPS = 40


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, RUN_TIMEOUT_S))


# --- settings ---------------------------------------------------------------------

def test_settings_precedence_file_then_environment_then_command_line(tmp_path, monkeypatch):
    toml = tmp_path / "companion.toml"
    toml.write_text('stream_rate_hz = 500\nmethod = "paper"\nnamed_value_rate_hz = 5\ntlog = "x.tlog"\n', encoding="utf-8")
    monkeypatch.setenv("AFTC_METHOD", "contrast")
    monkeypatch.setenv("AFTC_NAMED_VALUE_RATE_HZ", "20")
    args = cli.build_parser().parse_args(["run", "--config", str(toml), "--named-value-rate-hz", "2", "--no-send-correction"])
    cli_values = {k: getattr(args, k) for k in CompanionSettings.model_fields if hasattr(args, k)}
    assert cli_values == {"named_value_rate_hz": "2", "send_correction": False}  # unset options stay unset
    s = load_settings(args.config, cli_values)
    assert (s.stream_rate_hz, s.method, s.named_value_rate_hz, s.send_correction, str(s.tlog)) == (500.0, "contrast", 2.0, False, "x.tlog")
    assert (s.connection, s.system_id, s.component_id, s.autopilot_component_id) == ("udpin://127.0.0.1:14540", 1, 191, 1)
    with pytest.raises(ValidationError):
        s.system_id = 2  # frozen


def test_settings_component_ids_are_the_dialects():
    from aftc_companion.apps.daemon import settings

    assert settings.COMPANION_COMPONENT_ID == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER == codec.COMPANION_COMPONENT_ID
    assert settings.AUTOPILOT_COMPONENT_ID == mavlink.MAV_COMP_ID_AUTOPILOT1


@pytest.mark.parametrize(
    ("argv", "env", "toml", "needle"),
    [
        (["--stream-rate-hz", "0"], {}, None, "stream_rate_hz: Input should be greater than 0 (got '0') [from --stream-rate-hz]"),
        (["--connection", "tcp://127.0.0.1:1"], {}, None, "connection:"),
        (["--method", "magic"], {}, None, "method:"),
        ([], {"AFTC_SYSTEM_ID": "0"}, None, "[from AFTC_SYSTEM_ID]"),
        ([], {}, "bogus = 1\n", "bogus: unknown setting"),
        ([], {}, "named_value_rate_hz = -1\n", "named_value_rate_hz: "),
        ([], {}, "this is not toml", "config "),
        (["--config", "/nonexistent/companion.toml"], {}, None, "config /nonexistent/companion.toml"),
        (["--summary-json", "/nonexistent/dir/summary.json"], {}, None, "summary_json: no such directory: /nonexistent/dir"),
        (["--tlog", "/nonexistent/dir/c.tlog"], {}, None, "tlog: no such directory: /nonexistent/dir"),
    ],
)
def test_bad_settings_are_refused_in_one_line_naming_the_field(argv, env, toml, needle, tmp_path, monkeypatch, capsys):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    if toml is not None:
        path = tmp_path / "c.toml"
        path.write_text(toml, encoding="utf-8")
        argv = [*argv, "--config", str(path)]
    assert cli.main(["run", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aftc run: error: ") and err.count("\n") == 1 and needle in err, err


# --- reports (pure) -----------------------------------------------------------------

@pytest.mark.parametrize(
    ("kind", "size", "text", "severity"),
    [
        (FaultKind.HARD_OVER, 2.0412, "AFTC: hard_over 2.04 deg @1.519s", mavlink.MAV_SEVERITY_ERROR),
        (FaultKind.SLOW_VARYING, 0.9391, "AFTC: slow_varying x0.939 @1.519s", mavlink.MAV_SEVERITY_ERROR),
        (FaultKind.STUCK, 10.03, "AFTC: stuck 10.03 deg @1.519s", mavlink.MAV_SEVERITY_CRITICAL),
        (FaultKind.OUTLIER, None, "AFTC: outlier @1.519s", mavlink.MAV_SEVERITY_WARNING),
        (FaultKind.NORMAL, None, "AFTC: back to normal @1.519s", mavlink.MAV_SEVERITY_NOTICE),
    ],
)
def test_detection_text_and_severity(kind, size, text, severity):
    assert detection_text(Detection(1.519, kind, size)) == text
    assert STATUSTEXT_SEVERITY[kind] == severity
    (msg,) = statustext_messages(severity, text, 7)
    assert (msg.severity, msg.id, msg.chunk_seq) == (severity, 0, 0)


@pytest.mark.parametrize(
    ("det", "text", "severity"),
    [
        (Detection(12.007, FaultKind.HARD_OVER, 3.1, sensor="gyro_y", imu=0), "AFTC: imu0 gyro_y hard_over 3.1 deg/s @12.007s", mavlink.MAV_SEVERITY_CRITICAL),
        (Detection(5.28, FaultKind.HARD_OVER, -0.923, sensor="gyro_y"), "AFTC: imu? gyro_y hard_over -0.923 deg/s @5.280s", mavlink.MAV_SEVERITY_CRITICAL),
        (Detection(5.6, FaultKind.DRIFT, 0.318, sensor="accel_x", imu=2), "AFTC: imu2 accel_x drift 0.318 m/s^2/s @5.600s", mavlink.MAV_SEVERITY_ERROR),
        (Detection(6.2, FaultKind.SLOW_VARYING, 1.2008, sensor="gyro_x", imu=1), "AFTC: imu1 gyro_x slow_varying x1.2 @6.200s", mavlink.MAV_SEVERITY_CRITICAL),
        (Detection(5.004, FaultKind.OUTLIER, 2.048, sensor="accel_z", imu=1), "AFTC: imu1 accel_z outlier 2.05 m/s^2 @5.004s", mavlink.MAV_SEVERITY_WARNING),
        (Detection(6.5, FaultKind.NOISE, 2.08, sensor="gyro_y", imu=1), "AFTC: imu1 gyro_y noise x2.08 @6.500s", mavlink.MAV_SEVERITY_WARNING),
        (Detection(10.12, FaultKind.NORMAL, None, sensor="gyro_y", imu=1), "AFTC: imu1 gyro_y back to normal @10.120s", mavlink.MAV_SEVERITY_NOTICE),
    ],
)
def test_an_imu_channels_detection_names_its_imu_and_channel_at_the_sensors_severity(det, text, severity):
    assert detection_text(det) == text and len(text) <= 50
    assert detection_severity(det) == severity


def test_withdrawal_text_names_the_withdrawn_class():
    text = detection_text(Detection(1.819, FaultKind.NORMAL, None, withdrawn=FaultKind.SLOW_VARYING))
    assert text == "AFTC: slow_varying withdrawn, was noise @1.819s"
    assert len(statustext_messages(mavlink.MAV_SEVERITY_INFO, text, 1)) == 1  # one 50-character chunk


def test_long_statustext_is_chunked_as_mavlink_2_defines():
    text = "x" * 100
    chunks = statustext_messages(mavlink.MAV_SEVERITY_INFO, text, 9)
    assert [(len(c.text), c.id, c.chunk_seq) for c in chunks] == [(50, 9, 0), (50, 9, 1), (0, 9, 2)]
    chunks = statustext_messages(mavlink.MAV_SEVERITY_INFO, "y" * 60, 3)
    assert [(len(c.text), c.chunk_seq) for c in chunks] == [(50, 0), (10, 1)]


# --- a fake autopilot on a memory link --------------------------------------------------

class FakeAutopilot:
    """The other end of the companion's link: genuine samples from 1/1, and anyone else."""

    def __init__(self) -> None:
        self.companion_link, link = memory_pair()
        self.autopilot = MavlinkEndpoint(link, 1, 1)
        self.intruders = [MavlinkEndpoint(link, 2, 1), MavlinkEndpoint(link, 1, 42)]
        self._unread: list = []

    async def answer(self, pred=lambda m: m.get_type() == "ODOMETRY"):
        while True:
            while self._unread:
                m = self._unread.pop(0)
                if pred(m):
                    return m
            self._unread.extend(await asyncio.wait_for(self.autopilot.recv(), WAIT_S))


def _settings(**kw) -> CompanionSettings:
    return load_settings(None, kw, environ={})


def _samples(n: int, faults=()):
    veh = Vehicle(seed=SEED, reference=REFERENCE, faults=faults)
    out = []
    for _ in range(n):
        veh.sense()
        out.append(quantize_sample(veh.sample()))
        veh.actuate()
    return out


def _answer_each(models, samples, **settings):
    """Serve ``samples`` one by one through a daemon on an in-memory link, waiting for each
    answer; (the daemon's stats, the decoded answers)."""

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(**settings), fa.companion_link, models=models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            got = []
            for s in samples:
                await fa.autopilot.send(*codec.sample_messages(s))
                got.append(codec.decode_correction(await fa.answer()))
            stop.set()
            return await task, got

    return _run(scenario())


def _answer_each_lazily(loader, samples, **settings):
    """:func:`_answer_each` with the forests loaded only when the stream asks for them."""

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(**settings), fa.companion_link, models_loader=loader) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            got, texts = [], []

            def odometry_noting_texts(m) -> bool:
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                return m.get_type() == "ODOMETRY"

            for s in samples:
                await fa.autopilot.send(*codec.sample_messages(s))
                got.append(codec.decode_correction(await fa.answer(odometry_noting_texts)))
            stop.set()
            return await task, got, texts, comp

    return _run(scenario())


def test_forests_load_off_the_sample_path_when_the_applied_control_comes_and_answers_stay_the_same(witness_models):
    """Ours started without its forests: a stream with the applied control has them loaded once,
    on a worker thread, before the first decision; every answer is the eager daemon's."""
    import threading

    threads = []

    def loader():
        threads.append(threading.current_thread())
        return witness_models

    samples = _samples(round(FLIGHT_S / DT_S), faults=[parse_fault(FAULT)])
    stats, got, _, comp = _answer_each_lazily(loader, samples)
    eager_stats, eager = _answer_each(witness_models, samples)
    assert got == eager
    assert len(threads) == 1 and threads[0] is not threading.main_thread()
    assert stats.decisions == eager_stats.decisions > 0 and stats.decisions_without_models == 0
    assert stats.detections == eager_stats.detections == 1 and stats.models_load_ms is not None and stats.models_load_cpu_s > 0.0
    assert comp.models is witness_models


def test_a_stream_without_the_applied_control_never_loads_the_forests():
    calls = []
    samples = [dataclasses.replace(s, u_pitch_nm=math.nan, reference_pitch_rad=math.nan) for s in _samples(300)]
    stats, got, _, comp = _answer_each_lazily(lambda: calls.append(1), samples)
    assert calls == [] and comp.models is None and stats.mode == "model-free" and len(got) == len(samples)


def test_forests_that_fail_to_load_hand_the_stream_to_the_model_free_diagnosis():
    def loader():
        raise OSError("models/witness_classifier.onnx.gz: gone")

    stats, got, texts, _ = _answer_each_lazily(loader, _samples(400))
    assert "AFTC: models unusable, model-free diagnosis" in texts
    assert stats.mode == "model-free" and stats.models_load_ms is None and len(got) == 400


def test_samples_from_anyone_but_the_autopilot_are_counted_and_ignored(witness_models):
    samples = _samples(SPOOF_STEPS)
    reference = Diagnoser(witness_models, DiagnoserConfig.for_method("ours"))
    expected = [reference.update(s).theta_aftc_rad for s in samples]

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(), fa.companion_link, models=witness_models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            got = []
            for s in samples:
                forged = dataclasses.replace(s, pitch_rad=s.pitch_rad + 0.3)
                for ep in fa.intruders:  # a forged step first, with the genuine step's time stamps
                    await ep.send(*codec.sample_messages(forged))
                await fa.autopilot.send(*codec.sample_messages(s))
                got.append(await fa.answer())
            stop.set()
            return await task, got

    stats, answers = _run(scenario())
    assert stats.spoofed == 2 * 4 * SPOOF_STEPS
    assert stats.samples == SPOOF_STEPS and stats.corrections_sent == SPOOF_STEPS
    for s, m, theta in zip(samples, answers, expected):
        c = codec.decode_correction(m)
        assert c.time_usec == codec.time_usec_of(s) and c.quality == 100
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
        assert c.pitch_rad == codec.decode_correction(codec.correction_message(c.time_usec, theta, s.roll_rad, s.yaw_rad)).pitch_rad


def test_a_nan_sample_is_answered_with_quality_minus_one_and_garbage_is_counted(witness_models):
    samples = _samples(5)
    samples[2] = dataclasses.replace(samples[2], pitch_rad=math.nan)

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(), fa.companion_link, models=witness_models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            got = []
            for k, s in enumerate(samples):
                if k == 3:
                    await fa.autopilot.link.send(b"\xfd\x09garbage" + bytes(range(30)))
                await fa.autopilot.send(*codec.sample_messages(s))
                got.append(codec.decode_correction(await fa.answer()))
            stop.set()
            return await task, got

    stats, got = _run(scenario())
    assert [c.quality for c in got] == [100, 100, CORRECTION_QUALITY_FAILED, 100, 100]
    assert [c.time_usec for c in got] == [codec.time_usec_of(s) for s in samples]
    assert stats.invalid_samples == 1 and stats.corrections_failed == 1 and stats.bad_frames >= 1 and stats.handler_errors == 0


# --- a flight against MavlinkVehicle in lockstep ------------------------------------------

class RecordingLink:
    """A link that keeps every datagram its owner sends."""

    def __init__(self, link) -> None:
        self.link = link
        self.stats = link.stats
        self.sent: list[bytes] = []

    def send_nowait(self, data: bytes) -> None:
        self.sent.append(bytes(data))
        self.link.send_nowait(data)

    async def send(self, data: bytes) -> None:
        self.send_nowait(data)

    async def recv(self) -> bytes:
        return await self.link.recv()

    def set_receiver(self, on_datagram, on_close=None) -> None:
        self.link.set_receiver(on_datagram, on_close)

    def close(self) -> None:
        self.link.close()


def _parse_all(datagrams):
    rx = mavlink.MAVLink(None, 0, 0)
    rx.robust_parsing = True
    out = []
    for d in datagrams:
        out.extend(rx.parse_buffer(d) or [])
    return out


@pytest.fixture(scope="module")
def flight(witness_models, tmp_path_factory):
    """A lockstep flight of MavlinkVehicle (hard-over at 1.5 s) with the Companion; land on a fault."""
    tlog = tmp_path_factory.mktemp("daemon") / "companion.tlog"
    n = round(FLIGHT_S / DT_S)

    async def scenario():
        veh_onboard, comp_end = memory_pair()
        veh_gcs, gcs_end = memory_pair()
        veh = Vehicle(seed=SEED, reference=REFERENCE, faults=[parse_fault(FAULT)])
        mv = MavlinkVehicle(veh, {LinkRole.ONBOARD: veh_onboard, LinkRole.GCS: veh_gcs}, MavlinkVehicleConfig(lockstep=True, duration_s=FLIGHT_S, lockstep_timeout_ms=5000))
        link = RecordingLink(comp_end)
        gcs = MavlinkEndpoint(gcs_end, 255, 190)
        gcs_log: list = []

        async def drain():
            while True:
                gcs_log.extend(await gcs.recv())

        # no repeats of the standing fault (wall time): the texts below are exact
        settings = _settings(on_fault_command="land", named_value_rate_hz=NAMED_VALUE_RATE_HZ, tlog=str(tlog), fault_repeat_s=0)
        stop = asyncio.Event()
        async with Companion(settings, link, models=witness_models) as comp, mv:
            drainer = asyncio.ensure_future(drain())
            task = asyncio.ensure_future(comp.run(stop))
            vstats = await mv.run()
            stop.set()
            stats = await task
            drainer.cancel()
        return {"stats": stats, "vehicle": vstats, "sent": _parse_all(link.sent), "gcs": gcs_log, "detections": comp.detections, "tlog": tlog, "n": n}

    return _run(scenario())


def test_every_step_is_answered_and_flown(flight):
    n, stats, vstats = flight["n"], flight["stats"], flight["vehicle"]
    assert stats.samples == n and stats.corrections_sent == n and stats.spoofed == 0
    assert (vstats.steps, vstats.corrections_used, vstats.lockstep_timeouts) == (n, n, 0)
    assert stats.sample_messages == {"HIGHRES_IMU": n, "ATTITUDE": n, "ATTITUDE_TARGET": n, "ACTUATOR_CONTROL_TARGET": n}


def test_heartbeat_identity(flight):
    hb = next(m for m in flight["sent"] if m.get_type() == "HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type, hb.autopilot) == (1, 191, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)


def test_streams_are_requested_from_the_autopilot(flight):
    reqs = [m for m in flight["sent"] if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    samples = [m for m in reqs if int(m.param1) in codec.SAMPLE_MESSAGE_IDS]
    assert sorted(int(m.param1) for m in samples[:4]) == sorted(codec.SAMPLE_MESSAGE_IDS)
    assert all((m.target_system, m.target_component, m.param2) == (1, 1, 1000.0) for m in samples)



def test_statustext_on_the_confirmed_fault(flight):
    (det,) = flight["detections"]
    assert det.kind is FaultKind.HARD_OVER and 1.5 <= det.t_s < 1.6
    texts = [m for m in flight["sent"] if m.get_type() == "STATUSTEXT"]
    # how the stream is diagnosed, once, then the detection
    assert [(m.severity, m.text) for m in texts] == [(mavlink.MAV_SEVERITY_NOTICE, "AFTC: nominal diagnosis at 1000 Hz"), (mavlink.MAV_SEVERITY_ERROR, detection_text(det))]
    assert re.fullmatch(r"AFTC: hard_over \d\.\d\d deg @1\.5\d\ds", texts[1].text) and len(texts[1].text) <= 50
    # forwarded by the vehicle to its ground station, as the companion's own frame
    fwd = [m for m in flight["gcs"] if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191]
    assert [m.text for m in fwd] == [m.text for m in texts]


def test_named_values_at_their_rate_in_sample_time(flight):
    sent = flight["sent"]
    for type_name, name in (("NAMED_VALUE_INT", "aftc_kind"), ("NAMED_VALUE_FLOAT", "aftc_size"), ("NAMED_VALUE_FLOAT", "aftc_conf"), ("NAMED_VALUE_FLOAT", "aftc_meas"), ("NAMED_VALUE_FLOAT", "aftc_corr")):
        ms = [m for m in sent if m.get_type() == type_name and m.name == name]
        assert len(ms) == round(FLIGHT_S * NAMED_VALUE_RATE_HZ), name
        assert [m.time_boot_ms for m in ms] == [round(1000 * k / NAMED_VALUE_RATE_HZ) for k in range(len(ms))]
    kinds = [m for m in sent if m.get_type() == "NAMED_VALUE_INT"]
    assert kinds[0].value == FaultKind.NORMAL and kinds[-1].value == FaultKind.HARD_OVER


def test_a_measurement_beyond_float32_is_reported_as_nan_not_raised(witness_models):
    """Found by the million-case fuzz: a sample whose pitch float32 can hold but whose degrees it
    cannot (3e38 rad) is refused and answered 'failed', and its NAMED_VALUE aftc_meas is NaN:
    packing it raised OverflowError in the handler."""
    samples = _samples(3)
    samples[1] = dataclasses.replace(samples[1], pitch_rad=3e38)

    stats, got = _answer_each(witness_models, samples, named_value_rate_hz=1000.0)
    assert stats.handler_errors == 0 and got[1].quality == -1


def test_the_fault_command_is_sent_once(flight):
    cmds = [m for m in flight["sent"] if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_NAV_LAND]
    assert len(cmds) == 1 and (cmds[0].target_system, cmds[0].target_component) == (1, 1)
    stats = flight["stats"]
    assert stats.commands_sent == 1
    assert stats.command_acks.get(f"{mavlink.MAV_CMD_NAV_LAND}:{mavlink.MAV_RESULT_UNSUPPORTED}") == 1  # the simulated vehicle cannot land


def test_tlog_is_readable_by_pymavlink(flight, monkeypatch):
    monkeypatch.setenv("MAVLINK20", "1")  # mavutil picks its dialect from the environment
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(flight["tlog"]), dialect="common")
    counts: dict = {}
    stamps = []
    try:
        while (m := conn.recv_msg()) is not None:
            key = (m.get_type(), m.get_srcComponent())
            counts[key] = counts.get(key, 0) + 1
            stamps.append(m._timestamp)
            if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191:
                assert m.text.startswith(("AFTC: hard_over", "AFTC: nominal diagnosis"))
    finally:
        conn.close()
    n = flight["n"]
    assert counts[("ODOMETRY", 191)] == n and counts[("ATTITUDE", 1)] == n and counts[("STATUSTEXT", 191)] == 2
    assert counts[("HEARTBEAT", 191)] >= 1 and counts[("COMMAND_LONG", 191)] >= 5
    assert stamps == sorted(stamps) and stamps[0] > 1.6e9  # wall-clock seconds since the epoch


def test_an_autopilot_restart_resets_the_diagnosis(witness_models):
    """The boot clock starts again: without a reset every later sample would be refused."""
    first = _samples(1500)[-3:]  # samples near 1.5 s
    again = _samples(3)  # the restarted autopilot, from 0 s

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(), fa.companion_link, models=witness_models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            got, texts = [], []

            def odometry(m):  # keep the status texts that pass by on the way
                if m.get_type() == "STATUSTEXT":
                    texts.append(m)
                return m.get_type() == "ODOMETRY"

            for s in first + again:
                await fa.autopilot.send(*codec.sample_messages(s))
                got.append(codec.decode_correction(await fa.answer(odometry)))
            stop.set()
            return await task, got, texts

    stats, got, texts = _run(scenario())
    # the new clock's first two samples are off the time line until the third confirms it:
    # answered as failed (fly on your own), then diagnosed afresh
    assert [c.quality for c in got] == [100] * 3 + [-1, -1, 100]
    assert [c.time_usec for c in got[3:]] == [codec.time_usec_of(s) for s in again]
    assert stats.invalid_samples == 0 and (stats.restarts, stats.off_timeline_samples) == (1, 2)
    assert stats.handler_errors == 0  # the messages after an attitude off the time line once tripped the handler
    (text,) = [m for m in texts if "restarted" in m.text]
    assert text.severity == mavlink.MAV_SEVERITY_INFO



def test_a_re_read_detection_is_announced_and_the_summary_holds_the_revision(witness_models):
    """A 1.275 deg bias at 10 deg confirmed as a 0.98 gain (seed 5, passive flight) is re-read as
    hard_over when identification ends: a second STATUSTEXT ("now ...") and the revised record
    in the summary, from the diagnoser's Revision event."""
    samples = _samples(1850, faults=(parse_fault("hard_over:1.275@1.5"),))

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(), fa.companion_link, models=witness_models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            texts = []

            def odometry(m):
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                return m.get_type() == "ODOMETRY"

            for s in samples:
                await fa.autopilot.send(*codec.sample_messages(s))
                await fa.answer(odometry)
            stop.set()
            await task
            return comp.summary(), texts

    summary, texts = _run(scenario())
    assert texts[0] == "AFTC: nominal diagnosis at 1000 Hz"
    texts = texts[1:]
    assert [t.split(" @")[0].split(" ")[:2] for t in texts] == [["AFTC:", "slow_varying"], ["AFTC:", "now"]]
    assert texts[1].startswith("AFTC: now hard_over 1.") and texts[1].endswith("@1.800s")
    (record,) = summary["detections"]
    assert (record["kind"], record["kind_at_decision"]) == ("hard_over", "slow_varying")
    assert record["size_final"] == pytest.approx(1.275, rel=0.1)


def test_a_correction_beyond_the_envelope_is_answered_as_failed(witness_models):
    """A 2 deg hard-over compensated: with correction_max_offset_deg 1 the compensated pitch is
    too far from the measurement to send; every such answer says failed (quality -1), is counted,
    and the answers before the fault still carry the measurement at quality 100."""
    samples = _samples(1700, faults=(parse_fault("hard_over:2@1.5"),))

    stats, got = _answer_each(witness_models, samples, correction_max_offset_deg=1.0)
    before = got[: 1500]
    assert all(c.quality == 100 for c in before)
    assert stats.detections >= 1 and stats.corrections_implausible > 100
    assert stats.corrections_failed == stats.corrections_implausible
    assert sum(c.quality == -1 for c in got) == stats.corrections_implausible
    for c, s in zip(got, samples):  # nothing sent to fly on is more than 1 deg from the measurement
        if c.quality >= 0:
            assert abs(c.pitch_rad - quantize_sample(s).pitch_rad) <= math.radians(1.0) + 1e-6


def test_a_restarted_daemon_takes_back_the_compensation_of_its_flight(witness_models, tmp_path):
    """Killed while compensating a 2 deg hard-over, restarted on the same flight: the fault has
    no onset left to detect, so the new daemon takes the compensation back from its state file
    and answers its very first sample compensated. A file from another flight (its last
    sample after this one's first) is not taken back."""
    samples = _samples(1800, faults=(parse_fault("hard_over:2@1.5"),))
    state = tmp_path / "state.json"

    first, _ = _answer_each(witness_models, samples[:1700], state_file=str(state))
    assert first.detections == 1
    saved = json.loads(state.read_text(encoding="utf-8"))
    assert [c["kind"] for c in saved["corrections"]] == ["hard_over"] and saved["t_s"] == pytest.approx(1.699)
    again, got = _answer_each(witness_models, samples[1750:], state_file=str(state))  # 50 ms later on the vehicle's clock
    assert again.restored == 1 and again.detections == 0
    bias = saved["corrections"][0]["value"]
    assert got[0].pitch_rad == pytest.approx(quantize_sample(samples[1750]).pitch_rad - bias, abs=1e-6)
    # the same file for samples from before it was written: another flight, not taken back
    other, got = _answer_each(witness_models, samples[:20], state_file=str(state))
    assert other.restored == 0 and got[0].pitch_rad == pytest.approx(quantize_sample(samples[0]).pitch_rad, abs=1e-6)


def test_a_restarted_daemon_takes_back_a_stuck_compensation(witness_models, tmp_path, monkeypatch):
    """Killed while a stuck sensor's witness stands in, restarted 50 ms later: the state file
    holds the witness's pitch (written at least every STUCK_SAVE_INTERVAL_S while it stands in),
    and the new daemon stands it in from its first answer on, with no detection of its own."""
    from aftc_companion.apps.daemon import companion as companion_module

    samples = _samples(1800, faults=(parse_fault("stuck:hold@1.5"),))
    state = tmp_path / "state.json"
    writes = []
    real_write = companion_module.write_json_atomic

    def counting_write(path, doc):
        if str(path) == str(state):
            writes.append(doc["t_s"])
        real_write(path, doc)

    monkeypatch.setattr(companion_module, "write_json_atomic", counting_write)
    first, _ = _answer_each(witness_models, samples[:1700], state_file=str(state))
    assert first.detections == 1
    saved = json.loads(state.read_text(encoding="utf-8"))
    assert [c["kind"] for c in saved["corrections"]] == ["stuck"]
    stuck_writes = [t for t in writes if t > 1.52]
    assert len(stuck_writes) >= 1 and max(b - a for a, b in zip([1.52, *stuck_writes], stuck_writes)) <= companion_module.STUCK_SAVE_INTERVAL_S + 0.002
    again, got = _answer_each(witness_models, samples[1750:], state_file=str(state))
    assert again.restored == 1 and again.detections == 0
    frozen = quantize_sample(samples[1750]).pitch_rad
    assert all(c.quality >= 0 and abs(c.pitch_rad - frozen) > 1e-4 for c in got[1:])  # the witness, not the frozen sensor


def test_a_corrupt_state_file_is_counted_and_ignored(witness_models, tmp_path):
    state = tmp_path / "state.json"
    state.write_text('{"version": 1, "system_id": 1, "t_s": 1.0, "corrections": [{"kind": "hard_over", "value": "x"}]}', encoding="utf-8")
    comp = Companion(_settings(state_file=str(state)), FakeAutopilot().companion_link, models=witness_models)
    assert comp.stats.state_errors == 1 and comp._saved_state is None


def test_a_state_file_with_a_compensation_out_of_range_is_counted_and_ignored(witness_models, tmp_path):
    """Read, but no compensation the diagnosis can take back (a stuck pitch beyond 90 deg): the
    first sample is answered as measured, the file counted, nothing raised."""
    samples = _samples(5)
    state = tmp_path / "state.json"
    state.write_text(json.dumps({"version": 1, "system_id": 1, "t_s": samples[0].time_s - 0.01, "corrections": [{"kind": "stuck", "value": 2.0}]}), encoding="utf-8")

    stats, got = _answer_each(witness_models, samples, state_file=str(state))
    assert (stats.state_errors, stats.restored, stats.handler_errors) == (1, 0, 0)
    assert got[0].pitch_rad == pytest.approx(quantize_sample(samples[0]).pitch_rad, abs=1e-6)


@pytest.mark.parametrize("path", ["lane", "python"])
def test_frames_lost_on_the_way_are_counted_from_the_autopilots_sequence_numbers(witness_models, tmp_path, path):
    samples = _samples(12)
    # a tlog takes every frame through pymavlink and the daemon's Python, not the sample lane
    settings = _settings() if path == "lane" else _settings(tlog=str(tmp_path / "link.tlog"))

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(settings, fa.companion_link, models=witness_models) as comp:
            assert (comp._lane is not None) == (path == "lane")
            task = asyncio.ensure_future(comp.run(stop))
            for k, s in enumerate(samples):
                if k == 6:
                    fa.autopilot._tx.seq = (fa.autopilot._tx.seq + 5) % 256  # five frames the link lost
                await fa.autopilot.send(*codec.sample_messages(s))
                await fa.answer()
            stop.set()
            return await task

    stats = _run(scenario())
    assert stats.frames_lost == 5 and stats.samples == 12


def test_correction_quality_says_how_sure_the_diagnosis_is():
    from aftc_companion.apps.daemon.companion import correction_quality
    from aftc_companion.core.diagnosis import FaultStatus

    status = FaultStatus(1.0, FaultKind.HARD_OVER, 2.0, 0.8, None, False, True)
    assert correction_quality(status, changed=False) == 100  # the measurement itself
    assert correction_quality(status, changed=True) == 80
    assert correction_quality(dataclasses.replace(status, confidence=1.0), changed=True) == 100
    assert correction_quality(dataclasses.replace(status, confidence=0.001), changed=True) == 1
    gated = FaultStatus(1.0, FaultKind.NORMAL, None, 1.0, None, True, False)
    assert correction_quality(gated, changed=True) == 50


def test_a_px4_like_vehicle_is_diagnosed_model_free_at_its_rate(witness_models):
    """The shim in its PX4 profile (250 Hz, no ACTUATOR_CONTROL_TARGET): the daemon says
    model-free at 250 Hz, waits for armed and airborne, and finds the hard-over."""

    async def scenario():
        veh_onboard, comp_end = memory_pair()
        from sitl_shim.params import SimulationParams

        veh = Vehicle(SimulationParams(profile="px4"), seed=SEED, reference=REFERENCE, faults=[parse_fault(FAULT)])
        mv = MavlinkVehicle(veh, {LinkRole.ONBOARD: veh_onboard}, MavlinkVehicleConfig(lockstep=True, duration_s=FLIGHT_S, lockstep_timeout_ms=5000))
        link = RecordingLink(comp_end)
        stop = asyncio.Event()
        async with Companion(_settings(), link, models=witness_models) as comp, mv:
            task = asyncio.ensure_future(comp.run(stop))
            vstats = await mv.run()
            stop.set()
            stats = await task
        return stats, vstats, _parse_all(link.sent), comp

    stats, vstats, sent, comp = _run(scenario())
    assert stats.samples == round(FLIGHT_S * 250) and "ACTUATOR_CONTROL_TARGET" not in stats.sample_messages
    assert comp.diagnoser.mode == "model-free" and comp.diagnoser.rate_hz == pytest.approx(250, rel=0.02)
    texts = [m.text for m in sent if m.get_type() == "STATUSTEXT"]
    assert texts[0] == "AFTC: model-free diagnosis at 250 Hz"
    (det,) = comp.detections
    assert det.kind is FaultKind.HARD_OVER and 1.5 <= det.t_s <= 1.55 and det.size_est == pytest.approx(2.0, rel=0.05)


def test_the_landed_state_is_asked_for_when_the_autopilot_does_not_stream_it(witness_models):
    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        async with Companion(_settings(stream_retry_s=0.1), fa.companion_link, models=witness_models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            await fa.autopilot.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY, 3))
            reqs = []
            while len([m for m in reqs if int(m.param1) == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]) < 3:
                reqs.append(await fa.answer(lambda m: m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL))
            stop.set()
            await task
            return reqs

    reqs = _run(scenario())
    phase = [m for m in reqs if int(m.param1) == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]
    assert len(phase) == 3 and all(m.param2 == 500_000.0 for m in phase)  # 2 Hz, three tries


def test_heartbeat_state_and_the_standing_fault_repeated_at_most_every_3_s(witness_models):
    """HEARTBEAT system_status STANDBY before samples, in the warm-up and while the stream is
    silent, ACTIVE while diagnosing, CRITICAL while compensating; the standing fault's
    STATUSTEXT again only once ``fault_repeat_s`` (3 s) of wall time has passed, on a clock the
    test moves."""
    samples = _samples(1700, faults=(parse_fault(FAULT),))
    now = [100.0]

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        # heartbeats every 5 s: the test calls the repeat itself, the clock is its own
        async with Companion(_settings(heartbeat_rate_hz=0.2), fa.companion_link, models=witness_models, clock=lambda: now[0]) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            states = {"before": comp.system_status()}
            texts = []

            def odometry(m):
                if m.get_type() == "STATUSTEXT":
                    texts.append(m)
                return m.get_type() == "ODOMETRY"

            for k, s in enumerate(samples):
                await fa.autopilot.send(*codec.sample_messages(s))
                await fa.answer(odometry)
                if k == 500:
                    states["warm-up"] = comp.system_status()
                elif k == 1300:
                    states["diagnosing"] = comp.system_status()
                    now[0] += SAMPLES_STALE_S + 0.1
                    states["silent"] = comp.system_status()
            states["compensating"] = comp.system_status()
            said = len(texts)
            now[0] += 2.9
            early = comp.repeat_standing_fault()
            now[0] += 0.2
            late = comp.repeat_standing_fault()
            again = comp.repeat_standing_fault()
            texts.append(await fa.answer(lambda m: m.get_type() == "STATUSTEXT"))
            stop.set()
            stats = await task
            return states, texts, said, (early, late, again), stats, comp

    states, texts, said, repeats, stats, comp = _run(scenario())
    assert states == {"before": mavlink.MAV_STATE_STANDBY, "warm-up": mavlink.MAV_STATE_STANDBY, "diagnosing": mavlink.MAV_STATE_ACTIVE,
                      "silent": mavlink.MAV_STATE_STANDBY, "compensating": mavlink.MAV_STATE_CRITICAL}
    (det,) = comp.detections
    assert det.kind is FaultKind.HARD_OVER
    assert repeats == (False, True, False) and stats.fault_repeats == 1
    first = next(m for m in texts if m.text.startswith("AFTC: hard_over"))
    repeat = texts[said] if len(texts) > said else None
    assert first.severity == mavlink.MAV_SEVERITY_ERROR
    # the repeat: same fault, same decision time, same severity (the size may be the refined one)
    assert repeat is not None and repeat.severity == first.severity and repeat.text.split(" @")[1] == first.text.split(" @")[1]
    assert repeat.text.startswith("AFTC: hard_over ")


def _statustexts_of(models, samples, **settings):
    """Serve ``samples`` (answered or not, as ``settings`` say); (severity, text) of every
    STATUSTEXT the daemon sent, and its summary."""

    async def scenario():
        fa = FakeAutopilot()
        stop = asyncio.Event()
        texts = []

        def noting(m) -> bool:
            if m.get_type() == "STATUSTEXT":
                texts.append((m.severity, m.text))
            return m.get_type() == "ODOMETRY"

        async with Companion(_settings(**settings), fa.companion_link, models=models) as comp:
            task = asyncio.ensure_future(comp.run(stop))
            for s in samples:
                await fa.autopilot.send(*codec.sample_messages(s))
                if comp.settings.send_correction:
                    await fa.answer(noting)
                else:
                    await asyncio.sleep(0)
            with contextlib.suppress(TimeoutError):  # the rest of what it sent
                while True:
                    fa._unread.extend(await asyncio.wait_for(fa.autopilot.recv(), 0.2))
            stop.set()
            await task
            for m in fa._unread:
                noting(m)
            return texts, comp.summary()

    return _run(scenario())


def test_a_withdrawal_is_info_when_no_correction_for_the_fault_was_sent(witness_models):
    """A 20-sample bump of 1.6 sigma is confirmed, then withdrawn as noise (issue 23): a
    daemon that flew the correction says the withdrawal at WARNING; one that only reports
    (send_correction false: nothing changed for the vehicle) at INFO."""
    samples = _samples(2300)
    for k in range(1500, 1520):
        samples[k] = dataclasses.replace(samples[k], pitch_rad=samples[k].pitch_rad + 1.6 * 0.0045)
    for send, severity in ((True, mavlink.MAV_SEVERITY_WARNING), (False, mavlink.MAV_SEVERITY_INFO)):
        texts, summary = _statustexts_of(witness_models, samples, send_correction=send)
        withdrawn = [(sev, t) for sev, t in texts if "withdrawn, was noise" in t]
        assert len(withdrawn) == 1 and withdrawn[0][0] == severity, texts
        assert [d["withdrawn"] for d in summary["detections"]][-1] is not None


def test_a_change_below_the_reportable_size_is_counted_in_the_summary_not_reported(witness_models):
    """A 0.6 deg spike on the px4 shim's attitude (250 Hz, model-free): confirmed as an
    outlier but under ``min_report``'s 1 deg, so no STATUSTEXT, no detection, and the summary
    counts it under ``unreported`` (issue 23)."""

    async def scenario():
        veh_onboard, comp_end = memory_pair()
        from sitl_shim.params import SimulationParams

        veh = Vehicle(SimulationParams(profile="px4"), seed=SEED, reference=REFERENCE, faults=[parse_fault("outlier:0.6@1.5")])
        mv = MavlinkVehicle(veh, {LinkRole.ONBOARD: veh_onboard}, MavlinkVehicleConfig(lockstep=True, duration_s=FLIGHT_S, lockstep_timeout_ms=5000))
        link = RecordingLink(comp_end)
        stop = asyncio.Event()
        async with Companion(_settings(), link, models=witness_models) as comp, mv:
            task = asyncio.ensure_future(comp.run(stop))
            await mv.run()
            stop.set()
            stats = await task
        return stats, _parse_all(link.sent), comp

    stats, sent, comp = _run(scenario())
    assert comp.detections == [] and stats.detections == 0
    assert stats.unreported == {"outlier": 1} and comp.summary()["stats"]["unreported"] == {"outlier": 1}
    assert [m.text for m in sent if m.get_type() == "STATUSTEXT"] == ["AFTC: model-free diagnosis at 250 Hz"]
