"""The companion daemon ``aftc run``: diagnose pitch-sensor faults over MAVLink.

An edge module: it wires the numerical core (:class:`~aftc_companion.core.diagnosis.Diagnoser`,
reused as is) to a MAVLink link (:mod:`aftc_companion.io.link`) through the codec
(:mod:`aftc_companion.io.mavlink_codec`). ``docs/daemon.md`` is the reference; in short:

- :class:`CompanionSettings`: one frozen pydantic-settings model, read from a
  TOML file (``--config``), the environment (``AFTC_*``) and the command line;
  CLI overrides environment overrides file overrides defaults;
- :class:`Companion`: the owner object, ``async with Companion(settings, link) as c:
  stats = await c.run(stop)``. Its tasks, under one :class:`asyncio.TaskGroup`:
  receive (assemble one :class:`ImuSample` per step from the autopilot's own
  messages, run the diagnoser, answer with an ODOMETRY correction for that
  very sample, report confirmed detections), heartbeat (1 Hz wall clock),
  stream requests (MAV_CMD_SET_MESSAGE_INTERVAL until data flows) and the
  optional run-time limit;
- reports: STATUSTEXT per confirmed detection, severity by fault kind;
  NAMED_VALUE_INT ``aftc_kind`` and NAMED_VALUE_FLOAT ``aftc_size`` /
  ``aftc_conf`` paced in sample time; an optional standard command on a
  confirmed fault (MAV_CMD_NAV_LAND, ...);
- an optional ``.tlog`` of both directions (pymavlink's format), a summary JSON
  at exit, logs as text or JSON lines.

Exit codes of :func:`run_daemon`: 0 after a clean stop (duration, SIGINT,
SIGTERM), 1 when the link cannot be opened, 2 for a bad setting (one line
naming the field) or unusable models.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, BinaryIO, ClassVar, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from aftc_companion.io.argparsing import OneLineParser
from aftc_companion.core.diagnosis import WINDOW, Detection, Diagnoser, DiagnoserConfig, DiagnoserModels, FaultStatus, Method
from aftc_companion.io.models import load_models
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.io.link import Link, LinkClosed, LinkError, MavlinkEndpoint, open_link, parse_url
from aftc_companion.io.mavlink_codec import (
    COMPANION_COMPONENT_ID,
    CORRECTION_QUALITY_TRUSTED,
    SAMPLE_MESSAGE_IDS,
    SampleAssembler,
    correction_message,
    mavlink,
    time_usec_of,
)
from aftc_companion.core.samples import ImuSample

__all__ = [
    "CompanionSettings",
    "SettingsError",
    "load_settings",
    "Companion",
    "CompanionStats",
    "ON_FAULT_COMMANDS",
    "CORRECTION_QUALITY_FAILED",
    "STATUSTEXT_SEVERITY",
    "STREAM_MESSAGE_IDS",
    "detection_text",
    "statustext_messages",
    "fault_command",
    "JsonFormatter",
    "TlogWriter",
    "add_run_arguments",
    "run_daemon",
    "main",
]

log = logging.getLogger("aftc_companion.apps.daemon")  # also when run as __main__

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

#: ODOMETRY.quality of an answer the companion cannot stand behind: "fly on your own measurement".
CORRECTION_QUALITY_FAILED = -1

#: Streams the daemon needs, requested with MAV_CMD_SET_MESSAGE_INTERVAL.
STREAM_MESSAGE_IDS = SAMPLE_MESSAGE_IDS

#: STATUSTEXT severity of a confirmed detection, by fault kind.
STATUSTEXT_SEVERITY: dict[FaultKind, int] = {
    FaultKind.STUCK: mavlink.MAV_SEVERITY_CRITICAL,  # a dead sensor: the pitch is now the gyro's alone
    FaultKind.HARD_OVER: mavlink.MAV_SEVERITY_WARNING,
    FaultKind.SLOW_VARYING: mavlink.MAV_SEVERITY_WARNING,
    FaultKind.OUTLIER: mavlink.MAV_SEVERITY_NOTICE,  # a glitch, gated and gone
    FaultKind.NORMAL: mavlink.MAV_SEVERITY_INFO,  # back to normal
}

#: ``on_fault_command`` choices -> (command, params 1-7). ``hold`` uses PX4's custom
#: modes (main mode AUTO = 4, sub mode LOITER = 3), as QGroundControl sends it.
ON_FAULT_COMMANDS: dict[str, tuple[int, tuple[float, ...]] | None] = {
    "none": None,
    "land": (mavlink.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)),
    "rtl": (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0.0,) * 7),
    "hold": (mavlink.MAV_CMD_DO_SET_MODE, (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 3.0, 0.0, 0.0, 0.0, 0.0)),
}

_STATUSTEXT_CHUNK = 50
_NAMED_VALUE_NAME_MAX = 10
_WALL_TICK_S = 1.0


# --- settings ---------------------------------------------------------------------

class SettingsError(ValueError):
    """A setting is refused; the message is one line naming the field and its source."""


class CompanionSettings(BaseSettings):
    """Settings of the companion daemon (file < ``AFTC_*`` environment < command line < nothing else).

    Every field carries its unit (in the name or the description), bounds and a
    description; ``docs/daemon.md`` lists them.
    """

    model_config = SettingsConfigDict(env_prefix="AFTC_", frozen=True, extra="forbid", validate_default=True)

    #: Values read from the TOML file; :func:`load_settings` binds them to a subclass per load.
    file_values: ClassVar[Mapping[str, Any]] = MappingProxyType({})

    connection: str = Field("udpin://127.0.0.1:14540", description="MAVLink URL of the autopilot link: udpin://HOST:PORT, udpout://HOST:PORT or serial:///dev/ttyX:BAUD. Default: PX4's onboard (API) port.")
    system_id: int = Field(1, ge=1, le=255, description="MAVLink system id: the autopilot's, which the companion shares.")
    component_id: int = Field(COMPANION_COMPONENT_ID, ge=1, le=255, description="Component id the daemon speaks as (191, MAV_COMP_ID_ONBOARD_COMPUTER).")
    autopilot_component_id: int = Field(mavlink.MAV_COMP_ID_AUTOPILOT1, ge=1, le=255, description="Component whose samples are accepted and to which commands go (1, MAV_COMP_ID_AUTOPILOT1).")
    method: Literal["ours", "paper", "contrast"] = Field("ours", description="Diagnosis method: ours (witness features), the paper's, or the paper's sliding-window contrast.")
    models_dir: Path | None = Field(None, description="Directory of the trained models (default: the shipped models/).")
    stream_rate_hz: float = Field(1000.0, gt=0, le=10_000, description="Rate requested for HIGHRES_IMU, ATTITUDE, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET (Hz); 1000 = every firmware step.")
    stream_retry_s: float = Field(1.0, ge=0.1, le=60, description="Stream requests are repeated this often (s of wall time) while a stream is silent.")
    named_value_rate_hz: float = Field(10.0, ge=0, le=1000, description="NAMED_VALUE_INT aftc_kind and NAMED_VALUE_FLOAT aftc_size, aftc_conf per second of sample time (Hz); 0 = off.")
    heartbeat_rate_hz: float = Field(1.0, ge=0.2, le=10, description="HEARTBEAT rate (Hz of wall time); peers count a link lost after 4-5 missed ones.")
    send_correction: bool = Field(True, description="Send the ODOMETRY correction for every sample. Turn off against a real PX4, which cannot take a pitch from a companion.")
    on_fault_command: Literal["none", "land", "rtl", "hold"] = Field("none", description="Command sent once per confirmed fault: none, land (MAV_CMD_NAV_LAND), rtl (MAV_CMD_NAV_RETURN_TO_LAUNCH), hold (MAV_CMD_DO_SET_MODE PX4 AUTO.LOITER).")
    tlog: Path | None = Field(None, description="Record both directions to this .tlog file (pymavlink's format).")
    log_format: Literal["text", "json"] = Field("text", description="Log lines on stderr as text or as one JSON object per line.")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Logging level.")
    duration_s: float | None = Field(None, gt=0, le=1e7, description="Run this long (s of wall time), then exit; default: until SIGINT/SIGTERM.")
    summary_json: Path | None = Field(None, description="At exit write {detections: [...], stats: {...}} to this file.")

    @field_validator("connection")
    @classmethod
    def _check_connection(cls, v: str) -> str:
        return parse_url(v).url  # ValueError names the URL

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # first wins: command line (init kwargs), environment, the TOML file, defaults
        return (init_settings, env_settings, _TomlSource(settings_cls, getattr(settings_cls, "file_values", {})))


class _TomlSource(PydanticBaseSettingsSource):
    """Values already read from the TOML file (see :func:`load_settings`)."""

    def __init__(self, settings_cls: type[BaseSettings], values: Mapping[str, Any]) -> None:
        super().__init__(settings_cls)
        self._values = dict(values)

    def get_field_value(self, field, field_name: str):  # pragma: no cover - __call__ does the work
        return self._values.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._values)


def _env_name(name: str) -> str:
    return f"AFTC_{name.upper()}"


def load_settings(config_path: str | Path | None = None, cli: Mapping[str, Any] | None = None, environ: Mapping[str, str] | None = None) -> CompanionSettings:
    """Settings from a TOML file, the ``AFTC_*`` environment and command-line values.

    ``cli`` holds only the options given on the command line. ``environ``
    (default ``os.environ``) is consulted for the source of a refused value.
    Raises :class:`SettingsError` with one line naming the field.
    """
    import tomllib

    cli = dict(cli or {})
    environ = os.environ if environ is None else environ
    file_values: dict[str, Any] = {}
    if config_path is not None:
        path = Path(config_path)
        try:
            with open(path, "rb") as fh:
                file_values = tomllib.load(fh)
        except OSError as exc:
            raise SettingsError(f"config {path}: {exc.strerror or exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise SettingsError(f"config {path}: {exc}") from None
    # one subclass per load carries the file's values to the source hook; the class itself stays pure
    bound = type("CompanionSettings", (CompanionSettings,), {"file_values": MappingProxyType(file_values), "__module__": __name__})
    try:
        return bound(**cli)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = ".".join(str(p) for p in err["loc"]) or "settings"
        if name in cli:
            where = f"--{name.replace('_', '-')}"
        elif _env_name(name) in environ:
            where = _env_name(name)
        elif name in file_values:
            where = f"{config_path}: {name}"
        else:
            where = name
        got = err.get("input")
        got_s = "" if err["type"] in ("extra_forbidden", "missing") or isinstance(got, dict) else f" (got {got!r})"
        msg = err["msg"].replace("\n", " ")
        if err["type"] == "extra_forbidden":
            msg = "unknown setting"
        raise SettingsError(f"{name}: {msg}{got_s} [from {where}]") from None


# --- reports -----------------------------------------------------------------------

def detection_text(det: Detection) -> str:
    """The STATUSTEXT of a confirmed detection, e.g. ``AFTC: hard_over 2.04 deg @1.519s``."""
    kind = det.kind
    if kind is FaultKind.NORMAL:
        if det.withdrawn is not None:
            return f"AFTC: {det.withdrawn.label} withdrawn, was noise @{det.t_s:.3f}s"
        return f"AFTC: back to normal @{det.t_s:.3f}s"
    size = det.size_est
    if size is None or not math.isfinite(size):
        what = ""
    elif kind is FaultKind.SLOW_VARYING:
        what = f" x{size:.3f}"
    else:
        what = f" {size:.2f} deg"
    return f"AFTC: {kind.label}{what} @{det.t_s:.3f}s"


def statustext_messages(severity: int, text: str, chunk_id: int) -> list[mavlink.MAVLink_statustext_message]:
    """STATUSTEXT chunks of ``text`` (50 characters each, MAVLink 2 ``id``/``chunk_seq``).

    A text of at most 50 characters is one message with id 0. A longer one
    gets ``chunk_id`` (1..65535) and chunks 0, 1, ...; when its length is a
    multiple of 50 an empty chunk ends it (a receiver waits for a chunk
    shorter than 50).
    """
    raw = text.encode("ascii", "replace")
    if len(raw) <= _STATUSTEXT_CHUNK:
        return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
    if not 1 <= chunk_id <= 0xFFFF:
        raise ValueError(f"chunk_id must be within [1, 65535], got {chunk_id}")
    parts = [raw[i : i + _STATUSTEXT_CHUNK] for i in range(0, len(raw), _STATUSTEXT_CHUNK)]
    if len(parts[-1]) == _STATUSTEXT_CHUNK:
        parts.append(b"")
    if len(parts) > 256:
        raise ValueError("text too long for 256 STATUSTEXT chunks")
    return [mavlink.MAVLink_statustext_message(severity, p, chunk_id, i) for i, p in enumerate(parts)]


def fault_command(name: str, target: tuple[int, int]) -> mavlink.MAVLink_command_long_message | None:
    """The COMMAND_LONG for an ``on_fault_command`` choice (None for ``none``)."""
    spec = ON_FAULT_COMMANDS[name]
    if spec is None:
        return None
    cmd, p = spec
    return mavlink.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p)


def _named_value_name(name: str) -> bytes:
    raw = name.encode("ascii")
    if len(raw) > _NAMED_VALUE_NAME_MAX:
        raise ValueError(f"NAMED_VALUE names have at most 10 characters, got {name!r}")
    return raw


_NAME_KIND = _named_value_name("aftc_kind")
_NAME_SIZE = _named_value_name("aftc_size")
_NAME_CONF = _named_value_name("aftc_conf")


# --- tlog and logs ----------------------------------------------------------------

class TlogWriter:
    """pymavlink's telemetry log: a big-endian uint64 of wall-clock microseconds before each raw frame."""

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._fh: BinaryIO | None = open(self.path, "ab")
        self._clock = clock
        self.frames = 0

    def write(self, frame: bytes) -> None:
        if self._fh is None:
            return
        self._fh.write(struct.pack(">Q", int(self._clock() * 1e6)) + frame)
        self.frames += 1

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any ``extra={"aftc": {...}}`` fields."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "t": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields_ = getattr(record, "aftc", None)
        if isinstance(fields_, dict):
            doc.update(fields_)
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


_HANDLER_MARK = "_aftc_daemon_handler"


def _configure_logging(settings: CompanionSettings) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, _HANDLER_MARK, False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    setattr(handler, _HANDLER_MARK, True)
    if settings.log_format == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(settings.log_level.upper())


# --- the companion ------------------------------------------------------------------

@dataclass
class CompanionStats:
    """What the daemon did; written under ``stats`` in the summary JSON."""

    datagrams: int = 0
    frames_in: int = 0
    frames_out: int = 0
    bad_frames: int = 0  # bad CRC, length, prefix or a frame cut off
    unknown_frames: int = 0  # ids not in common.xml
    spoofed: int = 0  # sample messages from anyone but the configured autopilot
    handler_errors: int = 0
    sample_messages: dict[str, int] = field(default_factory=dict)  # accepted, by type
    samples: int = 0  # assembled ImuSamples
    invalid_samples: int = 0  # refused by the diagnoser (non-finite, time not increasing)
    incomplete_steps: int = 0  # steps whose four messages never all arrived
    corrections_sent: int = 0  # ODOMETRY quality 100
    corrections_failed: int = 0  # ODOMETRY quality -1
    decisions: int = 0  # classifier decisions run
    decisions_expected: int = 0  # decision points of the schedule over the valid samples
    detections: int = 0
    statustexts: int = 0
    named_values: int = 0
    heartbeats: int = 0
    stream_requests: int = 0
    commands_sent: int = 0
    command_acks: dict[str, int] = field(default_factory=dict)  # "COMMAND:RESULT" -> count
    max_latency_ms: float = 0.0  # datagram received -> correction queued, per sample
    mean_latency_ms: float = 0.0
    samples_over_1ms: int = 0
    link_dropped_in: int = 0
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0

    def to_json(self) -> dict:
        return asdict(self)

    def summary_line(self) -> str:
        cpu = 100 * self.cpu_time_s / self.wall_time_s if self.wall_time_s > 0 else math.nan
        return (
            f"companion: {self.samples} samples in {self.wall_time_s:.3f} s, corrections {self.corrections_sent} "
            f"(failed {self.corrections_failed}), decisions {self.decisions}/{self.decisions_expected} expected, "
            f"detections {self.detections}, spoofed {self.spoofed}, invalid {self.invalid_samples}, bad frames {self.bad_frames}, "
            f"latency max {self.max_latency_ms:.3f} ms mean {self.mean_latency_ms:.3f} ms, cpu {cpu:.0f} %"
        )


class Companion:
    """The companion on one MAVLink link; use ``async with`` and :meth:`run`.

    Parameters
    ----------
    settings : the daemon's settings (the link itself is injected, not opened here).
    link : the link to the autopilot (UDP, serial or in memory).
    models : the diagnoser's forests; default: :func:`load_models` for ``settings.method``.
    clock : monotonic wall clock (s) for heartbeats, stream requests and latencies.
    """

    def __init__(
        self,
        settings: CompanionSettings,
        link: Link,
        *,
        models: DiagnoserModels | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.settings = settings
        self._clock = clock
        dcfg = DiagnoserConfig.for_method(settings.method)
        self.models = load_models(settings.method, settings.models_dir) if models is None else models
        self.diagnoser = Diagnoser(self.models, dcfg)
        _warm_up(self.models, dcfg)
        self.endpoint = MavlinkEndpoint(link, settings.system_id, settings.component_id)
        self._autopilot = (settings.system_id, settings.autopilot_component_id)
        self._assembler = SampleAssembler(*self._autopilot)
        self._restarts_seen = 0
        self._invalid_before_restarts = 0
        self.stats = CompanionStats()
        self.detections: list[Detection] = []
        self._tlog: TlogWriter | None = None
        self._heard = asyncio.Event()  # anyone spoke: a udpin link can now send
        self._autopilot_seen = False
        self._last_stream_wall: dict[int, float] = {}
        self._next_named_us = 0
        self._named_interval_us = round(1e6 / settings.named_value_rate_hz) if settings.named_value_rate_hz > 0 else 0
        self._chunk_id = 0
        self._latency_sum_s = 0.0
        self._fault_command = fault_command(settings.on_fault_command, self._autopilot)
        self._reported: tuple[Detection, FaultKind] | None = None  # the last detection and the class reported for it
        self._ran = False
        self._t0 = self._cpu0 = 0.0

    # --- lifecycle -------------------------------------------------------------------

    async def __aenter__(self) -> Companion:
        if self.settings.tlog is not None:
            self._tlog = TlogWriter(self.settings.tlog)
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the link and the tlog (idempotent)."""
        self.endpoint.close()
        if self._tlog is not None:
            self._tlog.close()

    @property
    def status(self) -> FaultStatus:
        """The diagnoser's current snapshot."""
        return self.diagnoser.status

    async def run(self, stop: asyncio.Event | None = None) -> CompanionStats:
        """Serve until ``stop`` is set, ``duration_s`` has passed or the link closes; returns the stats."""
        if self._ran:
            raise RuntimeError("a Companion runs once")
        self._ran = True
        stop = asyncio.Event() if stop is None else stop
        self._t0, self._cpu0 = self._clock(), time.process_time()
        log.info(
            "companion ready: system %d component %d, autopilot component %d, method %s, link %s",
            self.settings.system_id, self.settings.component_id, self.settings.autopilot_component_id, self.settings.method, self.settings.connection,
            extra={"aftc": {"event": "ready", "connection": self.settings.connection, "method": self.settings.method}},
        )
        try:
            async with asyncio.TaskGroup() as tg:
                receiver = tg.create_task(self._receive())
                tasks = [tg.create_task(self._heartbeats()), tg.create_task(self._stream_requests())]
                waiters = [receiver, tg.create_task(stop.wait())]
                if self.settings.duration_s is not None:
                    waiters.append(tg.create_task(asyncio.sleep(self.settings.duration_s)))
                await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
                for t in (*tasks, *waiters):
                    t.cancel()
        finally:
            self._finish()
        return self.stats

    def _finish(self) -> None:
        s = self.stats
        s.wall_time_s = self._clock() - self._t0
        s.cpu_time_s = time.process_time() - self._cpu0
        es = self.endpoint.stats
        s.frames_in, s.frames_out = es.frames_in, es.frames_out
        s.bad_frames, s.unknown_frames = es.bad_frames, es.unknown_frames
        s.invalid_samples = self._invalid_before_restarts + self.diagnoser.invalid_samples
        s.incomplete_steps = self._assembler.incomplete
        link_stats = getattr(self.endpoint.link, "stats", None)
        s.link_dropped_in = getattr(link_stats, "dropped_in", 0)
        s.mean_latency_ms = 1e3 * self._latency_sum_s / s.samples if s.samples else 0.0
        hop = self.diagnoser.config.hop_samples
        valid = s.samples - s.invalid_samples
        s.decisions_expected = max(0, (valid - WINDOW) // hop + 1) if valid >= WINDOW else 0
        if self._tlog is not None:
            self._tlog.flush()
        if self.settings.summary_json is not None:
            try:
                self.write_summary(self.settings.summary_json)
            except OSError as exc:
                log.error("cannot write the summary %s: %s", self.settings.summary_json, exc)
        log.info(s.summary_line(), extra={"aftc": {"event": "stats", **s.to_json()}})

    def summary(self) -> dict:
        """``{detections: [...], stats: {...}}``, as written to ``summary_json``."""
        return {"detections": [d.to_json() for d in self.detections], "stats": self.stats.to_json()}

    def write_summary(self, path: str | Path) -> None:
        tmp = Path(f"{path}.tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(self.summary(), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)

    # --- sending ------------------------------------------------------------------------

    def _queue(self, msg: mavlink.MAVLink_message) -> None:
        frame = self.endpoint.pack(msg)
        if self._tlog is not None:
            self._tlog.write(frame)
        self.endpoint.queue_raw(frame)

    async def _flush(self) -> None:
        if self.endpoint.pending:
            await self.endpoint.flush()

    def _heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        if self.stats.samples == 0:
            state = mavlink.MAV_STATE_STANDBY
        elif self.diagnoser.status.kind is not FaultKind.NORMAL:
            state = mavlink.MAV_STATE_CRITICAL  # compensating a confirmed fault
        else:
            state = mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, state, 3)

    async def _heartbeats(self) -> None:
        # nothing goes out before somebody spoke: a udpin link has nowhere to send it
        await self._heard.wait()
        period = 1.0 / self.settings.heartbeat_rate_hz
        while True:
            self._queue(self._heartbeat())
            self.stats.heartbeats += 1
            await self._flush()
            await asyncio.sleep(period)

    async def _stream_requests(self) -> None:
        interval_us = float(round(1e6 / self.settings.stream_rate_hz))
        retry = self.settings.stream_retry_s
        await self._heard.wait()
        while True:
            now = self._clock()
            silent = [mid for mid in STREAM_MESSAGE_IDS if now - self._last_stream_wall.get(mid, -math.inf) > 2 * retry]
            if silent:
                # always all four together: one interval change keeps the streams in phase
                for mid in STREAM_MESSAGE_IDS:
                    self._queue(mavlink.MAVLink_command_long_message(*self._autopilot, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), interval_us, 0, 0, 0, 0, 0))
                self.stats.stream_requests += 1
                log.debug("requesting streams at %g Hz (silent: %s)", self.settings.stream_rate_hz, silent)
                await self._flush()
            await asyncio.sleep(retry)

    # --- receiving ----------------------------------------------------------------------

    async def _receive(self) -> None:
        while True:
            try:
                data = await self.endpoint.link.recv()
            except LinkClosed:
                log.warning("link closed")
                return
            t_rx = self._clock()
            self.stats.datagrams += 1
            self._heard.set()
            for m in self.endpoint.parse(data):
                try:
                    answered = self._handle(m, t_rx)
                except Exception:  # malformed content must never end the loop
                    self.stats.handler_errors += 1
                    log.exception("error handling %s", m.get_type())
                    continue
                if answered:  # a datagram may carry several steps: each answer leaves at once
                    await self._flush()
            await self._flush()

    def _handle(self, m: mavlink.MAVLink_message, t_rx: float) -> bool:
        """Handle one message; True when it completed a sample (an answer is queued)."""
        if self._tlog is not None:
            self._tlog.write(bytes(m.get_msgbuf()))
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.settings.system_id, self.settings.component_id):
            return False  # our own frame echoed back
        mid = m.get_msgId()
        if mid in SAMPLE_MESSAGE_IDS:
            if src != self._autopilot:
                self.stats.spoofed += 1
                if self.stats.spoofed == 1 or self.stats.spoofed % 1000 == 0:
                    log.warning("ignoring %s from %d/%d: samples are accepted only from %d/%d (%d so far)", m.get_type(), *src, *self._autopilot, self.stats.spoofed)
                return False
            name = m.get_type()
            self.stats.sample_messages[name] = self.stats.sample_messages.get(name, 0) + 1
            self._last_stream_wall[mid] = t_rx
            sample = self._assembler.add(m)
            if sample is not None:
                self._on_sample(sample, t_rx)
                return True
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if src == self._autopilot and not self._autopilot_seen:
                self._autopilot_seen = True
                log.info("autopilot %d/%d found (type %d, autopilot %d)", *src, m.type, m.autopilot, extra={"aftc": {"event": "autopilot", "type": m.type, "autopilot": m.autopilot}})
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            self._on_ack(m, src)
        return False

    def _on_ack(self, m: mavlink.MAVLink_command_ack_message, src: tuple[int, int]) -> None:
        if (m.target_system, m.target_component) not in ((0, 0), (self.settings.system_id, self.settings.component_id)):
            return
        key = f"{m.command}:{m.result}"
        self.stats.command_acks[key] = self.stats.command_acks.get(key, 0) + 1
        if m.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            log.info("COMMAND_ACK from %d/%d: command %d result %d", *src, m.command, m.result, extra={"aftc": {"event": "ack", "command": m.command, "result": m.result}})

    def _on_sample(self, s: ImuSample, t_rx: float) -> None:
        st = self.stats
        st.samples += 1
        if self._assembler.restarts != self._restarts_seen:
            self._restart_diagnosis(s)
        out = self.diagnoser.update(s)
        if out.status.probabilities is not None:
            st.decisions += 1
        t_us = time_usec_of(s)
        theta = out.theta_aftc_rad
        if self.settings.send_correction:
            if theta is not None and math.isfinite(theta):
                self._queue(correction_message(t_us, theta, s.roll_rad, s.yaw_rad, CORRECTION_QUALITY_TRUSTED))
                st.corrections_sent += 1
            else:  # answered, but not with a pitch we stand behind: the vehicle flies on its own
                self._queue(correction_message(t_us, _finite_or_zero(s.pitch_rad), _finite_or_zero(s.roll_rad), _finite_or_zero(s.yaw_rad), CORRECTION_QUALITY_FAILED))
                st.corrections_failed += 1
        latency = self._clock() - t_rx
        self._latency_sum_s += latency
        st.max_latency_ms = max(st.max_latency_ms, 1e3 * latency)
        if latency > 1e-3:
            st.samples_over_1ms += 1
        if out.detection is not None:
            self._report(out.detection)
        elif self._reported is not None and self._reported[0].kind is not self._reported[1]:
            self._report_revision(*self._reported, s.time_s)
        if self._named_interval_us and t_us >= self._next_named_us:
            self._named_values(t_us, out.status)
            nxt = self._next_named_us + self._named_interval_us
            self._next_named_us = nxt if nxt > t_us else t_us + self._named_interval_us

    def _restart_diagnosis(self, s: ImuSample) -> None:
        """The autopilot restarted (its clock jumped back): start the diagnosis afresh."""
        self._restarts_seen = self._assembler.restarts
        self._invalid_before_restarts += self.diagnoser.invalid_samples
        self.diagnoser.reset()
        self._reported = None
        self._next_named_us = 0
        log.warning("autopilot restarted (sample time went back to %.3f s): diagnosis reset", s.time_s, extra={"aftc": {"event": "autopilot_restart", "t_s": s.time_s}})
        self._statustext(mavlink.MAV_SEVERITY_INFO, "AFTC: autopilot restarted, diagnosis reset")

    def _named_values(self, t_us: int, status: FaultStatus) -> None:
        t_ms = t_us // 1000
        size = math.nan if status.size_est is None else float(status.size_est)
        self._queue(mavlink.MAVLink_named_value_int_message(t_ms, _NAME_KIND, int(status.kind)))
        self._queue(mavlink.MAVLink_named_value_float_message(t_ms, _NAME_SIZE, size))
        self._queue(mavlink.MAVLink_named_value_float_message(t_ms, _NAME_CONF, float(status.confidence)))
        self.stats.named_values += 3

    def _statustext(self, severity: int, text: str) -> None:
        self._chunk_id = self._chunk_id % 0xFFFF + 1
        for msg in statustext_messages(severity, text, self._chunk_id):
            self._queue(msg)
            self.stats.statustexts += 1

    def _report_revision(self, det: Detection, was: FaultKind, t_s: float) -> None:
        """The identification re-read a confirmed step as the other class (a bias and a gain look alike)."""
        self._reported = (det, det.kind)
        text = detection_text(dataclasses.replace(det, t_s=t_s, size_est=det.size_final)).replace("AFTC: ", "AFTC: now ", 1)
        self._statustext(STATUSTEXT_SEVERITY[det.kind], text)
        log.warning("detection revised: %s (was %s)", text, was.label, extra={"aftc": {"event": "revision", "was": was.label, **det.to_json()}})

    def _report(self, det: Detection) -> None:
        self.detections.append(det)
        self.stats.detections += 1
        self._reported = (det, det.kind)
        text = detection_text(det)
        self._statustext(STATUSTEXT_SEVERITY[det.kind], text)
        log.log(
            logging.WARNING if det.kind.is_fault else logging.INFO,
            "detection: %s", text,
            extra={"aftc": {"event": "detection", **det.to_json()}},
        )
        if det.kind.is_fault and self._fault_command is not None:
            self._queue(self._fault_command)
            self.stats.commands_sent += 1
            log.warning("sent %s (command %d) for the confirmed %s", self.settings.on_fault_command, self._fault_command.command, det.kind.label,
                        extra={"aftc": {"event": "command", "command": self._fault_command.command}})


def _warm_up(models: DiagnoserModels, config) -> None:
    """Run a throwaway diagnoser through two decisions: the first call compiles kernels (~0.5 s),
    which must not happen on the first real sample."""
    d = Diagnoser(models, config)
    for k in range(WINDOW + 2 * d.config.hop_samples):
        w = 1e-4 * math.sin(0.1 * k)
        d.update(ImuSample(k * 1e-3, 0.17 + w, 0.0, 0.0, 0.0, 1e-2 * math.cos(0.1 * k), 0.0, 0.0, 0.0, -9.81, 0.17, 0.0))


def _finite_or_zero(x: float) -> float:
    return x if math.isfinite(x) else 0.0


# --- command line --------------------------------------------------------------------

_SETTING_OPTIONS = {name: f"--{name.replace('_', '-')}" for name in CompanionSettings.model_fields}


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config`` and one option per setting to ``parser`` (unset options stay unset)."""
    parser.add_argument("--config", metavar="PATH", default=None, help="TOML file of settings (overridden by AFTC_* environment variables, which command-line options override)")
    for name, info in CompanionSettings.model_fields.items():
        opt = _SETTING_OPTIONS[name]
        help_ = (info.description or "").replace("%", "%%")
        if info.annotation is bool:
            parser.add_argument(opt, dest=name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_)
        else:
            parser.add_argument(opt, dest=name, default=argparse.SUPPRESS, metavar=name.upper(), help=help_)


def run_daemon(args: argparse.Namespace) -> int:
    """Run the daemon from parsed :func:`add_run_arguments` options; returns the exit code."""
    prog = getattr(args, "prog", None) or "aftc run"
    cli = {name: getattr(args, name) for name in CompanionSettings.model_fields if hasattr(args, name)}
    try:
        settings = load_settings(getattr(args, "config", None), cli)
    except SettingsError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    _configure_logging(settings)
    from aftc_companion.core.forest import ModelArtifactError

    try:
        models = load_models(settings.method, settings.models_dir)
    except (ModelArtifactError, OSError) as exc:
        print(f"{prog}: error: models_dir: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return asyncio.run(_serve(settings, models, prog))
    except KeyboardInterrupt:  # a second Ctrl-C
        return 130


async def _serve(settings: CompanionSettings, models: DiagnoserModels, prog: str) -> int:
    try:
        link = await open_link(settings.connection)
    except LinkError as exc:
        print(f"{prog}: error: connection: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    try:
        async with Companion(settings, link, models=models) as companion:
            await companion.run(stop)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
    return EXIT_OK


def build_parser(prog: str = "python -m aftc_companion.apps.daemon") -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description="The AFTC companion daemon (see docs/daemon.md).")
    add_run_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.prog = parser.prog
    return run_daemon(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
