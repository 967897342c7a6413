"""The figures of ``aftc report`` (:mod:`aftc_companion.research.report`), in the manner of the paper.

An edge module (the paper suite's figures re-run scenarios on the simulator). Each ``RUN`` is
one of the project's outputs, told apart by its content, not its name:

=========================  ================================================================
input                      figures
=========================  ================================================================
``aftc simulate --json``   ``fig05_response_<stem>.png``: the pitch response and the LESO
with its ``--trace``       disturbance estimate (paper Fig. 5), fault and decision times
(paired by stem)           marked; with a pftc and an aftc run of one scenario also
                           ``pftc_vs_aftc_<stem>.png`` (Fig. 10-13). A trace alone is drawn
                           without the times (the trace does not hold them).
``aftc evaluate --suite    ``tables5-6_<stem>.png`` (accuracy and delay against fault size
paper --json``             beside the paper's points, Tables 5 and 6), ``table7_<stem>.png``
                           (stuck and outlier), and Fig. 10-13 (``fig10_hard_over_<stem>.png``,
                           ``fig11_slow_varying``, ``fig12_stuck_outlier``,
                           ``fig13_sequential``): the suite's JSON holds no traces, so these
                           are **re-run in process**, seed 0 of the suite's settling seeds,
                           PFTC and each AFTC method of the suite (deterministic: the same
                           flights as ``aftc simulate --seed 0``); ``--no-rerun`` leaves them out
``aftc evaluate --suite    ``holdout_<stem>.png``: accuracy, early diagnoses and delay per class
holdout --json``
``aftc replay --json``     ``replay_<stem>.png``: the measured pitch, the gyro witness, the
                           corrected pitch and the detections on the log's clock; the log the
                           document names is replayed again (about a second) to get the series,
                           and its detections are checked against the document's
``aftc demo --workdir``    ``demo_<dir>.png``: true, measured and corrected pitch with the fault
(the directory, or a       and decision times, from the vehicle's trace and the two summaries
summary in it)
=========================  ================================================================

The paper's numbers are those :data:`aftc_companion.research.evaluate.PAPER` prints beside
ours. ``report.md`` in ``DIR`` embeds every figure with a one-line caption.

Exit codes: 0 when every figure was written; 2 for a bad argument or a file that is not one
of ours (one line naming it); 1 for one of ours that is corrupt or incomplete (a cut JSON or
npz, a document missing its fields, a replay whose log is gone).
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aftc_companion.core.faults import FaultSpec
from aftc_companion.io.argparsing import EXIT_USAGE

__all__ = ["build_report", "classify", "ReportInputError", "Figure", "EXIT_CORRUPT"]

EXIT_OK = 0
EXIT_CORRUPT = 1
DEG = 180.0 / math.pi
DPI = 110
SMOOTH_S = 0.05  # the moving average drawn over the LESO's per-step estimate (s)
#: the channels a figure reads from an ``aftc simulate`` / vehicle trace
TRACE_CHANNELS = ("time_s", "pitch_true_rad", "pitch_meas_rad", "pitch_feedback_rad", "reference_rad", "leso_z3_rad_s2", "total_disturbance_true_rad_s2", "gust_nm")
#: the paper's Fig. 10-13, panels by figure (names of ``evaluate.AFTC_SCENARIOS``)
FIGURE_SCENARIOS = {
    "fig10_hard_over": ("Fig. 10: hard-over fault", ("fig10a", "fig10b")),
    "fig11_slow_varying": ("Fig. 11: slow-varying fault", ("fig11a_0.90", "fig11a_1.10", "fig11b_0.90")),
    "fig12_stuck_outlier": ("Fig. 12: stuck and outlier faults", ("fig12a", "fig12b")),
    "fig13_sequential": ("Fig. 13: sequential faults S1-S7", ("S1", "S2", "S3", "S4", "S5", "S6", "S7")),
}
METHOD_COLOURS = {"ours": "tab:blue", "paper": "tab:orange", "contrast": "tab:green"}
FAULT_COLOUR = "tab:red"
PFTC_COLOUR = "tab:gray"


class ReportInputError(Exception):
    """An input that cannot be drawn: ``code`` 2 (not one of ours) or 1 (ours, but corrupt)."""

    def __init__(self, message: str, code: int = EXIT_USAGE) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class Input:
    """One classified input: its kind and what was read from it."""

    kind: str  # simulate, trace, suite, holdout, replay, demo
    path: Path
    doc: dict | None = None
    trace: dict[str, np.ndarray] | None = None
    extra: dict = field(default_factory=dict)

    @property
    def stem(self) -> str:
        name = self.path.name if self.path.is_dir() else self.path.stem
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "run"


@dataclass(frozen=True)
class Figure:
    """A written figure: its file (in the output directory), caption and the input's title."""

    file: str
    caption: str


# --- reading the inputs ------------------------------------------------------------------


def _corrupt(path: Path, what: str, detail: str) -> ReportInputError:
    return ReportInputError(f"{path}: corrupt {what}: {detail}", EXIT_CORRUPT)


def _trace_names() -> tuple[tuple[str, ...], ...]:
    from sitl_shim.kernel import TRACE_NAMES, TRACE_NAMES_PX4

    return (TRACE_NAMES, TRACE_NAMES_PX4)


def _check_trace(path: Path, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    lengths = {a.shape for a in data.values()}
    if len(lengths) != 1 or len(next(iter(lengths))) != 1:
        raise _corrupt(path, "trace", "channels of different lengths")
    t = data["time_s"]
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise _corrupt(path, "trace", "time_s is not an increasing series of at least two steps")
    return data


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed even when numpy fails
            names = tuple(z.files)
            if names not in _trace_names():
                raise ReportInputError(f"{path}: not one of ours (a NumPy archive without the channels of an aftc trace)")
            return _check_trace(path, {n: np.asarray(z[n], dtype=np.float64) for n in names})
    except ReportInputError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise _corrupt(path, "trace (.npz)", str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None


def _read_csv(path: Path, header: str) -> dict[str, np.ndarray]:
    names = tuple(header.strip().split(","))
    if names not in _trace_names():
        raise ReportInputError(f"{path}: not one of ours (a CSV without the channels of an aftc trace)")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise _corrupt(path, "trace (.csv)", str(exc).splitlines()[0]) from None
    if data.shape[1] != len(names):
        raise _corrupt(path, "trace (.csv)", f"{data.shape[1]} columns for {len(names)} channels")
    return _check_trace(path, {n: data[:, i] for i, n in enumerate(names)})


def _has(doc: dict, *keys: str) -> bool:
    return all(k in doc for k in keys)


def classify(path: str | Path) -> Input:
    """Read one input and tell its kind from its content; :class:`ReportInputError` if none."""
    path = Path(path)
    if path.is_dir():
        return _read_demo(path)
    if not path.is_file():
        raise ReportInputError(f"{path}: no such file or directory")
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise ReportInputError(f"{path}: cannot read: {exc.strerror}") from None
    if head.startswith(b"PK"):
        return Input("trace", path, trace=_read_npz(path))
    if head.startswith(b"time_s,"):
        with open(path, encoding="utf-8", errors="replace") as fh:
            header = fh.readline()
        return Input("trace", path, trace=_read_csv(path, header))
    if not head.lstrip().startswith(b"{"):
        raise ReportInputError(f"{path}: not one of ours (neither an aftc JSON document, a trace nor a demo directory)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise _corrupt(path, "JSON", str(exc).splitlines()[0]) from None
    if not isinstance(doc, dict):
        raise ReportInputError(f"{path}: not one of ours (JSON but not an object)")
    if _has(doc, "controller", "seed", "duration_s", "faults", "reference", "detections", "metrics"):
        return Input("simulate", path, doc=_valid(path, "aftc simulate document", doc, _check_simulate))
    if doc.get("suite") == "holdout" and "rows" in doc:
        return Input("holdout", path, doc=_valid(path, "aftc evaluate --suite holdout document", doc, _check_holdout))
    if doc.get("format") == CURVES_FORMAT:
        return Input("curves", path, doc=_valid(path, "aftc optimize curves document", doc, _check_curves))
    if doc.get("suite") == "harm":
        raise ReportInputError(f"{path}: an aftc evaluate --suite harm document: aftc report does not draw it (its table is what aftc evaluate printed)")
    if "suite" not in doc and _has(doc, "runs", "settle_runs", "methods", "rows", "summary"):
        return Input("suite", path, doc=_valid(path, "aftc evaluate --suite paper document", doc, _check_suite))
    if _has(doc, "log", "format", "detections", "phases", "samples"):
        doc = _valid(path, "aftc replay document", doc, _check_replay)
        log = Path(doc["log"])
        if not (log.is_file() or (path.parent / log.name).is_file()):  # where replay_again looks
            raise ReportInputError(f"{path}: {doc['log']}: the replayed log is not there (nor beside the replay document)", EXIT_CORRUPT)
        return Input("replay", path, doc=doc)
    if _has(doc, "detections", "stats") or _has(doc, "stats", "faults", "metrics", "profile"):
        return _read_demo(path.parent)
    raise ReportInputError(f"{path}: not one of ours (a JSON object of no aftc command)")


def _valid(path: Path, what: str, doc: dict, check: Callable[[dict], None]) -> dict:
    try:
        check(doc)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        detail = f"missing {exc}" if isinstance(exc, KeyError) else str(exc) or type(exc).__name__
        raise _corrupt(path, what, detail) from None
    return doc


def _num(v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"{v!r} is not a number")
    return float(v)


def _check_events(faults, detections) -> None:
    for f in faults:
        _num(f["t_s"])
        str(f["kind"])
    for d in detections:
        _num(d["t_s"])
        str(d["kind"])


#: ``curves.json`` of ``aftc optimize --out`` (docs/optimize.md).
CURVES_FORMAT = "aftc-optimize-curves/1"


def _check_curves(doc: dict) -> None:
    if not doc["models"]:
        raise ValueError("no model's curves")
    for model, variants in doc["models"].items():
        for variant in ("ssa", "lssa"):
            for run in variants[variant]:
                f, e = run["fitness"], run["evaluations"]
                if len(f) != len(e) or len(f) < 2 or not all(math.isfinite(_num(x)) for x in f):
                    raise ValueError(f"{model} {variant} seed {run['seed']}: a curve of {len(f)} fitness and {len(e)} evaluation counts")


def _curves(doc: dict, out_dir: Path, name: str) -> Figure:
    """Fig. 8b: the best fitness against the iteration, SSA against LSSA, each seed thin and the
    median over seeds thick, one panel per model; and against the evaluations spent."""
    models = list(doc["models"])
    fig, axes = _figure(len(models), 2, width=12.0, row_height=3.3)
    lines = []
    for r, model in enumerate(models):
        for variant, colour, label in (("ssa", "C0", "SSA (vanilla)"), ("lssa", "C3", "LSSA (Levy flight, tournament)")):
            runs = doc["models"][model][variant]
            fit = np.array([run["fitness"] for run in runs], dtype=float)
            ev = np.array([run["evaluations"] for run in runs], dtype=float)
            it = np.arange(fit.shape[1])
            for k in range(len(runs)):
                axes[r, 0].plot(it, fit[k], color=colour, lw=0.7, alpha=0.35)
                axes[r, 1].plot(ev[k], fit[k], color=colour, lw=0.7, alpha=0.35, drawstyle="steps-post")
            axes[r, 0].plot(it, np.median(fit, axis=0), color=colour, lw=2.0, label=f"{label}: median of {len(runs)} seeds (thin: each seed)")
            axes[r, 1].plot(np.median(ev, axis=0), np.median(fit, axis=0), color=colour, lw=2.0, drawstyle="steps-post")
            lines.append(f"{model} {variant.upper()} final median {np.median(fit[:, -1]):.4g}")
        axes[r, 0].set_title(f"{model}: best fitness by iteration", fontsize=10, loc="left")
        axes[r, 1].set_title(f"{model}: best fitness by distinct points evaluated", fontsize=10, loc="left")
        axes[r, 0].set_xlabel("iteration (0: the initial population)")
        axes[r, 1].set_xlabel("distinct points evaluated")
        for ax in axes[r]:
            ax.set_ylabel("fitness (xi1 OOB error + xi2 time)")
            ax.grid(True, alpha=0.3)
    _shared_legend(fig, axes, ncols=2)
    fig.suptitle(f"Fig. 8b: sparrow search convergence, population {doc['population']}, {doc['iterations']} iterations", fontsize=10)
    return Figure(_save(fig, out_dir, name), "Sparrow search convergence (paper Fig. 8b): best fitness of SSA and LSSA by iteration and by points evaluated, each seed thin, the median thick; " + "; ".join(lines) + ".")


def _check_simulate(doc: dict) -> None:
    if doc["controller"] not in ("pftc", "aftc"):
        raise ValueError(f"controller {doc['controller']!r}")
    _check_events(doc["faults"], doc["detections"])
    _num(doc["duration_s"])


def _check_suite(doc: dict) -> None:
    for r in doc["rows"]:
        r["table"], r["method"], r["fault"], r["size"], r["accuracy_pct"]
    dict(doc["summary"])
    list(doc["methods"])


def _check_holdout(doc: dict) -> None:
    for r in doc["rows"]:
        r["method"], r["fault"]
        _num(r["false_alarm_pct"] if r["fault"] == "normal" else r["accuracy_pct"])


def _check_replay(doc: dict) -> None:
    _check_events(doc.get("injected", []), doc["detections"])
    for p in doc["phases"]:
        _num(p["t_s"])
    str(doc["log"])


def _read_demo(directory: Path) -> Input:
    daemon_p, vehicle_p, trace_p = directory / "summary.json", directory / "vehicle_summary.json", directory / "trace.npz"
    if not (daemon_p.is_file() and vehicle_p.is_file()):
        raise ReportInputError(f"{directory}: not one of ours (an aftc demo --workdir holds summary.json and vehicle_summary.json)")
    docs = {}
    for who, p in (("companion", daemon_p), ("vehicle", vehicle_p)):
        try:
            docs[who] = json.loads(p.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise _corrupt(p, f"{who} summary", str(exc).splitlines()[0]) from None
    try:
        _check_events(docs["vehicle"]["faults"], docs["companion"]["detections"])
    except (KeyError, TypeError, ValueError) as exc:
        raise _corrupt(directory, "aftc demo workdir", f"missing {exc}" if isinstance(exc, KeyError) else str(exc)) from None
    if not trace_p.is_file():
        raise ReportInputError(f"{trace_p}: the demo's trace is missing (aftc demo --workdir writes it)", EXIT_CORRUPT)
    return Input("demo", directory, doc=docs["companion"], trace=_read_npz(trace_p), extra={"vehicle": docs["vehicle"]})


# --- drawing helpers ------------------------------------------------------------------------


def _figure(rows: int, cols: int = 1, *, width: float = 9.0, row_height: float = 3.0, sharex: bool = False):
    """A figure on the Agg canvas (no pyplot, no global state) and its axes (2-D array)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=(width, row_height * rows + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, sharex=sharex)
    return fig, axes


def _save(fig, out_dir: Path, name: str) -> str:
    fig.savefig(out_dir / name, dpi=DPI, metadata={"Software": None})
    return name


def _fault_label(f: dict) -> str:
    spec = FaultSpec.from_json(f)
    sensor = "" if spec.sensor == "pitch" else f"{spec.sensor_label} "
    size = f.get("size")
    if size is None:
        return f"{sensor}{f['kind']} hold"
    return f"{sensor}{f['kind']} {size:g}" + ("" if spec.unit == "gain" else f" {spec.unit}")


def _detection_label(d: dict) -> str:
    size = d.get("size_final") if d.get("size_final") is not None else d.get("size_est")
    unit = "" if d["kind"] in ("slow_varying", "normal", "unknown") else " deg"
    return d["kind"] + ("" if size is None else f" {size:.3g}{unit}")


def _mark(ax, faults: Sequence[dict], decisions: Sequence[tuple[str, dict]], *, texts: bool = True, max_texts: int = 10) -> None:
    """Fault onsets (red dashed) and decisions (dotted, coloured by method) as vertical lines;
    ``decisions`` are ``(method, detection)`` pairs. Labels go in the legend once each."""
    import matplotlib.transforms as mtransforms

    trans = mtransforms.blended_transform_factory(ax.transData, ax.transAxes)
    x0, x1 = ax.get_xlim()
    seen: set[str] = set()
    shown = 0
    for f in faults:
        t = float(f["t_s"])
        if not x0 <= t <= x1:
            continue
        label = None if "fault" in seen else "fault onset"
        seen.add("fault")
        ax.axvline(t, color=FAULT_COLOUR, linestyle="--", linewidth=2.0, label=label)
        if texts and shown < max_texts:
            ax.text(t, 0.98, " " + _fault_label(f), transform=trans, color=FAULT_COLOUR, fontsize=7.5, va="top", ha="left", rotation=90)
            shown += 1
    for method, d in decisions:
        t = float(d["t_s"])
        if not x0 <= t <= x1:
            continue
        colour = METHOD_COLOURS.get(method, "black")
        key = f"decision {method}" if method else "decision"
        label = None if key in seen else (f"decision ({method})" if method else "decision")
        seen.add(key)
        ax.axvline(t, color=colour, linestyle=":", linewidth=1.3, label=label)
        if texts and shown < max_texts:
            ax.text(t, 0.02, " " + _detection_label(d), transform=trans, color=colour, fontsize=7.5, va="bottom", ha="right", rotation=90)
            shown += 1
    ax.set_xlim(x0, x1)


def _shared_legend(fig, axes, ncols: int = 4) -> None:
    """One legend below the panels, each label once (no legend over the data)."""
    handles, labels = [], []
    for ax in np.ravel(axes):
        if not ax.get_visible():
            continue
        for h, l in zip(*ax.get_legend_handles_labels()):
            if l not in labels and not l.startswith("_"):
                handles.append(h)
                labels.append(l)
    fig.legend(handles, labels, loc="outside lower center", ncols=min(ncols, max(1, len(labels))), fontsize=8, frameon=False)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _time_axis(ax, t: np.ndarray, label: str = "time (s)") -> None:
    ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_xlabel(label)
    ax.grid(True, alpha=0.3)


def _faults_text(faults: Sequence[dict]) -> str:
    return ", ".join(f"{_fault_label(f)} at {f['t_s']:g} s" for f in faults) or "no fault"


# --- simulate -------------------------------------------------------------------------------


def _fig05(run: Input, out_dir: Path, name: str) -> Figure:
    tr, doc = run.trace, run.doc
    t = tr["time_s"]
    fig, axes = _figure(2, 1, row_height=3.1)
    a, b = axes[0, 0], axes[1, 0]
    a.plot(t, tr["pitch_meas_rad"] * DEG, color="0.65", linewidth=0.6, label="measured pitch")
    if doc is not None and doc["controller"] == "aftc":
        a.plot(t, tr["pitch_feedback_rad"] * DEG, color="tab:green", linewidth=0.7, alpha=0.6, label="corrected pitch (flown on)")
    a.plot(t, tr["reference_rad"] * DEG, color="black", linestyle="--", linewidth=1.0, label="reference")
    a.plot(t, tr["pitch_true_rad"] * DEG, color="tab:blue", linewidth=1.6, label="true pitch")
    _time_axis(a, t)
    a.set_ylabel("pitch (deg)")
    z3 = tr["leso_z3_rad_s2"]
    dt = float(np.median(np.diff(t)))
    n_avg = max(1, int(round(SMOOTH_S / dt)))
    smooth = np.convolve(z3, np.ones(n_avg) / n_avg, mode="same")
    b.plot(t, z3, color="tab:purple", linewidth=0.4, alpha=0.12, label="LESO estimate z3 (each step)")
    b.plot(t, smooth, color="tab:purple", linewidth=1.5, label=f"LESO estimate z3, {1e3 * SMOOTH_S:.0f} ms moving average")
    truth = tr["total_disturbance_true_rad_s2"]
    b.plot(t, truth, color="black", linewidth=1.0, alpha=0.8, label="true total disturbance")
    _time_axis(b, t)
    skip = min(t.size - 1, int(round(0.1 / dt)))  # the start's transient off the scale
    lo = min(float(np.min(smooth[skip:])), float(np.min(truth[skip:])))
    hi = max(float(np.max(smooth[skip:])), float(np.max(truth[skip:])))
    pad = 0.15 * max(hi - lo, 0.5)
    b.set_ylim(lo - pad, hi + pad)
    b.set_ylabel("total disturbance (rad/s$^2$)")
    legend_axes = [a, b]
    if np.any(tr["gust_nm"] != 0.0):
        g = b.twinx()
        g.plot(t, tr["gust_nm"], color="tab:brown", linewidth=1.2, linestyle="-.", label="gust moment (right axis, N m)")
        g.set_ylabel("gust moment (N m)", color="tab:brown")
        legend_axes.append(g)
    if doc is not None:
        decisions = [("ours" if doc["controller"] == "aftc" else "", d) for d in doc["detections"]]
        for ax in (a, b):
            _mark(ax, doc["faults"], decisions, texts=ax is a)
        m = doc["metrics"]
        gusts = "".join(f", gust {g['moment_nm']:g} N m at {g['t_s']:g} s" for g in doc.get("gusts") or [])
        title = f"aftc simulate --controller {doc['controller']} --seed {doc['seed']}: {_faults_text(doc['faults'])}{gusts}"
        settle = m.get("settling_time_s")
        caption = (f"Pitch response and LESO total-disturbance estimate of {run.path.name} ({doc['controller']}, seed {doc['seed']}, {_faults_text(doc['faults'])}); "
                   f"settling {'never' if settle is None else f'{settle:.3f} s'} (strict 2 % band on one noisy run; paper Fig. 5a: 0.49 s), IAE {m['iae_deg_s']:.3f} deg s.")
    else:
        title = f"trace {run.path.name} (no simulate JSON beside it: fault and decision times not marked)"
        caption = f"Pitch response and LESO total-disturbance estimate of the trace {run.path.name}; its JSON was not given, so no fault or decision time is marked."
    _shared_legend(fig, legend_axes, ncols=4)
    a.set_title("(a) pitch response", fontsize=10, loc="left")
    b.set_title("(b) LESO disturbance estimate", fontsize=10, loc="left")
    fig.suptitle(title, fontsize=10)
    return Figure(_save(fig, out_dir, name), caption)


#: the attitude angle an IMU channel moves first (FRD: a y-gyro or x-accelerometer fault pitches, x-gyro or y-accelerometer rolls)
_IMU_AXIS = {"gyro_x": "roll", "gyro_y": "pitch", "gyro_z": "yaw", "accel_x": "pitch", "accel_y": "roll", "accel_z": "pitch"}


def _imu_faults(doc: dict) -> list[FaultSpec]:
    """The IMU faults of a simulate document, in its order."""
    return [spec for spec in map(FaultSpec.from_json, doc["faults"]) if spec.on_imu]


def _imu_name(imu: int) -> str:
    return "(IMU unknown)" if imu < 0 else f"IMU {imu}"


def _imu_fault(run: Input, out_dir: Path, name: str) -> Figure:
    """A px4 run with an IMU fault: (a) the true and the estimated attitude of the axis the fault moves, (b) that
    channel of each IMU as published, with the selection's events (PX4's failovers and EKF2 selector verdicts)."""
    tr, doc = run.trace, run.doc
    t = tr["time_s"]
    spec = _imu_faults(doc)[0]
    axis = _IMU_AXIS[spec.sensor]
    fig, axes = _figure(2, 1, row_height=3.1, sharex=True)
    a, b = axes[0, 0], axes[1, 0]
    if axis in ("pitch", "roll"):
        a.plot(t, tr["reference_rad" if axis == "pitch" else "reference_roll_rad"] * DEG, color="black", linestyle="--", linewidth=1.0, label="setpoint")
    a.plot(t, tr[f"{axis}_est_rad"] * DEG, color="tab:orange", linewidth=1.2, label=f"estimated {axis} (what PX4 flies on)")
    a.plot(t, tr[f"{axis}_true_rad"] * DEG, color="tab:blue", linewidth=1.6, label=f"true {axis}")
    a.set_ylabel(f"{axis} (deg)")
    _time_axis(a, t)
    published = tr["published"] == 1.0
    unit, scale = ("deg/s", DEG) if spec.sensor.startswith("gyro") else ("m/s$^2$", 1.0)
    channel = spec.sensor + ("_rad_s" if spec.sensor.startswith("gyro") else "_m_s2")
    for i in range(int(doc.get("imus", 1))):
        faulty = i == spec.imu
        b.plot(t[published], tr[f"imu{i}_{channel}"][published] * scale, linewidth=1.2 if faulty else 0.8, alpha=1.0 if faulty else 0.7,
               color=FAULT_COLOUR if faulty else ("tab:gray", "tab:green", "tab:purple")[i], label=f"IMU {i} {spec.sensor}" + (" (faulty)" if faulty else ""))
    b.set_ylabel(f"{spec.sensor} ({unit})")
    _time_axis(b, t)
    events = doc.get("imu_events") or []
    for ax in (a, b):
        _mark(ax, doc["faults"], [], texts=ax is a)
        for e in events:
            ax.axvline(e["t_s"], color="black", linestyle=":", linewidth=1.0)
    for e in events:
        b.annotate(f"PX4 {e['kind']}: {_imu_name(e['imu'])} {e['reason']}", (e["t_s"], 1.0), xycoords=("data", "axes fraction"), xytext=(3, -12), textcoords="offset points", fontsize=7)
    said = "; ".join(f"PX4 {e['kind']} of {e['sensor']} {_imu_name(e['imu'])} at {e['t_s']:.3f} s ({e['reason']})" for e in events) or "PX4's rules (DataValidator, EKF2 selector) saw nothing"
    a.set_title(f"(a) true and estimated {axis}", fontsize=10, loc="left")
    b.set_title(f"(b) {spec.sensor} of each IMU, as published", fontsize=10, loc="left")
    _shared_legend(fig, [a, b], ncols=4)
    fig.suptitle(f"aftc simulate --profile px4 --imus {doc.get('imus', 1)} --seed {doc['seed']}: {_faults_text(doc['faults'])}", fontsize=10)
    caption = f"IMU fault of {run.path.name} ({doc.get('imus', 1)} IMUs, {_faults_text(doc['faults'])}): the true and the estimated {axis}, and {spec.sensor} of each IMU; {said}."
    return Figure(_save(fig, out_dir, name), caption)


def _comparison_panel(ax, t, reference, curves: Sequence[tuple[str, np.ndarray]], faults, decisions, title: str, note: str | None = None) -> None:
    """Reference and true pitch of each run; the scale is the AFTC runs' (a PFTC run that
    tumbles leaves it, and an arrow says when)."""
    ax.plot(t, reference * DEG, color="black", linestyle="--", linewidth=1.0, label="reference")
    for label, pitch in curves:
        method = label.split()[-1].strip("()")
        colour = PFTC_COLOUR if label == "PFTC" else METHOD_COLOURS.get(method, "tab:blue")
        if label == "PFTC":  # broad and pale beneath: an AFTC run that did not help lies on it
            ax.plot(t, pitch * DEG, color=colour, linewidth=3.2, alpha=0.5, label=label)
        else:
            ax.plot(t, pitch * DEG, color=colour, linewidth=1.3, label=label)
    _time_axis(ax, t)
    ax.set_ylabel("true pitch (deg)")
    scaled = [p for label, p in curves if label != "PFTC"] or [p for _, p in curves]
    lo = min(float(np.min(reference)), min(float(np.min(p)) for p in scaled)) * DEG
    hi = max(float(np.max(reference)), max(float(np.max(p)) for p in scaled)) * DEG
    pad = 0.08 * max(hi - lo, 1.0)
    lo, hi = max(lo - 4 * pad, -60.0), min(hi + 2 * pad, 60.0)
    ax.set_ylim(lo, hi)
    for label, pitch in curves:
        out = np.flatnonzero((pitch * DEG < lo) | (pitch * DEG > hi))
        if out.size:
            k = int(out[0])
            y_edge = lo if pitch[k] * DEG < lo else hi
            ax.annotate(f"{label} off scale from {t[k]:.2f} s", xy=(t[k], y_edge), xytext=(t[0] + 0.03 * (t[-1] - t[0]), y_edge + (hi - lo) * (0.12 if y_edge == lo else -0.12)),
                        fontsize=7.5, ha="left", va="center", color="0.25", arrowprops={"arrowstyle": "->", "color": "0.3"}, bbox={"facecolor": "white", "edgecolor": "0.7", "alpha": 0.9})
    _mark(ax, faults, decisions, texts=False)
    ax.set_title(title + ("" if not note else "\n" + note), fontsize=9, loc="left")


def _simulate_comparison(pftc: Input, aftc: list[Input], out_dir: Path, name: str) -> Figure:
    t = pftc.trace["time_s"]
    curves = [("PFTC", pftc.trace["pitch_true_rad"])] + [(f"AFTC ({r.path.stem})", r.trace["pitch_true_rad"]) for r in aftc]
    fig, axes = _figure(1, 1, row_height=3.6)
    decisions = [("ours", d) for r in aftc for d in r.doc["detections"]]
    _comparison_panel(axes[0, 0], t, pftc.trace["reference_rad"], curves, pftc.doc["faults"], decisions, f"PFTC against AFTC, seed {pftc.doc['seed']}: {_faults_text(pftc.doc['faults'])}")
    _shared_legend(fig, axes)
    files = ", ".join([pftc.path.name] + [r.path.name for r in aftc])
    return Figure(_save(fig, out_dir, name), f"True pitch without (PFTC) and with the companion (AFTC) on the same seeded flight ({files}); fault onsets dashed, decisions dotted.")


def _pair_simulations(inputs: list[Input]) -> list[Input]:
    """Join each simulate document with its trace (same stem, or the single pair left)."""
    docs = [i for i in inputs if i.kind == "simulate"]
    traces = [i for i in inputs if i.kind == "trace"]
    by_stem = {t.path.stem: t for t in traces}
    used: set[int] = set()
    for d in docs:
        t = by_stem.get(d.path.stem)
        if t is not None and id(t) not in used:
            d.trace = t.trace
            d.extra["trace_path"] = t.path
            used.add(id(t))
    left_docs = [d for d in docs if d.trace is None]
    left_traces = [t for t in traces if id(t) not in used]
    if len(left_docs) == 1 and len(left_traces) == 1:
        left_docs[0].trace = left_traces[0].trace
        left_docs[0].extra["trace_path"] = left_traces[0].path
        used.add(id(left_traces[0]))
        left_docs = []
    for d in left_docs:
        raise ReportInputError(f"{d.path}: an aftc simulate document without its trace: give the file its --trace wrote too (same name, .csv or .npz)")
    for d in docs:
        n = d.trace["time_s"].size
        if abs(n - round(d.doc["duration_s"] * 1000.0)) > 1:
            raise ReportInputError(f"{d.path}: its trace {d.extra['trace_path']} has {n} steps, not the {d.doc['duration_s']:g} s of the document")
    return [i for i in inputs if not (i.kind == "trace" and id(i) in used)]


def _scenario_key(doc: dict) -> str:
    return json.dumps([doc["faults"], doc["reference"], doc.get("gusts"), doc["seed"], doc["duration_s"], doc.get("profile")], sort_keys=True)


# --- the paper suite ------------------------------------------------------------------------


def _suite_rows(doc: dict, table: str) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in doc["rows"]:
        if r["table"] == table and r["size"] != "hybrid":
            out.setdefault(r["method"], []).append(r)
    return out


def _tables56(doc: dict, out_dir: Path, name: str) -> Figure:
    from aftc_companion.research.evaluate import PAPER

    fig, axes = _figure(2, 2, width=10.0, row_height=3.0)
    hybrid = []
    for col, (table, kind, xlabel) in enumerate((("5", "hard_over", "hard-over size (deg)"), ("6", "slow_varying", "slow-varying gain K"))):
        rows = _suite_rows(doc, table)
        acc_ax, delay_ax = axes[0, col], axes[1, col]
        for method, rs in rows.items():
            rs = sorted(rs, key=lambda r: float(r["size"]))
            x = [float(r["size"]) for r in rs]
            colour = METHOD_COLOURS.get(method, "black")
            acc_ax.plot(x, [r["accuracy_pct"] for r in rs], marker="o", color=colour, label=f"measured: {method}")
            xd = [float(r["size"]) for r in rs if r.get("time_delay_s") is not None]
            delay_ax.plot(xd, [1e3 * r["time_delay_s"] for r in rs if r.get("time_delay_s") is not None], marker="o", color=colour, label=f"measured: {method}")
        for paper_method, marker, label in (("paper", "s", "paper: auto sequential RF"), ("contrast", "^", "paper: contrast")):
            if not any(m == paper_method or (paper_method == "paper" and m == "ours") for m in rows):
                continue
            pts = {k: v for k, v in PAPER[f"table{table}"][paper_method].items() if k != "hybrid"}
            xs = sorted(pts)
            acc_ax.plot(xs, [pts[s][0] for s in xs], linestyle="none", marker=marker, markersize=8, markerfacecolor="none", markeredgecolor="black", markeredgewidth=1.3, label=label)
            delay_ax.plot(xs, [1e3 * pts[s][1] for s in xs], linestyle="none", marker=marker, markersize=8, markerfacecolor="none", markeredgecolor="black", markeredgewidth=1.3, label=label)
        for m, h in doc["summary"].get("hybrid_accuracy_pct", {}).items():
            if kind in h:
                hybrid.append(f"{m} {kind} {h[kind]:.1f} %")
        acc_ax.set_title(f"Table {table}: {kind.replace('_', '-')}, accuracy", fontsize=10, loc="left")
        delay_ax.set_title(f"Table {table}: {kind.replace('_', '-')}, median delay", fontsize=10, loc="left")
        acc_ax.set_ylabel("accuracy (%)")
        acc_ax.set_ylim(-5, 108)
        delay_ax.set_ylabel("median delay (ms)")
        top = delay_ax.get_ylim()[1]
        delay_ax.set_ylim(-0.04 * top, top)
        for ax in (acc_ax, delay_ax):
            ax.set_xlabel(xlabel)
            ax.grid(True, alpha=0.3)
    _shared_legend(fig, axes, ncols=5)
    fig.suptitle(f"Real-time diagnosis against fault size ({_plural(doc['runs'], 'seed')} per size, {doc['profile']} profile): measured lines, the paper's points hollow", fontsize=10)
    caption = f"Accuracy and median delay against fault size, measured ({doc['runs']} seeds per size) beside the paper's Tables 5-6; hybrid accuracy (Eq. 28): {'; '.join(hybrid) or 'n/a'}."
    return Figure(_save(fig, out_dir, name), caption)


def _table7(doc: dict, out_dir: Path, name: str) -> Figure:
    from aftc_companion.research.evaluate import PAPER

    rows = _suite_rows(doc, "7")
    methods = list(rows)
    kinds = ("stuck", "outlier")
    fig, axes = _figure(1, 2, width=10.0, row_height=3.4)
    width = 0.8 / max(1, len(methods))
    for col, (key, ylabel, scale) in enumerate((("accuracy_pct", "accuracy (%)", 1.0), ("time_delay_s", "median delay (ms)", 1e3))):
        ax = axes[0, col]
        paper_label = "the paper's value"
        for i, m in enumerate(methods):
            by_kind = {r["fault"]: r for r in rows[m]}
            xs = [k + (i - (len(methods) - 1) / 2) * width for k in range(len(kinds))]
            vals = [by_kind[k][key] * scale if k in by_kind and by_kind[k].get(key) is not None else math.nan for k in kinds]
            bars = ax.bar(xs, vals, width=width * 0.92, color=METHOD_COLOURS.get(m, "0.5"), label=f"measured: {m}")
            ax.bar_label(bars, fmt="%.0f", fontsize=7.5, padding=2)
            paper_m = PAPER["table7"]["paper" if m == "ours" else m]
            pv = [paper_m[k][0 if key == "accuracy_pct" else 1] * scale for k in kinds]
            ax.plot(xs, pv, linestyle="none", marker="_", markersize=22, markeredgewidth=2.5, color="black", label=paper_label)
            paper_label = None
        ax.set_xticks(range(len(kinds)), kinds)
        ax.set_ylabel(ylabel)
        ax.grid(True, axis="y", alpha=0.3)
        ax.set_ylim(0, ax.get_ylim()[1] * 1.08)
    _shared_legend(fig, axes, ncols=4)
    axes[0, 0].set_ylim(0, 112)
    axes[0, 0].set_title("Table 7: accuracy", fontsize=10, loc="left")
    axes[0, 1].set_title("Table 7: median delay", fontsize=10, loc="left")
    fig.suptitle(f"Stuck (hold) and outlier (40 deg) faults, {doc['runs']} seeds each: measured bars, the paper's values as black ticks", fontsize=10)
    return Figure(_save(fig, out_dir, name), f"Stuck and outlier faults: accuracy and median delay measured ({doc['runs']} seeds) beside the paper's Table 7 (ours and the paper's method both against the paper's auto sequential RF).")


def _rerun(doc: dict, names: Sequence[str], say) -> dict[str, dict]:
    """Fly ``names`` of ``evaluate.AFTC_SCENARIOS`` at seed 0: PFTC in one batch, then AFTC
    with each method of the suite but the contrast (the suite's settling runs)."""
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.core.faults import parse_fault
    from aftc_companion.io.models import load_models
    from aftc_companion.research.closed_loop import run_aftc
    from aftc_companion.research.evaluate import AFTC_SCENARIOS
    from aftc_companion.research.closed_loop import airborne_at
    from aftc_companion.research.simulate import simulation_params
    from sitl_shim.scenario import ScenarioConfig, run_batch

    methods = [m for m in doc["methods"] if m != "contrast"]
    profile, rate_hz = doc.get("profile", "paper"), doc.get("rate_hz")
    say(f"aftc report: re-running {len(names)} scenarios of Fig. 10-13 in process (seed 0, PFTC and AFTC {', '.join(methods)}; the suite's JSON holds no traces)")
    configs = {}
    for n in names:
        cfg = ScenarioConfig(controller="pftc", seed=0, faults=tuple(parse_fault(f) for f in AFTC_SCENARIOS[n]))
        if profile != "paper":
            cfg = cfg.model_copy(update={"sim": simulation_params(profile=profile, rate_hz=rate_hz)})
        configs[n] = cfg
    out = {n: {"faults": [f.to_json() for f in sorted(c.faults, key=lambda f: f.t_s)], "runs": {}} for n, c in configs.items()}
    for n, res in zip(names, run_batch([configs[n] for n in names])):
        out[n]["time_s"] = res.trace["time_s"]
        out[n]["reference_rad"] = res.trace["reference_rad"]
        out[n]["runs"]["pftc"] = (res.trace["pitch_true_rad"], [])
    for m in methods:
        models, dcfg = load_models(m), DiagnoserConfig.for_method(m)
        for n in names:
            cfg = configs[n].model_copy(update={"controller": "aftc"})
            res = run_aftc(cfg, models, dcfg, airborne_at_s=airborne_at(cfg))
            out[n]["runs"][m] = (res.trace["pitch_true_rad"], res.detections)
    return out


def _scenario_figures(doc: dict, out_dir: Path, stem: str, say, only: Sequence[str] | None) -> list[Figure]:
    from aftc_companion.research.evaluate import AFTC_SCENARIOS, PAPER

    groups = {k: (title, tuple(n for n in panels if only is None or n in only)) for k, (title, panels) in FIGURE_SCENARIOS.items()}
    groups = {k: v for k, v in groups.items() if v[1]}
    names = [n for _, panels in groups.values() for n in panels]
    assert all(n in AFTC_SCENARIOS for n in names)
    if not names:
        return []
    flights = _rerun(doc, names, say)
    settling = doc["summary"].get("aftc_settling_s", {})
    figures = []
    for key, (title, panels) in groups.items():
        cols = 2 if len(panels) > 3 else 1
        rows = math.ceil(len(panels) / cols)
        fig, axes = _figure(rows, cols, width=11.0 if cols == 2 else 9.0, row_height=2.9)
        for i, n in enumerate(panels):
            ax = axes[i // cols, i % cols]
            f = flights[n]
            curves = [("PFTC", f["runs"]["pftc"][0])] + [(f"AFTC ({m})", f["runs"][m][0]) for m in f["runs"] if m != "pftc"]
            decisions = [(m, d) for m in f["runs"] if m != "pftc" for d in f["runs"][m][1]]
            note = []
            for m, by in settling.items():
                s = by.get(n)
                if s is not None:
                    e = s["effect_settling_s"]
                    note.append(f"{m if m == 'ours' else f'the {m} method'} {'never' if e is None else f'{e:.3f} s'}")
            paper_v = PAPER["settling"].get(n.split("_")[0])
            text = f"fault-effect settling (suite median, {_plural(doc['settle_runs'], 'seed')}): " + ", ".join(note) if note else None
            if text and paper_v is not None:
                text += f"; the paper reports {paper_v:.3f} s"
            _comparison_panel(ax, f["time_s"], f["reference_rad"], curves, f["faults"], decisions, f"{n}: {_faults_text(f['faults'])}", text)
        for j in range(len(panels), rows * cols):
            axes[j // cols, j % cols].set_visible(False)
        _shared_legend(fig, axes, ncols=7)
        fig.suptitle(f"{title}: true pitch, PFTC against AFTC (seed 0, re-run in process)", fontsize=10)
        caption = f"{title.split(':')[0]}: true pitch without (PFTC) and with the companion (AFTC) for {', '.join(panels)}, seed 0 re-run in process (the suite's JSON holds no traces); fault onsets dashed red, decisions dotted."
        figures.append(Figure(_save(fig, out_dir, f"{key}_{stem}.png"), caption))
    return figures


def _holdout(doc: dict, out_dir: Path, name: str) -> Figure:
    rows = [r for r in doc["rows"] if r["fault"] != "normal"]
    kinds = list(dict.fromkeys(r["fault"] for r in rows))
    groups = list(dict.fromkeys((r["method"], r.get("profile", "paper"), r.get("rate_hz")) for r in doc["rows"]))
    fig, axes = _figure(1, 3, width=12.0, row_height=3.4)
    width = 0.8 / max(1, len(groups))
    alarms = []
    for i, g in enumerate(groups):
        label = f"{g[0]}, {g[1]}" + (f" {g[2]:g} Hz" if g[2] else "")
        by = {r["fault"]: r for r in rows if (r["method"], r.get("profile", "paper"), r.get("rate_hz")) == g}
        xs = [k + (i - (len(groups) - 1) / 2) * width for k in range(len(kinds))]
        colour = f"C{i}"
        axes[0, 0].bar_label(axes[0, 0].bar(xs, [by[k]["accuracy_pct"] if k in by else math.nan for k in kinds], width=width * 0.92, color=colour, label=label), fmt="%.0f", fontsize=7.5)
        axes[0, 1].bar_label(axes[0, 1].bar(xs, [by[k]["early_pct"] if k in by else math.nan for k in kinds], width=width * 0.92, color=colour, label=label), fmt="%.1f", fontsize=7.5)
        med = np.array([by[k]["time_delay_s"] * 1e3 if k in by and by[k].get("time_delay_s") is not None else math.nan for k in kinds])
        p90 = np.array([by[k]["time_delay_p90_s"] * 1e3 if k in by and by[k].get("time_delay_p90_s") is not None else math.nan for k in kinds])
        axes[0, 2].bar(xs, med, width=width * 0.92, color=colour)
        axes[0, 2].errorbar(xs, med, yerr=[np.zeros_like(med), np.nan_to_num(p90 - med)], fmt="none", ecolor="black", capsize=3, label=None if i else "90th percentile")
        for r in doc["rows"]:
            if r["fault"] == "normal" and (r["method"], r.get("profile", "paper"), r.get("rate_hz")) == g:
                alarms.append(f"{label} {r['false_alarm_pct']:.1f} %")
    for ax, title, ylabel in ((axes[0, 0], "accuracy", "accuracy (%)"), (axes[0, 1], "early (false) diagnoses", "runs (%)"), (axes[0, 2], "delay after the onset", "delay (ms)")):
        ax.set_xticks(range(len(kinds)), [k.replace("_", "-") for k in kinds], fontsize=8)
        ax.set_title(title, fontsize=10, loc="left")
        ax.set_ylabel(ylabel)
        ax.grid(True, axis="y", alpha=0.3)
    _shared_legend(fig, axes, ncols=4)
    axes[0, 0].set_ylim(0, 112)
    axes[0, 1].set_ylim(0, max(5.0, 1.15 * axes[0, 1].get_ylim()[1]))  # percent: never below 0, and 0 % reads as 0
    axes[0, 2].set_ylim(0, axes[0, 2].get_ylim()[1])
    fig.suptitle(f"Held-out scenarios ({_plural(doc['runs'], 'run')} per class): random references, gusts, onsets and sizes", fontsize=10)
    return Figure(_save(fig, out_dir, name), f"Held-out suite per fault class ({doc['runs']} runs each): accuracy, early diagnoses, delay (median, bar to the 90th percentile); false alarms on fault-free runs: {'; '.join(alarms) or 'n/a'}.")


# --- replay and demo ------------------------------------------------------------------------


def _airborne_spans(phases: Sequence[dict], t_end: float) -> list[tuple[float, float]]:
    spans, start = [], None
    for p in phases:
        if p.get("airborne") and start is None:
            start = p["t_s"]
        elif not p.get("airborne") and start is not None:
            spans.append((start, p["t_s"]))
            start = None
    if start is not None:
        spans.append((start, t_end))
    return spans


def _replay(run: Input, out_dir: Path, name: str, replayer, say) -> Figure:
    doc = run.doc
    if replayer is None:
        raise ReportInputError(f"{run.path}: a replay document needs the replay pipeline (run aftc report from the command line)")
    from aftc_companion.io.flightlog import FlightLogError

    try:
        again, series = replayer(doc, run.path.parent)
    except FlightLogError as exc:
        raise ReportInputError(f"{run.path}: {exc}", EXIT_CORRUPT) from None
    t = series["time_s"]
    if t.size < 2:
        raise ReportInputError(f"{run.path}: the replayed log gave {t.size} samples", EXIT_CORRUPT)
    agree = _same_detections(doc["detections"], again["detections"])
    if not agree:
        say(f"aftc report: warning: {run.path}: replaying {doc['log']} again gave {len(again['detections'])} detections, the document {len(doc['detections'])}; the document's are marked")
    dets = doc["detections"]
    zoom = dets[0]["t_s"] if dets else (doc["injected"][0]["t_s"] if doc.get("injected") else None)
    fig, axes = _figure(3 if zoom is not None else 2, 1, row_height=2.8)
    a, b = axes[0, 0], axes[1, 0]
    spans = _airborne_spans(doc["phases"], float(t[-1]))
    innovation = (series["pitch_rad"] - series["witness_pitch_rad"]) * DEG

    def pitch_panel(ax, sel):
        ax.plot(t[sel], series["pitch_rad"][sel] * DEG, color="tab:blue", linewidth=1.1, label="measured pitch (log, after injection)")
        ax.plot(t[sel], series["corrected_pitch_rad"][sel] * DEG, color="tab:green", linewidth=2.2, alpha=0.5, label="corrected pitch (the companion's)")
        ax.plot(t[sel], series["witness_pitch_rad"][sel] * DEG, color="tab:orange", linewidth=1.0, linestyle="--", label="gyro witness pitch")
        ax.set_ylabel("pitch (deg)")

    everything = np.ones(t.size, dtype=bool)
    pitch_panel(a, everything)
    b.plot(t, innovation, color="tab:purple", linewidth=0.8, label="innovation: measured - witness pitch")
    b.set_ylabel("innovation (deg)")
    panels = [(a, everything), (b, everything)]
    if zoom is not None:
        c = axes[2, 0]
        sel = (t >= zoom - 0.5) & (t <= zoom + 1.0)
        if np.count_nonzero(sel) >= 2:
            pitch_panel(c, sel)
            panels.append((c, sel))
        else:
            c.set_visible(False)
    decisions = [("ours" if doc.get("method", "ours") == "ours" else doc["method"], d) for d in dets]
    for ax, sel in panels:
        _time_axis(ax, t[sel], "time on the log's clock (s)")
        for i, (s0, s1) in enumerate(spans):
            ax.axvspan(s0, s1, color="tab:green", alpha=0.07, label="airborne" if i == 0 else None)
        _mark(ax, doc.get("injected", []), decisions, texts=ax is not b)
    _shared_legend(fig, axes, ncols=4)
    a.set_title("(a) the whole log", fontsize=10, loc="left")
    b.set_title("(b) the witness innovation", fontsize=10, loc="left")
    if len(panels) == 3:
        panels[2][0].set_title(f"(c) around {zoom:.3f} s", fontsize=10, loc="left")
    inj = _faults_text(doc.get("injected", [])) if doc.get("injected") else "nothing injected"
    fig.suptitle(f"aftc replay {Path(doc['log']).name} ({doc['format']}, {doc['attitude_rate_hz']:.0f} Hz, {doc['mode']} diagnosis): {inj}, {_plural(len(dets), 'detection')}", fontsize=10)
    check = "the same detections as the document" if agree else f"{len(again['detections'])} detections where the document has {len(dets)}"
    caption = (f"Replay of {Path(doc['log']).name} ({inj}): measured and witness pitch, their innovation and the detections on the log's clock; "
               f"replayed again for the series, {check}.")
    return Figure(_save(fig, out_dir, name), caption)


def _same_detections(a: Sequence[dict], b: Sequence[dict]) -> bool:
    if len(a) != len(b):
        return False
    return all(x["kind"] == y["kind"] and abs(x["t_s"] - y["t_s"]) < 1e-6 for x, y in zip(a, b))


def _demo(run: Input, out_dir: Path, name: str) -> Figure:
    tr, vehicle = run.trace, run.extra["vehicle"]
    faults = sorted(vehicle["faults"], key=lambda f: f["t_s"])
    dets = run.doc["detections"]
    t = tr["time_s"]
    fig, axes = _figure(2 if faults else 1, 1, row_height=3.2)
    a = axes[0, 0]

    def panel(ax, sel):
        ax.plot(t[sel], tr["pitch_meas_rad"][sel] * DEG, color="0.6", linewidth=0.6, label="measured pitch (faulty sensor)")
        ax.plot(t[sel], tr["reference_rad"][sel] * DEG, color="black", linestyle="--", linewidth=1.0, label="reference")
        ax.plot(t[sel], tr["pitch_feedback_rad"][sel] * DEG, color="tab:green", linewidth=0.7, alpha=0.6, label="corrected pitch (companion, flown on)")
        ax.plot(t[sel], tr["pitch_true_rad"][sel] * DEG, color="tab:blue", linewidth=1.4, label="true pitch")
        _time_axis(ax, t[sel], "time on the vehicle's clock (s)")
        ax.set_ylabel("pitch (deg)")
        _mark(ax, faults, [("ours", d) for d in dets])

    panel(a, np.ones(t.size, dtype=bool))
    a.set_title("(a) the whole flight", fontsize=10, loc="left")
    if faults:
        t0 = faults[0]["t_s"]
        sel = (t >= t0 - 0.25) & (t <= t0 + 0.75)
        panel(axes[1, 0], sel)
        axes[1, 0].set_title(f"(b) around the first fault, {t0:g} s", fontsize=10, loc="left")
    _shared_legend(fig, axes, ncols=3)
    m = vehicle.get("metrics") or {}
    sse = m.get("steady_state_error_deg")
    fig.suptitle(f"aftc demo ({vehicle.get('profile', 'paper')} profile, {vehicle.get('rate_hz', 0):.0f} Hz): {_faults_text(faults)}; {_plural(len(dets), 'decision')}", fontsize=10)
    first = ""
    if faults and dets:
        after = [d for d in dets if d["t_s"] >= faults[0]["t_s"] - 1e-9]
        if after:
            first = f"; first decision {after[0]['kind']} {1e3 * (after[0]['t_s'] - faults[0]['t_s']):.0f} ms after the onset"
    caption = f"Demo run {run.path.name}: true, measured and corrected pitch with the fault and decision times{first}; steady-state error {'n/a' if sse is None else f'{sse:.3f} deg'}."
    return Figure(_save(fig, out_dir, name), caption)


# --- the report --------------------------------------------------------------------------------


KIND_TITLES = {"simulate": "aftc simulate", "trace": "aftc simulate trace", "suite": "aftc evaluate --suite paper", "holdout": "aftc evaluate --suite holdout", "replay": "aftc replay", "demo": "aftc demo", "curves": "aftc optimize curves"}


def build_report(paths: Sequence[str | Path], out_dir: str | Path, *, rerun: bool = True, replayer=None, scenarios: Sequence[str] | None = None, say=print) -> list[Figure]:
    """Classify ``paths``, write every figure and ``report.md`` into ``out_dir``; the figures.

    ``scenarios`` limits the re-run of the paper suite's Fig. 10-13 to those names (all by
    default); ``replayer`` is :func:`aftc_companion.apps.replay.replay_again` (the command line
    passes it: research does not import the apps)."""
    out = Path(out_dir)
    inputs: list[Input] = []
    seen: set[Path] = set()
    for p in paths:
        i = classify(p)
        key = i.path.resolve()
        if key not in seen:  # a demo directory named twice (its two summaries)
            seen.add(key)
            inputs.append(i)
    inputs = _pair_simulations(inputs)
    stems: dict[str, int] = {}
    for i in inputs:
        n = stems.get(i.stem, 0)
        stems[i.stem] = n + 1
        i.extra["stem"] = i.stem if n == 0 else f"{i.stem}-{n + 1}"
    out.mkdir(parents=True, exist_ok=True)
    sections: list[tuple[str, list[Figure]]] = []
    for i in inputs:
        stem = i.extra["stem"]
        figs: list[Figure] = []
        if i.kind in ("simulate", "trace"):
            figs.append(_fig05(i if i.kind == "simulate" else Input("trace", i.path, None, i.trace), out, f"fig05_response_{stem}.png"))
            if i.kind == "simulate" and i.doc.get("profile") == "px4" and _imu_faults(i.doc):
                figs.append(_imu_fault(i, out, f"imu_fault_{stem}.png"))
        elif i.kind == "suite":
            figs.append(_tables56(i.doc, out, f"tables5-6_{stem}.png"))
            figs.append(_table7(i.doc, out, f"table7_{stem}.png"))
            if rerun:
                figs += _scenario_figures(i.doc, out, stem, say, scenarios)
        elif i.kind == "holdout":
            figs.append(_holdout(i.doc, out, f"holdout_{stem}.png"))
        elif i.kind == "curves":
            figs.append(_curves(i.doc, out, f"fig08b_convergence_{stem}.png"))
        elif i.kind == "replay":
            figs.append(_replay(i, out, f"replay_{stem}.png", replayer, say))
        elif i.kind == "demo":
            figs.append(_demo(i, out, f"demo_{stem}.png"))
        sections.append((f"{KIND_TITLES[i.kind]}: `{i.path}`", figs))
    groups: dict[str, list[Input]] = {}
    for i in inputs:
        if i.kind == "simulate":
            groups.setdefault(_scenario_key(i.doc), []).append(i)
    for runs in groups.values():
        pftc = [r for r in runs if r.doc["controller"] == "pftc"]
        aftc = [r for r in runs if r.doc["controller"] == "aftc"]
        if pftc and aftc:
            fig = _simulate_comparison(pftc[0], aftc, out, f"pftc_vs_aftc_{aftc[0].extra['stem']}.png")
            sections.append((f"PFTC against AFTC: `{pftc[0].path.name}` and " + ", ".join(f"`{r.path.name}`" for r in aftc), [fig]))
    _write_page(out, inputs, sections, rerun)
    return [f for _, figs in sections for f in figs]


def _write_page(out: Path, inputs: Sequence[Input], sections, rerun: bool) -> None:
    lines = ["# aftc report", "", "Figures made by `aftc report` (docs/report.md) from:", ""]
    lines += [f"- `{i.path}`: {KIND_TITLES[i.kind]}" + (f" (trace `{i.extra['trace_path']}`)" if "trace_path" in i.extra else "") for i in inputs]
    if not rerun and any(i.kind == "suite" for i in inputs):
        lines += ["", "Fig. 10-13 of the paper suite were left out (`--no-rerun`): its JSON holds no traces."]
    for title, figs in sections:
        lines += ["", f"## {title}", ""]
        for f in figs:
            lines += [f"![{Path(f.file).stem}]({f.file})", "", f"*{f.caption}*", ""]
    (out / "report.md").write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
