"""``aftc replay LOG``: a real flight log through the daemon's assembler and diagnoser, at its timing.

The log (PX4 ULog or MAVLink ``.tlog``, :mod:`aftc_companion.io.flightlog`) becomes the
messages a PX4 streams to its companion, in the order and with the time stamps it would
have sent them; they go through the same :class:`~aftc_companion.io.mavlink_codec.SampleAssembler`,
:class:`~aftc_companion.io.mavlink_codec.FlightPhase` and
:class:`~aftc_companion.core.diagnosis.Diagnoser` as in ``aftc run``. ``--inject`` adds one of
our fault kinds at the log's own rate (``[SENSOR=]KIND:SIZE@T``, T on the log's clock: seconds
from its start): to the logged attitude's pitch, roll or yaw, or to the logged IMU
(``gyro_y=hard_over:3@12``), whose attitude is then re-estimated from the faulted IMU by the
px4 profile's estimator (:mod:`aftc_companion.io.reestimation`; ``--reestimate`` re-estimates
with no IMU fault too, and prints the re-estimated attitude against the logged one). It prints a timeline (flight phase, the diagnosis mode, every
detection and revision) and, with ``--json``, the document::

    {log, format, attitude_rate_hz, imu_rate_hz, setpoint_rate_hz, control_rate_hz,
     duration_s, software, hardware, reestimated, from_s, to_s, method, mode,
     injected: [{kind, size, t_s, sensor, imu}], reestimation: null | {t_from_s, samples,
     compared, deviation_deg: {roll, pitch, yaw: {rms, p99, max}}, logged_wander_deg, logged_bias},
     samples, invalid_samples, refused, numerical_failures, hole_steps, diagnosing_s,
     phases: [{t_s, armed, airborne}], detections: [{t_s, kind, size_est, size_final,
     kind_at_decision, onset_t_s, withdrawn, sensor, imu}], revisions: [{t_s, kind, size_final, reason, was}],
     unreported: [{t_s, kind, size_est, onset_t_s, deviation, deviation_se, sensor, imu}]}

Every ``t_s`` is in seconds on the log's clock, the clock of ``--inject``. A log whose
attitude comes slower than the method can serve is refused with one line naming both rates.
Exit codes: 0 after the replay, 2 for a bad argument or a log that cannot be replayed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from typing import TYPE_CHECKING

from aftc_companion.core.faults import FaultSpec, parse_fault, sensor_words
from aftc_companion.core.method import Method
from aftc_companion.io.argparsing import EXIT_USAGE, arg_type, bounded

if TYPE_CHECKING:  # the parser is built without the diagnoser (aftc --help stays light)
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.io.flightlog import FlightLog

__all__ = ["add_replay_arguments", "run_replay", "replay", "replay_again", "apply_faults"]

EXIT_OK = 0


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="PX4 ULog (.ulg) or MAVLink telemetry log (.tlog)")
    parser.add_argument("--json", metavar="PATH", help="write the replay document (- for stdout)")
    parser.add_argument("--inject", action="append", default=[], type=arg_type(parse_fault, "inject"), metavar="[SENSOR=]KIND:SIZE@T", help="add a fault from T (s on the log's clock): of the logged attitude's pitch (default), roll or yaw, or of the logged IMU (gyro_x ... accel_z, imu0 only), which re-estimates the attitude; repeatable")
    parser.add_argument("--reestimate", action="store_true", help="re-estimate the attitude from the logged IMU (PX4's attitude_estimator_q, at the IMU's rate) even with no IMU fault injected, and print it against the logged one")
    parser.add_argument("--from", dest="t_from", type=bounded(0.0, 1e7, "from"), default=0.0, metavar="S", help="start at S seconds of the log's clock (default 0)")
    parser.add_argument("--to", dest="t_to", type=bounded(0.0, 1e7, "to"), default=math.inf, metavar="S", help="stop at S seconds of the log's clock (default: the end)")
    parser.add_argument("--method", choices=[m.value for m in Method], default="ours", help="diagnosis method (default ours); the paper's needs the applied control at 1 kHz")
    parser.add_argument("--quiet", action="store_true", help="print no timeline")




def _say_event(say, e, revisions: list[dict]) -> None:
    """One diagnosis event on the timeline (a revision also into ``revisions``)."""
    from aftc_companion.core.diagnosis import Detection, Observation, Revision

    sensor = getattr(e, "sensor", "pitch")  # a Revision is the pitch's
    who = "" if sensor == "pitch" else sensor_words(sensor, e.imu) + " "
    if isinstance(e, Detection):
        size = "" if e.size_est is None else f" size {e.size_est:.4g}"
        say(f"{e.t_s:9.3f}  detected {who}{e.kind.label}{size}" + (f" (onset {e.onset_t_s:.3f})" if e.onset_t_s is not None else ""))
    elif isinstance(e, Observation):
        say(f"{e.t_s:9.3f}  below the reportable size: {who}{e.kind.label} {e.size_est:.4g}, not reported")
    elif isinstance(e, Revision):
        d = e.detection
        revisions.append({"t_s": e.t_s, "kind": d.kind.label, "size_final": d.size_final, "reason": e.reason, "was": e.previous.kind.label})
        say(f"{e.t_s:9.3f}  identified {d.kind.label} size {d.size_final:.4g} ({e.reason})")


def replay(log: FlightLog, config: DiagnoserConfig, models, *, t_from: float = 0.0, t_to: float = math.inf, out=None, on_sample=None) -> dict:
    """Run a read (and possibly injected) log through the daemon's pipeline; the JSON document.

    ``on_sample(sample, output, diagnoser)``, when given, is called after each sample's update
    (a recorder: ``aftc report`` draws the measured pitch, the witness and the corrected pitch)."""
    from aftc_companion.core.diagnosis import Detection, Diagnoser
    from aftc_companion.io.imu_feed import ImuFeed
    from aftc_companion.io.mavlink_codec import SCALED_IMU_IDS, FlightPhase, SampleAssembler, mavlink

    say = (lambda text: print(text, file=out)) if out is not None else (lambda text: None)
    diag = Diagnoser(models, config)
    asm = SampleAssembler()
    phase = FlightPhase()
    phases: list[dict] = []
    revisions: list[dict] = []
    mode, reason = None, None
    diagnosing_s, last_t, last_diag = 0.0, math.nan, False
    # the IMU vote: a tlog's SCALED_IMU/2/3 when it holds two or more (the daemon's join, its IMU
    # numbers), else the log's one IMU (a ULog's sensor_combined, each sample once)
    feed = ImuFeed(diag) if log.scaled_imus >= 2 else None
    imu_events: list = []  # the vote's, numbered as the autopilot numbers its IMUs
    for t, m in log.messages:
        if t < t_from or t > t_to:
            continue
        if phase.add(m):
            diag.set_flight_phase(phase.armed, phase.airborne, t)
            phases.append({"t_s": t, "armed": phase.armed, "airborne": phase.airborne})
            say(f"{t:9.3f}  phase: armed {phase.armed}, airborne {phase.airborne}")
            continue
        if feed is not None:
            if m.get_msgId() in SCALED_IMU_IDS:
                for e in feed.add(m.get_msgId(), m.time_boot_ms, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro)):
                    imu_events.append(e)
                    _say_event(say, e, revisions)
                continue
        elif m.get_msgId() == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:  # the log's IMU (one: sensor_combined's), each sample once, to the IMU vote
            for e in diag.update_imus(m.time_usec * 1e-6, [[m.xgyro, m.ygyro, m.zgyro]], [[m.xacc, m.yacc, m.zacc]]):
                imu_events.append(e)
                _say_event(say, e, revisions)
        s = asm.add(m)
        if s is None:
            continue
        o = diag.update(s)
        if on_sample is not None:
            on_sample(s, o, diag)
        st = o.status
        if last_diag and math.isfinite(last_t):
            diagnosing_s += s.time_s - last_t
        last_t, last_diag = s.time_s, st.diagnosing
        if (st.mode, st.reason) != (mode, reason):
            mode, reason = st.mode, st.reason
            say(f"{s.time_s:9.3f}  diagnosis: {mode}" + (f" ({reason})" if reason else ""))
        for e in o.events:
            _say_event(say, e, revisions)
    doc = log.to_json()
    doc.update(
        from_s=t_from,
        to_s=None if math.isinf(t_to) else t_to,
        method=config.method.value,
        mode=diag.mode,
        samples=asm.samples,
        invalid_samples=diag.invalid_samples,
        refused=dict(diag.refused),
        unjoined=dict(asm.unjoined),
        numerical_failures=diag.numerical_failures,
        hole_steps=diag.hole_steps,
        diagnosing_s=diagnosing_s,
        phases=phases,
        detections=[d.to_json() for d in sorted([d for d in diag.detections if d.imu is None and d.sensor in ("pitch", "roll", "yaw")] + [e for e in imu_events if isinstance(e, Detection)], key=lambda d: d.t_s)],
        vote_imus=list(feed.groups.instances or ()) if feed is not None else ([0] if log.imu_rate_hz else []),  # the IMUs the vote compared
        revisions=revisions,
        unreported=[o.to_json() for o in diag.observations],
    )
    return doc


def apply_faults(log: FlightLog, faults: Sequence[FaultSpec], reestimate: bool = False, t_from: float = 0.0, t_to: float = math.inf):
    """A replay's faults into ``log``, in place: IMU faults (or ``reestimate`` without any) re-estimate the attitude
    from the logged IMU over the stretch first (:func:`~aftc_companion.io.reestimation.reestimate_log`), then the
    attitude-output faults edit the attitude, the re-estimated one if so. Returns the
    :class:`~aftc_companion.io.reestimation.Reestimation`, or None; ValueError (one line) for a log that cannot be
    re-estimated."""
    from aftc_companion.io.flightlog import inject_faults

    on_imu = [f for f in faults if f.on_imu]
    reestimation = None
    if on_imu or reestimate:
        from aftc_companion.io.reestimation import reestimate_log

        reestimation = reestimate_log(log, on_imu, t_from, t_to)
    inject_faults(log, [f for f in faults if not f.on_imu])
    return reestimation


def replay_again(doc: dict, base_dir: Path | None = None) -> tuple[dict, dict]:
    """Replay once more the log a replay document names, as that replay ran (its method, its
    injected faults, its stretch), recording every sample: ``aftc report`` draws the series.

    The log is looked for at the document's ``log`` path, then beside the document
    (``base_dir``). Returns the new document and the series, arrays of one value per sample:
    ``time_s`` (the log's clock), ``pitch_rad`` (measured, after the injection),
    ``witness_pitch_rad`` (the gyro witness, NaN while the diagnosis has no engine) and
    ``corrected_pitch_rad`` (the pitch the companion would send, NaN when it sends none).
    Raises :class:`~aftc_companion.io.flightlog.FlightLogError` (one line) for a log that is
    missing or cannot be read."""
    import numpy as np

    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.io.flightlog import FlightLogError, read_flight_log
    from aftc_companion.io.models import load_models

    path = Path(doc["log"])
    if not path.is_file() and base_dir is not None and (base_dir / path.name).is_file():
        path = base_dir / path.name
    if not path.is_file():
        raise FlightLogError(f"{doc['log']}: the replayed log is not there (nor beside the replay document)")
    log = read_flight_log(path)
    t_to = doc.get("to_s")
    t_to = math.inf if t_to is None else t_to
    try:
        apply_faults(log, [FaultSpec.from_json(f) for f in doc.get("injected", [])], doc.get("reestimation") is not None, doc.get("from_s") or 0.0, t_to)
    except ValueError as exc:
        raise FlightLogError(str(exc)) from None
    rows: list[tuple[float, float, float, float]] = []

    def record(sample, output, diag) -> None:
        w = diag.witness_pitch_rad
        c = output.theta_aftc_rad
        rows.append((sample.time_s, sample.pitch_rad, math.nan if w is None else w, math.nan if c is None else c))

    again = replay(log, DiagnoserConfig.for_method(doc.get("method", "ours")), load_models(doc.get("method", "ours")), t_from=doc.get("from_s") or 0.0, t_to=t_to, on_sample=record)
    again["injected"] = list(doc.get("injected", []))
    again["reestimation"] = doc.get("reestimation")
    arr = np.array(rows, dtype=np.float64).reshape(-1, 4)
    series = {name: arr[:, i] for i, name in enumerate(("time_s", "pitch_rad", "witness_pitch_rad", "corrected_pitch_rad"))}
    return again, series


def run_replay(args: argparse.Namespace) -> int:
    """``aftc replay`` from its parsed options; returns the exit code."""
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.io.flightlog import FlightLogError, read_flight_log
    from aftc_companion.io.processes import output_path_problem, write_json_atomic

    prog = getattr(args, "prog", None) or "aftc replay"
    if args.json and args.json != "-" and (problem := output_path_problem(args.json)):
        print(f"{prog}: error: argument --json: {problem}", file=sys.stderr)
        return EXIT_USAGE
    if args.t_to <= args.t_from:
        print(f"{prog}: error: argument --to: must be after --from ({args.t_from:g} s)", file=sys.stderr)
        return EXIT_USAGE
    try:
        log = read_flight_log(args.log)
    except FlightLogError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    config = DiagnoserConfig.for_method(args.method)
    late = [f for f in args.inject if f.t_s >= log.duration_s]
    if late:
        print(f"{prog}: error: argument --inject: {late[0].kind.label} at {late[0].t_s:g} s is after the log's end ({log.duration_s:.3f} s)", file=sys.stderr)
        return EXIT_USAGE
    on_imu = [f for f in args.inject if f.on_imu]
    other_imu = [f for f in on_imu if f.imu != 0]
    if other_imu:
        print(f"{prog}: error: argument --inject: {other_imu[0].text()}: a log holds one IMU (sensor_combined, imu0)", file=sys.stderr)
        return EXIT_USAGE
    # the diagnosis needs its stream at min_rate_hz: the IMU's. An attitude logged slower (PX4's
    # default profile: 20 Hz) is re-estimated from the IMU at its own rate, as --reestimate does
    logged_attitude_hz = log.attitude_rate_hz
    imu_serves = bool(log.imu_rate_hz) and config.serves_rate(log.imu_rate_hz)
    slow_attitude = not config.serves_rate(logged_attitude_hz)
    if slow_attitude and not imu_serves:
        imu = f"IMU at {log.imu_rate_hz:.0f} Hz" if log.imu_rate_hz else "no IMU stream"
        print(f"{prog}: error: {log.path}: {imu}, attitude at {logged_attitude_hz:.0f} Hz: below the {config.min_rate_hz:.0f} Hz the diagnosis needs", file=sys.stderr)
        return EXIT_USAGE
    try:
        reestimation = apply_faults(log, args.inject, args.reestimate or slow_attitude, args.t_from, args.t_to)
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    from aftc_companion.core.forest import ModelArtifactError
    from aftc_companion.io.models import load_models

    try:
        models = load_models(args.method)
    except ModelArtifactError as exc:
        print(f"{prog}: error: models: {exc}", file=sys.stderr)
        return EXIT_USAGE
    to_stdout = args.json == "-"
    say = None if (args.quiet or to_stdout) else sys.stdout
    if say is not None:
        print(f"replay {log.path} ({log.format}, {log.software or 'unknown software'}, {log.hardware or 'unknown board'}): "
              f"{log.duration_s:.3f} s, attitude {logged_attitude_hz:.0f} Hz, imu {_hz(log.imu_rate_hz)}, setpoint {_hz(log.setpoint_rate_hz)}, control {_hz(log.control_rate_hz)}")
        for f in args.inject:
            print(f"  injected {f.text()}")
        if slow_attitude:
            print(f"  attitude logged at {logged_attitude_hz:.0f} Hz, below the {config.min_rate_hz:.0f} Hz the diagnosis needs: diagnosing the attitude re-estimated from the IMU at {log.imu_rate_hz:.0f} Hz")
        if reestimation is not None:
            print(_reestimation_lines(reestimation, bool(on_imu)))
    doc = replay(log, config, models, t_from=args.t_from, t_to=args.t_to, out=say)
    doc["injected"] = [f.to_json() for f in args.inject]
    doc["reestimation"] = None if reestimation is None else reestimation.to_json()
    doc["logged_attitude_rate_hz"] = logged_attitude_hz
    if say is not None:
        print(f"{doc['samples']} samples, diagnosing {doc['diagnosing_s']:.3f} s, {len(doc['detections'])} detections, invalid {doc['invalid_samples']}, numerical failures {doc['numerical_failures']}")
    if to_stdout:
        json.dump(doc, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    elif args.json:
        write_json_atomic(Path(args.json), doc)
    return EXIT_OK


def _reestimation_lines(r, faulted: bool) -> str:
    """What the re-estimation did, and the re-estimated attitude against the logged one (faulted: the fault's effect is in it)."""
    what = "the faulted IMU" if faulted else "the logged IMU"
    lines = [f"  attitude re-estimated from {what}: {r.samples} samples from {r.t_from_s:.3f} s (PX4's attitude_estimator_q; EKF2's aiding{', its logged biases' if r.has_bias else ''})"]
    if r.compared:
        lines.append(f"  re-estimated - logged, at the {r.compared} logged attitudes (rms / p99 / max, deg):")
        for name, d in r.deviation_deg.items():
            wander = r.logged_wander_deg[name]
            lines.append(f"    {name:5s} {d['rms']:.4f} / {d['p99']:.4f} / {d['max']:.4f}   the logged {name}'s own wander (sd about its 1 s mean): " + ("- (under 2 s)" if wander is None else f"{wander:.4f}"))
    return "\n".join(lines)


def _hz(v: float | None) -> str:
    return "none" if v is None else f"{v:.0f} Hz"

