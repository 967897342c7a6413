"""``aftc monitor``: a live ground-station dashboard of the companion's fault reports.

An app on the ground side. It listens as a ground station through MAVSDK 4 (the independent
MAVLink stack: a ctypes binding around libmavsdk, ``docs/monitor.md`` says why and what it
uses) and shows, per vehicle (system id; several at once, as through a MAVProxy or
mavlink-router fan-out), what the daemon reports natively (``docs/mavlink.md``, "Reporting to
the ground"): its HEARTBEAT state, its STATUSTEXT events and its NAMED_VALUE series, beside the
link's state and the age and rate of every stream.

Three parts, each testable alone:

:func:`parse_report`
    The daemon's STATUSTEXT (``aftc_companion.apps.daemon.reports.detection_text`` and the
    companion's other texts) read back into a kind of event and its fields.
:class:`Fleet`
    The state of every vehicle heard, fed one message at a time (``on_message``) and the clock
    (``tick``); both return the :class:`Event` objects that happened (a detection, a re-reading,
    a withdrawal, a recovery, link loss, a companion restart, gaps). No MAVLink stack, no
    terminal, time is an argument.
:func:`render`
    A rich renderable of the fleet and its event log: one panel per vehicle, the measured
    against the corrected pitch as a scrolling plotext plot.

:func:`run_monitor` wires them to MAVSDK's ``mavlink_direct`` plugin and to ``rich.live`` (or,
with ``--json``, prints one JSON object per event on stdout). Heavy imports (mavsdk, rich,
plotext) happen inside it: ``aftc --help`` stays light.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.io.argparsing import bounded

__all__ = [
    "COMPANION_COMPONENT_ID",
    "Event",
    "Fleet",
    "Report",
    "VehicleState",
    "add_monitor_arguments",
    "parse_report",
    "render",
    "run_monitor",
]

EXIT_OK = 0
EXIT_NO_VEHICLE = 1
EXIT_USAGE = 2

#: MAV_COMP_ID_ONBOARD_COMPUTER: the daemon's component (docs/daemon.md).
COMPANION_COMPONENT_ID = 191
#: MAV_COMP_ID_AUTOPILOT1: a system is a vehicle once its autopilot (or its companion) speaks;
#: a ground station's heartbeats (component 190, another system id) make no panel.
AUTOPILOT_COMPONENT_ID = 1
#: A vehicle whose messages stop for this long (s) is reported lost: its GCS link streams
#: ATTITUDE at 50 Hz, so three seconds of silence is no scheduling hiccup.
DEFAULT_LINK_TIMEOUT_S = 3.0
#: The companion is lost after this many of its 1 Hz heartbeats are missed (peers count a link
#: lost after 4-5, ``../shared/docs/mavlink-facts.md``).
COMPANION_MISSED_HEARTBEATS = 5
#: Its heartbeat back in STANDBY (a fresh daemon: no sample yet, or its warm-up) after this long
#: a silence (two heartbeats missed) is a restart even before it counted as lost.
COMPANION_RESTART_SILENCE_S = 2.5
DEFAULT_TIMEOUT_S = 10.0
#: Seconds of vehicle time the pitch plot shows.
PLOT_WINDOW_S = 20.0
#: A detection whose decision lies this far (s of vehicle time) behind the companion's newest
#: named value was said before: heard first as a repeat (the original leaves with the decision,
#: a repeat 3 s of wall time later).
LATE_S = 0.5
#: A stream of at least STREAM_GAP_MIN_HZ silent for STREAM_GAP_S (and STREAM_GAP_PERIODS of its
#: periods) while the vehicle's other streams still flow (heard within STREAM_GAP_OTHERS_S) is
#: a gap: e.g. the companion's corrections stop while the autopilot streams on.
STREAM_GAP_MIN_HZ = 5.0
STREAM_GAP_S = 1.0
STREAM_GAP_PERIODS = 10
STREAM_GAP_OTHERS_S = 0.5
#: Messages of one kind before the dashboard treats them as a stream that can go stale.
STREAM_MIN_COUNT = 5
#: Events the log keeps.
LOG_EVENTS = 500
#: Streams whose content the monitor reads (the others are only counted and timed).
_READ = frozenset({"HEARTBEAT", "STATUSTEXT", "NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"})

SEVERITY_NAMES = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
STATE_NAMES = ("UNINIT", "BOOT", "CALIBRATING", "STANDBY", "ACTIVE", "CRITICAL", "EMERGENCY", "POWEROFF", "FLIGHT_TERMINATION")
_STATE_STANDBY = 3

_URL = re.compile(r"^(udpin|udpout|udp|tcpin|tcpout|tcp|serial)://\S+$")


def _url(text: str) -> str:
    if not _URL.match(text):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: expected a MAVSDK connection URL such as udpin://0.0.0.0:14550, udpout://HOST:PORT, tcpout://HOST:PORT or serial:///dev/ttyUSB0:57600")
    return text


def add_monitor_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc monitor`` options to ``parser`` (cheap: nothing heavy is imported)."""
    parser.add_argument("--connect", type=_url, default="udpin://0.0.0.0:14550", metavar="URL", help="where to listen or connect, as MAVSDK reads it (default udpin://0.0.0.0:14550, QGroundControl's port)")
    parser.add_argument("--json", dest="json_events", action="store_true", help="no dashboard: one JSON object per event on stdout, for scripts")
    parser.add_argument("--timeout", type=bounded(0.1, 3600, "timeout"), default=DEFAULT_TIMEOUT_S, metavar="S", help=f"give up (exit 1) when no vehicle is heard within this long (default {DEFAULT_TIMEOUT_S:g} s)")
    parser.add_argument("--link-timeout", type=bounded(0.1, 600, "link-timeout"), default=DEFAULT_LINK_TIMEOUT_S, metavar="S", help=f"a vehicle silent this long is reported lost (default {DEFAULT_LINK_TIMEOUT_S:g} s)")
    parser.add_argument("--duration", type=bounded(0.1, 1e7, "duration"), default=None, metavar="S", help="stop after this long (default: until Ctrl-C or SIGTERM)")
    parser.add_argument("--companion-component", type=bounded(1, 255, "companion-component", int), default=COMPANION_COMPONENT_ID, metavar="ID", help=f"the companion's component id (default {COMPANION_COMPONENT_ID})")


# --- the daemon's texts --------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Report:
    """One STATUSTEXT of the companion, read back: ``event`` and what it says."""

    event: str
    kind: FaultKind | None = None
    size: float | None = None
    unit: str | None = None  # "deg", "gain" or None
    t_s: float | None = None  # the vehicle time the text names (a decision's)
    detail: str | None = None
    sensor: str | None = None  # an IMU channel's detection: its channel (gyro_x .. accel_z) ...
    imu: int | None = None  # ... and its IMU (None: the IMU vote could not tell)


_FAULT_LABELS = "|".join(k.label for k in FaultKind if k.is_fault)
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PATTERNS: tuple[tuple[re.Pattern, Callable[[re.Match], Report]], ...] = (
    (re.compile(rf"^AFTC: imu(\d|\?) (gyro_[xyz]|accel_[xyz]) ({_FAULT_LABELS})(?: (x)?({_NUM})(?: (deg/s|m/s\^2)(/s)?)?)? @({_NUM})s$"),
     lambda m: Report("detection", FaultKind.from_label(m[3]), None if m[5] is None else float(m[5]),
                      None if m[5] is None else ("gain" if m[4] else (m[6] or "") + (m[7] or "")), float(m[8]), sensor=m[2], imu=None if m[1] == "?" else int(m[1]))),
    (re.compile(rf"^AFTC: (now )?({_FAULT_LABELS})(?: (x)?({_NUM})(?: deg)?)? @({_NUM})s$"),
     lambda m: Report("reread" if m[1] else "detection", FaultKind.from_label(m[2]), None if m[4] is None else float(m[4]),
                      None if m[4] is None else ("gain" if m[3] else "deg"), float(m[5]))),
    (re.compile(rf"^AFTC: imu(\d|\?) (gyro_[xyz]|accel_[xyz]) back to normal @({_NUM})s$"),
     lambda m: Report("recovery", FaultKind.NORMAL, t_s=float(m[3]), sensor=m[2], imu=None if m[1] == "?" else int(m[1]))),
    (re.compile(r"^AFTC: imu(\d) disabled \((CAL_\w+_PRIO) 0\)$"), lambda m: Report("failover", detail=m[2], imu=int(m[1]))),
    (re.compile(r"^AFTC: imu(\d) not disabled \((.*)\)$"), lambda m: Report("failover_failed", detail=m[2], imu=int(m[1]))),
    (re.compile(rf"^AFTC: ({_FAULT_LABELS}) withdrawn, was noise @({_NUM})s$"), lambda m: Report("withdrawal", FaultKind.from_label(m[1]), t_s=float(m[2]))),
    (re.compile(rf"^AFTC: back to normal @({_NUM})s$"), lambda m: Report("recovery", FaultKind.NORMAL, t_s=float(m[1]))),
    (re.compile(rf"^AFTC: unknown anomaly, not a sensor fault @({_NUM})s$"), lambda m: Report("anomaly", FaultKind.UNKNOWN, t_s=float(m[1]))),
    (re.compile(rf"^AFTC: restored ({_FAULT_LABELS}) ({_NUM})( deg)?$"),
     lambda m: Report("restored", FaultKind.from_label(m[1]), float(m[2]), "deg" if m[3] else "gain")),
    (re.compile(r"^AFTC: (\d+) samples lost, deciding paused$"), lambda m: Report("gap", size=float(m[1]), unit="samples")),
    (re.compile(r"^AFTC: gap in the samples, diagnosis reset$"), lambda m: Report("gap", detail="diagnosis reset")),
    (re.compile(r"^AFTC: (\d+) datagrams dropped, behind$"), lambda m: Report("drops", size=float(m[1]), unit="datagrams")),
    (re.compile(r"^AFTC: autopilot restarted, diagnosis reset$"), lambda m: Report("autopilot_restart")),
    (re.compile(r"^AFTC: numerical failure, diagnosis restarted$"), lambda m: Report("numerical_failure")),
    (re.compile(r"^AFTC: (\S+) diagnosis(?: at (\d+) Hz| \((.*)\))?$"), lambda m: Report("diagnosis", detail=m[1] + (f" at {m[2]} Hz" if m[2] else (f" ({m[3]})" if m[3] else "")))),
)


def parse_report(text: str) -> Report | None:
    """The companion's STATUSTEXT ``text`` as a :class:`Report`; None for a text that is not
    one of the daemon's (``docs/mavlink.md`` lists them)."""
    for pattern, make in _PATTERNS:
        m = pattern.match(text)
        if m:
            return make(m)
    return None


# --- events ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Event:
    """Something that happened on a vehicle's link, stamped with the wall clock (``time``,
    s since the epoch) of its arrival."""

    time: float
    system: int
    event: str
    fields: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` line: ``{time, system, event, ...fields}`` (NaN as null)."""
        out: dict[str, Any] = {"time": round(self.time, 3), "system": self.system, "event": self.event}
        for k, v in self.fields.items():
            out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
        return out

    def describe(self) -> str:
        """One line for the dashboard's log."""
        f = self.fields
        text = f.get("text")
        if self.event in ("detection", "reread", "withdrawal", "recovery", "anomaly", "restored", "gap", "drops", "failover", "failover_failed",
                          "autopilot_restart", "numerical_failure", "diagnosis", "statustext"):
            sev = f.get("severity")
            who = "" if f.get("component") in (None, COMPANION_COMPONENT_ID) or self.event != "statustext" else f"comp {f['component']}: "
            return f"{who}{text}" + (f" [{sev}]" if sev else "") + (" (repeat: heard late)" if f.get("late") else "")
        if self.event == "vehicle":
            return f"vehicle {self.system} heard"
        template = _EVENT_TEXTS.get(self.event)
        return self.event if template is None else template.format(**f)


#: The dashboard's line of each link and companion event, from the event's fields.
_EVENT_TEXTS = {
    "link_lost": "link lost: nothing for {silent_s:.1f} s",
    "link_back": "link back after {silent_s:.1f} s",
    "stream_gap": "{component}:{message} ({rate_hz:g} Hz) silent for {silent_s:.1f} s",
    "stream_back": "{component}:{message} again",
    "companion": "companion heard (component {component}), {state}",
    "companion_state": "companion {was} -> {state}",
    "companion_lost": "companion lost: no HEARTBEAT for {silent_s:.1f} s",
    "companion_back": "companion back after {silent_s:.1f} s, {state}",
    "companion_restart": "companion restarted ({silent_s:.1f} s silent, back in {state})",
}


def _severity_name(sev: Any) -> str | None:
    return SEVERITY_NAMES[sev] if isinstance(sev, int) and 0 <= sev < len(SEVERITY_NAMES) else None


def _state_name(state: Any) -> str:
    return STATE_NAMES[state] if isinstance(state, int) and 0 <= state < len(STATE_NAMES) else f"state {state}"


@dataclasses.dataclass
class _Stream:
    count: int = 0
    last: float = -math.inf
    rate_hz: float | None = None
    window_count: int = 0
    window_t0: float = math.nan
    in_gap: bool = False
    flowing_hz: float | None = None  # the rate of the last window that had messages


class VehicleState:
    """What is known of one vehicle (system id): its streams, its companion, the fault it
    compensates and the pitch series. Fed by :class:`Fleet`."""

    def __init__(self, system: int, t: float, companion_component: int) -> None:
        self.system = system
        self.companion_component = companion_component
        self.first_heard = t
        self.last_heard = t
        self.link_up = True
        self.streams: dict[tuple[int, str], _Stream] = {}
        self.autopilot: dict[str, Any] | None = None  # its last HEARTBEAT
        self.companion_state: int | None = None
        self.companion_heard = -math.inf
        self.companion_up = False
        self.companion_lost_at: float | None = None
        self.kind: FaultKind | None = None  # aftc_kind: the fault compensated
        self.size: float | None = None
        self.imu_mask: int | None = None  # aftc_imu: the IMU channels with a confirmed fault (None: no IMU vote heard)
        self.confidence: float | None = None
        self.last_report: Event | None = None  # the last detection-like event
        self.mode: str | None = None  # the diagnosis' mode, from its text
        self.pitch: collections.deque[tuple[float, float, float]] = collections.deque()  # (t_s, measured, corrected) deg
        self.vehicle_time_s = -math.inf  # the newest sample time of the companion's named values
        self.marks: collections.deque[tuple[float, str]] = collections.deque(maxlen=32)  # (t_s, event) on the vehicle clock
        self._pending_pitch: dict[int, dict[str, float]] = {}
        self._texts: dict[tuple[int, int], list[str]] = {}  # chunked STATUSTEXT being assembled
        self._seen_detections: set[tuple] = set()  # (re-read, class, decision time, IMU channel, IMU) said

    # the stream table ---------------------------------------------------------------------
    def _count(self, t: float, component: int, name: str) -> _Stream:
        s = self.streams.get((component, name))
        if s is None:
            s = self.streams[(component, name)] = _Stream(window_t0=t)
        s.count += 1
        s.window_count += 1
        s.last = t
        return s

    def _update_rates(self, t: float) -> None:
        for s in self.streams.values():
            span = t - s.window_t0
            if span >= 1.0:
                s.rate_hz, s.window_count, s.window_t0 = s.window_count / span, 0, t
                if s.rate_hz > 0:
                    s.flowing_hz = s.rate_hz

    def stream_rows(self, t: float) -> list[tuple[int, str, float | None, float, bool]]:
        """(component, message, rate in Hz or None, age in s, stale) of every stream, rates over
        the last second or more. Stale: a stream (at least STREAM_MIN_COUNT messages) silent for
        more than three of its periods and two seconds; a one-off reply never is."""
        self._update_rates(t)
        rows = []
        for (comp, name), s in sorted(self.streams.items()):
            age = t - s.last
            stale = s.count >= STREAM_MIN_COUNT and s.flowing_hz is not None and age > max(2.0, 3.0 / s.flowing_hz)
            rows.append((comp, name, s.rate_hz, age, stale))
        return rows

    # the named values -------------------------------------------------------------------------
    def _named(self, name: str, t_ms: int, value: Any) -> None:
        v = math.nan if value is None else float(value)
        t_s = t_ms / 1000.0
        if t_s < self.vehicle_time_s - 1.0:  # the vehicle's clock started again
            self.pitch.clear()
            self.marks.clear()
            self.vehicle_time_s = t_s
        self.vehicle_time_s = max(self.vehicle_time_s, t_s)
        if name == "aftc_kind":
            try:
                self.kind = FaultKind(int(v))
            except ValueError:
                self.kind = None
        elif name == "aftc_size":
            self.size = v if math.isfinite(v) else None
        elif name == "aftc_imu":
            self.imu_mask = int(v) if math.isfinite(v) else None
        elif name == "aftc_conf":
            self.confidence = v if math.isfinite(v) else None
        elif name in ("aftc_meas", "aftc_corr"):
            pend = self._pending_pitch.setdefault(t_ms, {})
            pend[name] = v
            if len(pend) == 2:
                del self._pending_pitch[t_ms]
                self.pitch.append((t_s, pend["aftc_meas"], pend["aftc_corr"]))
                while self.pitch and self.pitch[0][0] < t_s - PLOT_WINDOW_S:
                    self.pitch.popleft()
            if len(self._pending_pitch) > 8:  # a half that never got its other half
                self._pending_pitch.pop(min(self._pending_pitch))


class Fleet:
    """Every vehicle heard, by system id. :meth:`on_message` and :meth:`tick` return the
    events that happened; ``events`` keeps the last :data:`LOG_EVENTS` of them."""

    def __init__(self, *, link_timeout_s: float = DEFAULT_LINK_TIMEOUT_S, companion_component: int = COMPANION_COMPONENT_ID) -> None:
        self.link_timeout_s = link_timeout_s
        self.companion_component = companion_component
        self.vehicles: dict[int, VehicleState] = {}
        self.events: collections.deque[Event] = collections.deque(maxlen=LOG_EVENTS)
        self.lock = threading.Lock()  # MAVSDK calls back on its own thread; the dashboard reads on the loop
        self.unreadable = 0  # messages whose content could not be read (malformed JSON or fields)

    def _emit(self, out: list[Event], t: float, system: int, event: str, **fields: Any) -> Event:
        e = Event(t, system, event, fields)
        out.append(e)
        self.events.append(e)
        return e

    def on_message(self, t: float, system: int, component: int, name: str, fields_json: str | dict | None) -> list[Event]:
        """One message from (``system``, ``component``) at wall time ``t``; ``fields_json`` is
        read only for the streams the monitor uses (a JSON text as MAVSDK gives it, or a dict)."""
        out: list[Event] = []
        v = self.vehicles.get(system)
        if v is None:
            if component not in (AUTOPILOT_COMPONENT_ID, self.companion_component):
                return out  # a ground station (another system id) or a component of a vehicle not heard yet
            v = self.vehicles[system] = VehicleState(system, t, self.companion_component)
            self._emit(out, t, system, "vehicle")
        elif not v.link_up:
            v.link_up = True
            self._emit(out, t, system, "link_back", silent_s=round(t - v.last_heard, 3))
        v.last_heard = t
        stream = v._count(t, component, name)
        if stream.in_gap:
            stream.in_gap = False
            self._emit(out, t, system, "stream_back", component=component, message=name)
        if name not in _READ or fields_json is None:
            return out
        f = json.loads(fields_json) if isinstance(fields_json, str) else fields_json
        if name == "HEARTBEAT":
            if component == self.companion_component:
                self._companion_heartbeat(out, v, t, f.get("system_status"))
            elif component == AUTOPILOT_COMPONENT_ID:
                v.autopilot = f
        elif name == "STATUSTEXT":
            self._statustext(out, v, t, component, f)
        elif component == self.companion_component and name in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"):
            v._named(str(f.get("name", "")), int(f.get("time_boot_ms", 0)), f.get("value"))
        return out

    def tick(self, t: float) -> list[Event]:
        """Link and companion losses by wall time ``t``."""
        out: list[Event] = []
        for v in self.vehicles.values():
            v._update_rates(t)
            if t - v.last_heard < STREAM_GAP_OTHERS_S:  # the link flows: a stream that stalls is a gap
                for (comp, name), s in v.streams.items():
                    hz = s.flowing_hz
                    if not s.in_gap and hz is not None and hz >= STREAM_GAP_MIN_HZ and t - s.last > max(STREAM_GAP_S, STREAM_GAP_PERIODS / hz):
                        s.in_gap = True
                        self._emit(out, t, v.system, "stream_gap", component=comp, message=name, silent_s=round(t - s.last, 3), rate_hz=round(hz, 1))
            if v.link_up and t - v.last_heard > self.link_timeout_s:
                v.link_up = False
                self._emit(out, t, v.system, "link_lost", silent_s=round(t - v.last_heard, 3))
            if v.companion_up and v.link_up and t - v.companion_heard > COMPANION_MISSED_HEARTBEATS:
                v.companion_up = False
                v.companion_lost_at = v.companion_heard
                self._emit(out, t, v.system, "companion_lost", silent_s=round(t - v.companion_heard, 3))
        return out

    def _companion_heartbeat(self, out: list[Event], v: VehicleState, t: float, state: Any) -> None:
        name = _state_name(state)
        if v.companion_heard == -math.inf:
            self._emit(out, t, v.system, "companion", component=v.companion_component, state=name)
        elif not v.companion_up:
            silent = t - (v.companion_lost_at if v.companion_lost_at is not None else v.companion_heard)
            # a daemon that started again says STANDBY (no sample yet, or its warm-up)
            self._emit(out, t, v.system, "companion_restart" if state == _STATE_STANDBY else "companion_back", silent_s=round(silent, 3), state=name)
            # a compensation it restores now is news again (a restore's text has no decision time)
            v._seen_detections = {k for k in v._seen_detections if k[2] != -1.0}
        elif state == _STATE_STANDBY and v.companion_state != _STATE_STANDBY and t - v.companion_heard > COMPANION_RESTART_SILENCE_S:
            # back in STANDBY after missed heartbeats, before it counted as lost: a quick restart
            self._emit(out, t, v.system, "companion_restart", silent_s=round(t - v.companion_heard, 3), state=name)
            v._seen_detections = {k for k in v._seen_detections if k[2] != -1.0}
        elif state != v.companion_state:
            self._emit(out, t, v.system, "companion_state", was=_state_name(v.companion_state), state=name)
        v.companion_up, v.companion_heard, v.companion_state = True, t, state

    def _statustext(self, out: list[Event], v: VehicleState, t: float, component: int, f: dict) -> None:
        chunk = str(f.get("text") or "")
        mid, seq = int(f.get("id") or 0), int(f.get("chunk_seq") or 0)
        if mid:  # MAVLink 2 chunks: collect until one shorter than 50 characters
            parts = v._texts.setdefault((component, mid), [])
            if seq == 0:
                parts.clear()
            parts.append(chunk)
            if len(chunk) >= 50:
                return
            text = "".join(v._texts.pop((component, mid)))
        else:
            text = chunk
        severity = _severity_name(f.get("severity"))
        report = parse_report(text) if component == v.companion_component else None
        if report is None:
            self._emit(out, t, v.system, "statustext", component=component, severity=severity, text=text)
            return
        fields: dict[str, Any] = {"component": component, "severity": severity, "text": text}
        if report.kind is not None:
            fields["kind"] = report.kind.label
        if report.size is not None:
            fields["size"] = report.size
            fields["unit"] = report.unit
        if report.t_s is not None:
            fields["t_s"] = report.t_s
        if report.detail is not None:
            fields["detail"] = report.detail
        if report.sensor is not None:
            fields["sensor"] = report.sensor
            fields["imu"] = report.imu
        elif report.imu is not None:  # the IMU failover's
            fields["imu"] = report.imu
        event = report.event
        if event in ("detection", "reread", "restored"):
            key = (event == "reread", report.kind.label, report.t_s if report.t_s is not None else -1.0, report.sensor, report.imu)
            if key in v._seen_detections:  # the standing fault said again: no new event
                return
            v._seen_detections.add(key)
            if event == "detection" and report.t_s is not None and v.vehicle_time_s - report.t_s > LATE_S:
                fields["late"] = True  # heard first as a repeat: the monitor started (or lost frames) after it
        if event == "diagnosis":
            v.mode = report.detail
        e = self._emit(out, t, v.system, event, **fields)
        if event in ("detection", "reread", "withdrawal", "recovery", "anomaly", "restored"):
            v.last_report = e
            if report.t_s is not None:
                v.marks.append((report.t_s, event))


# --- the dashboard ------------------------------------------------------------------------

_STATE_STYLE = {"ACTIVE": "bold green", "CRITICAL": "bold white on red", "STANDBY": "yellow"}
_EVENT_STYLE = {
    "detection": "bold red", "reread": "bold red", "restored": "bold red", "withdrawal": "yellow", "recovery": "green",
    "anomaly": "yellow", "link_lost": "bold red", "link_back": "green", "companion_lost": "bold red", "companion_restart": "yellow",
    "companion_back": "green", "gap": "yellow", "stream_gap": "yellow", "stream_back": "green", "drops": "yellow", "autopilot_restart": "yellow", "numerical_failure": "red",
}


#: MAV_AUTOPILOT and MAV_TYPE values a panel names (others are shown as numbers).
_AUTOPILOTS = {3: "ArduPilot", 12: "PX4"}
_TYPES = {1: "fixed wing", 2: "quadrotor", 13: "hexarotor", 14: "octorotor"}


def _vehicle_kind(heartbeat: dict) -> str:
    """E.g. ``PX4 quadrotor`` from the autopilot's HEARTBEAT."""
    ap, kind = heartbeat.get("autopilot"), heartbeat.get("type")
    return f"{_AUTOPILOTS.get(ap, f'autopilot {ap}')} {_TYPES.get(kind, f'type {kind}')}"


def _fault_line(v: VehicleState) -> str:
    imus = ""
    if v.imu_mask:  # the IMU vote's channels at fault (aftc_imu)
        from aftc_companion.apps.daemon.reports import imu_fault_names

        imus = "; IMU: " + ", ".join(imu_fault_names(v.imu_mask))
    if v.kind is None:
        return "no report yet" + imus
    if not v.kind.is_fault:
        return ("none (normal)" if v.kind is FaultKind.NORMAL else v.kind.label) + imus
    size = "" if v.size is None else (f" x{v.size:.3f}" if v.kind is FaultKind.SLOW_VARYING else f" {v.size:.2f} deg")
    conf = "" if v.confidence is None else f" (p {v.confidence:.2f} at confirmation)"
    return f"{v.kind.label}{size}{conf}{imus}"


def _plot(v: VehicleState, width: int, height: int):
    """The measured and corrected pitch (deg) over vehicle time, decisions marked; a
    plotext chart as rich Text."""
    import plotext as plt
    from rich.text import Text

    plt.clear_figure()
    plt.plot_size(max(width, 30), max(height, 6))
    plt.theme("clear")
    if v.pitch:
        ts = [p[0] for p in v.pitch]
        plt.plot(ts, [p[1] for p in v.pitch], label="measured", color="red")
        corr = [(t, c) for t, _, c in v.pitch if math.isfinite(c)]
        if corr:
            plt.plot([c[0] for c in corr], [c[1] for c in corr], label="corrected", color="green")
        for t_s, _ in v.marks:
            if ts[0] <= t_s <= ts[-1]:
                plt.vline(t_s, color="yellow")
        plt.xlabel("vehicle time (s); │ marks a decision")
    else:
        plt.title("pitch (deg): waiting for aftc_meas / aftc_corr")
    plt.ylabel("pitch (deg)")
    return Text.from_ansi(plt.build())


def _vehicle_panel(v: VehicleState, t: float, width: int, height: int):
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    info = Table.grid(padding=(0, 1))
    info.add_column(style="bold", no_wrap=True)
    info.add_column()
    age = t - v.last_heard
    info.add_row("link", Text(f"up, last message {age:.1f} s ago", style="green") if v.link_up else Text(f"LOST, silent {age:.1f} s", style="bold red"))
    if v.companion_heard == -math.inf:
        comp = Text("not heard", style="yellow")
    else:
        state = _state_name(v.companion_state)
        comp = Text(state, style=_STATE_STYLE.get(state, "")) + Text(f"  heartbeat {t - v.companion_heard:.1f} s ago" + ("" if v.companion_up else ", LOST"))
    info.add_row("companion", comp)
    if v.mode:
        info.add_row("diagnosis", v.mode)
    info.add_row("fault", Text(_fault_line(v), style="bold red" if v.kind is not None and v.kind.is_fault else ""))
    if v.last_report is not None:
        r = v.last_report
        info.add_row("last", f"{time.strftime('%H:%M:%S', time.localtime(r.time))} {r.fields.get('text', r.event)}")
    if v.pitch:
        _, meas, corr = v.pitch[-1]
        info.add_row("pitch", f"measured {meas:.2f} deg, corrected " + (f"{corr:.2f} deg" if math.isfinite(corr) else "none"))
    streams = Text()
    for comp_id, name, rate, s_age, stale in v.stream_rows(t):
        if streams:
            streams.append("  ")
        streams.append(f"{comp_id}:{name} ", style="bold" if comp_id == v.companion_component else "")
        streams.append(f"{rate:.0f} Hz " if rate else "")
        streams.append(f"{s_age:.1f} s", style="bold red" if stale else "dim")
    info.add_row("streams", streams)
    info_width = min(70, max(40, width // 2))
    grid = Table.grid(padding=(0, 1))
    grid.add_column(width=info_width)
    grid.add_column()
    grid.add_row(info, _plot(v, width - info_width - 5, height - 2))
    ap = v.autopilot
    what = "" if ap is None else f" ({_vehicle_kind(ap)})"
    return Panel(grid, title=f"[bold]vehicle {v.system}[/]{what}", title_align="left", height=height, border_style="green" if v.link_up else "red")


def render(fleet: Fleet, t: float, width: int, height: int):
    """The dashboard at wall time ``t`` for a ``width`` x ``height`` terminal: a panel per
    vehicle, then the event log (newest last)."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.text import Text

    with fleet.lock:
        vehicles = [fleet.vehicles[k] for k in sorted(fleet.vehicles)]
        log_lines = max(4, height // 4)
        per = max(9, (height - log_lines - 2) // max(1, len(vehicles)))
        panels = [_vehicle_panel(v, t, width, per) for v in vehicles]
        events = list(fleet.events)[-log_lines:]
    log = Text()
    for e in events:
        if log:
            log.append("\n")
        stamp = time.strftime("%H:%M:%S", time.localtime(e.time)) + f".{int(e.time * 1000) % 1000:03d}"
        log.append(f"{stamp} v{e.system} ", style="dim")
        log.append(f"{e.event:<17}", style=_EVENT_STYLE.get(e.event, "bold"))
        log.append(e.describe())
    if not vehicles:
        panels = [Text("waiting for a vehicle ...")]
    title = "events" + (f" ({fleet.unreadable} messages not understood)" if fleet.unreadable else "")
    return Group(*panels, Panel(log, title=title, title_align="left", height=log_lines + 2))


# --- MAVSDK and the terminal ------------------------------------------------------------------

def run_monitor(args: argparse.Namespace) -> int:
    """Run ``aftc monitor`` from parsed :func:`add_monitor_arguments` options; the exit code."""
    import asyncio

    prog = getattr(args, "prog", None) or "aftc monitor"
    try:
        return asyncio.run(_monitor(args, prog))
    except KeyboardInterrupt:
        return EXIT_OK


async def _monitor(args: argparse.Namespace, prog: str) -> int:
    import asyncio
    import contextlib
    import signal

    try:
        from mavsdk import logging as mavsdk_logging
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.exceptions import MavsdkConnectionError
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
    except ImportError as exc:
        print(f"{prog}: error: {exc.name or exc} is missing: install the monitor extra (pip install 'aftc-companion[monitor]')", file=sys.stderr)
        return EXIT_NO_VEHICLE
    # MAVSDK logs to stdout, which is the dashboard's (or the JSON lines'): keep it quiet
    mavsdk_logging.log_subscribe(lambda level, message, file, line: True)

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    fleet = Fleet(link_timeout_s=args.link_timeout, companion_component=args.companion_component)
    events: asyncio.Queue[list[Event]] = asyncio.Queue()
    plugins: dict[int, Any] = {}

    def deliver(evs: list[Event]) -> None:
        if evs:
            loop.call_soon_threadsafe(events.put_nowait, evs)

    def on_message(m, _user_data=None) -> None:  # MAVSDK's thread: cheap, no event loop hop per message
        name = m.message_name
        try:
            with fleet.lock:
                evs = fleet.on_message(time.time(), m.system_id, m.component_id, name, m.fields_json if name in _READ else None)
        except (ValueError, TypeError, KeyError, AttributeError):  # content we cannot read: counted, never printed over the screen
            fleet.unreadable += 1
            return
        deliver(evs)

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    sdk = Mavsdk(cfg)
    try:
        try:
            await sdk.add_any_connection(args.connect)
        except MavsdkConnectionError as exc:
            print(f"{prog}: error: cannot open {args.connect}: {exc}", file=sys.stderr)
            return EXIT_NO_VEHICLE

        async def discover() -> None:
            async for _ in sdk.on_new_system():
                for system in await sdk.get_systems():
                    sid = await system.get_system_id()
                    if sid not in plugins:
                        plugin = MavlinkDirect(system._system)  # the raw plugin: its callback runs on MAVSDK's thread
                        plugin.subscribe_message("", on_message)
                        plugins[sid] = plugin

        finder = asyncio.ensure_future(discover())
        try:
            first = await _wait_first(events, stop, args.timeout)
            if first is None:
                if stop.is_set():
                    return EXIT_OK
                print(f"{prog}: error: no vehicle heard on {args.connect} within {args.timeout:g} s", file=sys.stderr)
                return EXIT_NO_VEHICLE
            deadline = None if args.duration is None else loop.time() + args.duration
            if args.json_events:
                await _print_json(fleet, events, first, stop, deadline)
            else:
                await _dashboard(fleet, events, first, stop, deadline)
        finally:
            finder.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await finder
    finally:
        for plugin in plugins.values():
            plugin.destroy()
        sdk.destroy()
        mavsdk_logging.log_unsubscribe()
    return EXIT_OK


async def _wait_first(events, stop, timeout_s: float) -> list[Event] | None:
    import asyncio

    getter = asyncio.ensure_future(events.get())
    stopper = asyncio.ensure_future(stop.wait())
    done, _ = await asyncio.wait((getter, stopper), timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    stopper.cancel()
    if getter in done:
        return getter.result()
    getter.cancel()
    return None


async def _next_events(events, stop, wait_s: float) -> list[Event] | None:
    """The next batch of events, or None after ``wait_s`` (or once stopped)."""
    import asyncio

    if stop.is_set():
        return None
    try:
        return await asyncio.wait_for(events.get(), wait_s)
    except TimeoutError:
        return None


def _ticked(fleet: Fleet) -> list[Event]:
    with fleet.lock:
        return fleet.tick(time.time())


async def _print_json(fleet: Fleet, events, first: list[Event], stop, deadline: float | None) -> None:
    import asyncio

    loop = asyncio.get_running_loop()

    def emit(evs: Iterable[Event]) -> None:
        for e in evs:
            sys.stdout.write(json.dumps(e.to_json()) + "\n")
        sys.stdout.flush()

    emit(first)
    while not stop.is_set() and (deadline is None or loop.time() < deadline):
        batch = await _next_events(events, stop, 0.25)
        emit(batch or ())
        emit(_ticked(fleet))


async def _dashboard(fleet: Fleet, events, first: list[Event], stop, deadline: float | None) -> None:
    """rich.live on the alternate screen: redrawn at once on an event, else four times a second."""
    import asyncio

    from rich.console import Console
    from rich.live import Live

    loop = asyncio.get_running_loop()
    console = Console()

    def frame():
        w, h = console.size
        return render(fleet, time.time(), w, h)

    with Live(frame(), console=console, screen=True, auto_refresh=False, redirect_stdout=False, redirect_stderr=False) as live:
        while not stop.is_set() and (deadline is None or loop.time() < deadline):
            await _next_events(events, stop, 0.25)
            _ticked(fleet)
            live.update(frame(), refresh=True)
