"""Training data and forests (paper Sec. 3.2.1, Table 2), seeded and reproducible.

An edge module: it needs the simulator. Data come from passive-controller
runs of :mod:`sitl_shim` (the diagnoser must recognise a fault before any
compensation acts), tracked sample by sample by the same
:func:`~aftc_companion.core.tracker.track_arrays` arithmetic the online tracker
uses, cut into windows ending on the online decision grid (window i ends at
sample 199 + 20 i), and turned into features by
:func:`~aftc_companion.core.feature_sets.compute_features`.

Two recipes:

``paper`` (the reproduction)
    Table 2: faults injected at 1.5 s on the Sec. 4 reference, 500 windows
    per class at 2 deg hard-over, 10 deg stuck, gain 0.94 and 40 deg outlier,
    windows every 0.02 s from the onset for 0.2 s (normal windows from
    fault-free runs at the same times); classifier 500 trees, max_features 8;
    identifiers on 9 windows per size, 136 trees (m = 12) for the hard-over
    bias and 92 trees (m = 12) for the gain.
``witness`` (ours)
    Coverage the paper lacks: fault times anywhere in the flight (also during
    a reference change), random references and gusts, both bias signs, the
    whole size ranges and beyond their bounds, stuck at theta(t_f) or at a
    value, outliers of both signs; windows whose onset lies up to 0.3 s back.
    Training seeds are drawn from a range (>= 10**6) disjoint from the
    evaluation seeds (< 10**6).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aftc_companion.core.faults import FaultSpec
from sitl_shim.kernel import T_GYRO_Y, T_GYRO_Z, T_PITCH_MEAS, T_REF, T_ROLL_MEAS, T_U_APPLIED
from sitl_shim.params import ImuParams, SimulationParams
from sitl_shim.scenario import DEFAULT_REFERENCE, GustStep, ReferenceStep, ScenarioConfig, run_batch
from sitl_shim.vehicle import onset_step

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.feature_sets import HISTORY_SAMPLES, FeatureSet, compute_features, feature_names
from aftc_companion.core.tracker import TrackerConfig, TrackerOutput, track_arrays

__all__ = [
    "WINDOW",
    "HOP",
    "TRAIN_SEED_BASE",
    "Dataset",
    "track_trace",
    "features_at",
    "paper_datasets",
    "witness_dataset",
    "fit_classifier",
    "fit_regressor",
    "default_training_config",
    "load_training_config",
    "progress_bar",
    "train_default_models",
]

WINDOW = 200  # 0.2 s at 1 kHz
HOP = 20  # 0.02 s
TRAIN_SEED_BASE = 10**6  # training seeds start here; evaluation uses seeds below
DEG = math.pi / 180.0


@dataclass
class Dataset:
    """Feature rows, labels (class or size) and where each row came from."""

    X: np.ndarray
    y: np.ndarray
    feature_names: tuple[str, ...]
    meta: dict

    def __len__(self) -> int:
        return self.X.shape[0]


def track_trace(trace_data: np.ndarray, config: TrackerConfig | None = None) -> np.ndarray:
    """Tracker outputs (n, N_OUT) over a whole trace (as the online tracker would see it)."""
    d = trace_data
    return track_arrays(config or TrackerConfig(), d[:, T_PITCH_MEAS], d[:, T_U_APPLIED], d[:, T_REF], d[:, T_ROLL_MEAS], d[:, T_GYRO_Y], d[:, T_GYRO_Z])


def window_ends(n_steps: int) -> np.ndarray:
    """Sample indices where online decisions happen (window i ends at 199 + 20 i)."""
    return np.arange(WINDOW - 1, n_steps, HOP)


def features_at(feature_set: FeatureSet, trace_data: np.ndarray, tracked: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Feature rows of the windows ending at sample indices ``ends``.

    Histories before the first sample are padded as the online diagnoser pads
    them: y with its first value, nu with zero.
    """
    ends = np.asarray(ends, dtype=np.int64)
    if ends.size == 0:
        return np.empty((0, len(feature_names(feature_set))))
    el = tracked[:, TrackerOutput.EL]
    el_w = np.lib.stride_tricks.sliding_window_view(el, WINDOW)[ends - (WINDOW - 1)]
    if FeatureSet(feature_set) is FeatureSet.PAPER:
        return compute_features(feature_set, el_w)
    pad = HISTORY_SAMPLES - 1
    y = trace_data[:, T_PITCH_MEAS]
    yp = np.concatenate([np.full(pad, y[0]), y])
    nup = np.concatenate([np.zeros(pad), tracked[:, TrackerOutput.NU]])
    yh = np.lib.stride_tricks.sliding_window_view(yp, HISTORY_SAMPLES)[ends]
    nh = np.lib.stride_tricks.sliding_window_view(nup, HISTORY_SAMPLES)[ends]
    return compute_features(feature_set, el_w, yh, nh)


#: Scenarios per simulator call (``run_batch`` gives each the same result in any batch).
BATCH = 64


def progress_bar(total: int, desc: str, progress: bool | None, unit: str = "run"):
    """A tqdm bar (counts, rate, time left) on stderr; ``progress`` None: only on a terminal."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=None if progress is None else not progress, leave=True, dynamic_ncols=True)


def _feature_batch(job: tuple) -> list[np.ndarray]:
    """One batch of runs of one length: ``(feature_set, [(config, ends), ...])`` -> the feature
    rows of each run's windows ending at ``ends`` (a job for :func:`~aftc_companion.research.jobs.run_jobs`:
    it ships configs and sample indices out and feature rows back, never the traces)."""
    feature_set, items = job
    out = []
    for (cfg, ends), res in zip(items, run_batch([c for c, _ in items]), strict=True):
        data = res.trace.data
        if data.shape[0] != cfg.n_steps:  # the ends were computed from the config's length
            raise RuntimeError(f"run of seed {cfg.seed}: {data.shape[0]} steps, its config says {cfg.n_steps}")
        out.append(features_at(feature_set, data, track_trace(data), ends))
    return out


def _rows_at(feature_set, configs: Sequence[ScenarioConfig], ends: Sequence[np.ndarray], bar=None, executor=None) -> list[np.ndarray]:
    """Feature rows of each config's windows ending at its ``ends``, the runs batched by length,
    ``BATCH`` at a time, through ``executor`` (``executor(fn, jobs, on_result)``, e.g. a
    :func:`~aftc_companion.research.jobs.run_jobs` partial; None: in this process). ``bar``
    (a tqdm bar) counts the runs. The rows do not depend on the executor: every run's noise
    comes from its own seed and ``run_batch`` gives each the same result in any batch."""
    by_len: dict[int, list[int]] = {}
    for i, c in enumerate(configs):
        by_len.setdefault(c.n_steps, []).append(i)
    index = [idx_all[k : k + BATCH] for idx_all in by_len.values() for k in range(0, len(idx_all), BATCH)]
    jobs = [(FeatureSet(feature_set), [(configs[i], np.asarray(ends[i], dtype=np.int64)) for i in idx]) for idx in index]

    def counted(rows):
        if bar is not None:
            bar.update(len(rows))

    if executor is None:
        results = []
        for job in jobs:
            results.append(_feature_batch(job))
            counted(results[-1])
    else:
        results = executor(_feature_batch, jobs, on_result=counted)
    out: list = [None] * len(configs)
    for idx, rows in zip(index, results, strict=True):
        for i, r in zip(idx, rows, strict=True):
            out[i] = r
    return out


def _labelled_rows(feature_set, configs, *, onset_span: int, normal_ends_range: tuple[float, float] | None = None, normal_per_run: int | None = None, early_extra: int = 0, seed: int = 0, bar=None, executor=None):
    """Rows and class labels: windows ending before the first onset are normal,
    up to ``onset_span`` samples after it the fault's class, later ones dropped.
    ``normal_per_run`` keeps that many normal windows of a fault-free run (seeded choice);
    ``early_extra`` adds that many windows per fault run ending 1-40 samples after the
    onset, off the grid, since the first decisions after an onset matter most. Which windows
    a run gives depends on its config alone, so they are chosen here, in config order, before
    any run is flown (the runs may fly elsewhere: ``executor``, see :func:`_rows_at`)."""
    rng = np.random.default_rng(seed)
    ends_all, labels = [], []
    for cfg in configs:
        n_steps = cfg.n_steps
        ends = window_ends(n_steps)
        if cfg.faults:
            f = min(cfg.faults, key=lambda f: f.t_s)
            k_f = onset_step(f.t_s, cfg.sim.firmware.dt_s)
            fault_ends = ends[(ends >= k_f) & (ends < k_f + onset_span)]
            if early_extra:
                extra = k_f + rng.choice(np.arange(1, 41), size=early_extra, replace=False)
                fault_ends = np.union1d(fault_ends, extra[extra < n_steps])
            ends_all.append(fault_ends)
            labels.append(np.full(fault_ends.size, int(f.kind)))
        else:
            sel = ends
            if normal_ends_range is not None:
                lo, hi = (round(t / cfg.sim.firmware.dt_s) for t in normal_ends_range)
                sel = ends[(ends >= lo) & (ends < hi)]
            if normal_per_run is not None and sel.size > normal_per_run:
                sel = np.sort(rng.choice(sel, size=normal_per_run, replace=False))
            ends_all.append(sel)
            labels.append(np.zeros(sel.size, dtype=int))
    return np.concatenate(_rows_at(feature_set, configs, ends_all, bar, executor)), np.concatenate(labels)


# --- the paper's recipe (Table 2) ------------------------------------------------

PAPER_CLASS_FAULTS = {
    FaultKind.HARD_OVER: ("hard_over", 2.0),
    FaultKind.STUCK: ("stuck", 10.0),
    FaultKind.SLOW_VARYING: ("slow_varying", 0.94),
    FaultKind.OUTLIER: ("outlier", 40.0),
}
PAPER_HARD_OVER_SIZES = (1.275, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)
PAPER_GAIN_SIZES = (0.90, 0.95, 1.05, 1.10)  # Table 2 prints {1.1, 1.0, 0.95, 0.9}; 1.0 is no fault
PAPER_FAULT_T_S = 1.5
PAPER_PER_CLASS = 500
PAPER_PER_SIZE = 9


def paper_datasets(seed: int = 0, progress: bool | None = False, executor=None) -> dict[str, Dataset]:
    """Training sets of Table 2: classifier, hard-over identifier, gain identifier
    (``progress``: a bar of the simulated runs, see :func:`progress_bar`; ``executor``: where
    the runs fly, see :func:`_rows_at`)."""
    rng = np.random.default_rng(seed)
    windows_per_run = WINDOW // HOP  # onset to onset + t_w
    runs = -(-PAPER_PER_CLASS // windows_per_run)

    def seeds(n):
        return [int(s) for s in TRAIN_SEED_BASE + rng.choice(10**6, size=n, replace=False)]

    configs = [ScenarioConfig(seed=s) for s in seeds(runs)]
    for kind, (label, size) in PAPER_CLASS_FAULTS.items():
        configs += [ScenarioConfig(seed=s, faults=(FaultSpec.from_display(label, size, PAPER_FAULT_T_S),)) for s in seeds(runs)]
    t0 = PAPER_FAULT_T_S
    n_runs = len(configs) + 3 * (len(PAPER_HARD_OVER_SIZES) + len(PAPER_GAIN_SIZES))
    with progress_bar(n_runs, "paper data", progress) as bar:
        return _paper_datasets(rng, seeds, configs, t0, bar, executor)


def _paper_datasets(rng, seeds, configs, t0, bar, executor) -> dict[str, Dataset]:
    X, y = _labelled_rows(FeatureSet.PAPER, configs, onset_span=WINDOW, normal_ends_range=(t0, t0 + WINDOW * 1e-3), bar=bar, executor=executor)
    names = feature_names(FeatureSet.PAPER)
    out = {"classifier": Dataset(X, y, names, {"per_class": PAPER_PER_CLASS, "fault_t_s": t0, "sizes": {k.label: v[1] for k, v in PAPER_CLASS_FAULTS.items()}})}
    for name, label, sizes in (("hard_over", "hard_over", PAPER_HARD_OVER_SIZES), ("slow_varying", "slow_varying", PAPER_GAIN_SIZES)):
        cfgs, targets = [], []
        for size in sizes:
            for s in seeds(3):
                cfgs.append(ScenarioConfig(seed=s, faults=(FaultSpec.from_display(label, size, t0),)))
                targets.append(size)
        ends_all, ys = [], []
        for cfg, size in zip(cfgs, targets, strict=True):
            k_f = onset_step(t0, cfg.sim.firmware.dt_s)
            ends = window_ends(cfg.n_steps)
            ends_all.append(ends[ends >= k_f][:3])  # 3 windows per seed, 9 per size
            ys.append(np.full(ends_all[-1].size, size))
        rows = _rows_at(FeatureSet.PAPER, cfgs, ends_all, bar, executor)
        out[name] = Dataset(np.concatenate(rows), np.concatenate(ys), names, {"sizes": list(sizes), "per_size": PAPER_PER_SIZE, "fault_t_s": t0})
    return out


# --- our recipe -------------------------------------------------------------------


def _random_reference(rng: np.random.Generator, duration_s: float, min_abs_deg: float = 0.0) -> tuple[ReferenceStep, ...]:
    if rng.random() < 0.5:
        return DEFAULT_REFERENCE
    while True:
        r1, r2 = rng.uniform(-15, 15, size=2)
        if min(abs(r1), abs(r2)) >= min_abs_deg:
            break
    t2 = rng.uniform(1.0, duration_s - 0.3)
    return (ReferenceStep(t_s=0.0, pitch_rad=r1 * DEG), ReferenceStep(t_s=t2, pitch_rad=r2 * DEG))


def _random_fault(rng: np.random.Generator, kind: FaultKind, t_s: float) -> FaultSpec:
    sign = 1.0 if rng.random() < 0.5 else -1.0
    if kind is FaultKind.HARD_OVER:
        return FaultSpec.from_display(kind, sign * rng.uniform(1.2, 6.0), t_s)
    if kind is FaultKind.SLOW_VARYING:
        gain = rng.uniform(0.895, 0.975) if sign < 0 else rng.uniform(1.035, 1.105)
        return FaultSpec.from_display(kind, gain, t_s)
    if kind is FaultKind.STUCK:
        return FaultSpec.from_display(kind, None if rng.random() < 0.7 else rng.uniform(-20, 20), t_s)
    return FaultSpec.from_display(kind, sign * rng.uniform(8.0, 60.0), t_s)


def witness_dataset(runs_per_class: int = 300, normal_runs: int = 400, seed: int = 0, onset_span: int = 300, duration_s: float = 3.0, normal_per_run: int = 40, early_extra: int = 3, noise_scales: tuple[float, float] = (0.4, 3.0), nominal_noise_share: float = 0.5, progress: bool | None = False, executor=None) -> Dataset:
    """Our classifier's training set (see the module docstring; ``executor``: where the runs
    fly, see :func:`_rows_at`).

    A share ``1 - nominal_noise_share`` of the runs scale every IMU noise figure by a
    log-uniform factor in ``noise_scales``: a real sensor is not the paper's 0.0045 rad,
    and a forest that saw one noise level reads any other as a fault.
    """
    rng = np.random.default_rng(seed)
    used: set[int] = set()
    base_imu = SimulationParams().imu

    def sim() -> SimulationParams:
        if rng.random() < nominal_noise_share:
            return SimulationParams()
        scale = float(np.exp(rng.uniform(math.log(noise_scales[0]), math.log(noise_scales[1]))))
        return SimulationParams(imu=ImuParams(**{k: v * scale for k, v in base_imu.model_dump().items()}))

    def new_seed() -> int:
        while True:
            s = TRAIN_SEED_BASE + int(rng.integers(10**9))
            if s not in used:
                used.add(s)
                return s

    def gusts():
        if rng.random() < 0.3:
            return (GustStep(t_s=float(rng.uniform(0.3, duration_s)), moment_nm=float(rng.uniform(-0.02, 0.02))),)
        return ()

    configs = [ScenarioConfig(seed=new_seed(), duration_s=duration_s, reference=_random_reference(rng, duration_s), gusts=gusts(), sim=sim()) for _ in range(normal_runs)]
    for kind in (FaultKind.HARD_OVER, FaultKind.STUCK, FaultKind.SLOW_VARYING, FaultKind.OUTLIER):
        for _ in range(runs_per_class):
            t_f = float(rng.uniform(0.5, duration_s - 0.35))
            ref = _random_reference(rng, duration_s, min_abs_deg=4.0 if kind is FaultKind.SLOW_VARYING else 0.0)
            configs.append(ScenarioConfig(seed=new_seed(), duration_s=duration_s, reference=ref, gusts=gusts(), faults=(_random_fault(rng, kind, t_f),), sim=sim()))
    with progress_bar(len(configs), "witness data", progress) as bar:
        X, y = _labelled_rows(FeatureSet.WITNESS, configs, onset_span=onset_span, normal_per_run=normal_per_run, early_extra=early_extra, seed=seed, bar=bar, executor=executor)
    meta = {"noise_scales": list(noise_scales), "nominal_noise_share": nominal_noise_share, "runs_per_class": runs_per_class, "normal_runs": normal_runs, "normal_windows_per_run": normal_per_run, "early_extra_windows_per_run": early_extra, "onset_span_samples": onset_span, "seed": seed, "duration_s": duration_s}
    return Dataset(X, y, feature_names(FeatureSet.WITNESS), meta)


# --- fitting and export ------------------------------------------------------------


def _fit_forest(forest, X: np.ndarray, y: np.ndarray, bar=None, chunks: int = 20):
    """Fit ``forest`` (oob_score and n_estimators set) growing it by warm start in about
    ``chunks`` steps, so a bar can count the trees. sklearn draws every tree's seed from
    ``random_state`` in order, so the trees equal one call's (a test holds the bytes equal);
    the OOB score is computed once, over all trees."""
    n_total, oob = forest.n_estimators, forest.oob_score
    step = max(1, -(-n_total // chunks))
    forest.set_params(warm_start=True, oob_score=False)
    for n in [*range(step, n_total, step), n_total]:
        forest.set_params(n_estimators=n, oob_score=oob and n == n_total)
        forest.fit(X, y)
        if bar is not None:
            bar.n = n
            bar.refresh()
    forest.set_params(warm_start=False)
    return forest


def fit_classifier(ds: Dataset, n_estimators: int = 500, max_features: int = 8, seed: int = 0, n_jobs: int = 2, min_samples_leaf: int = 1, bar=None):
    from sklearn.ensemble import RandomForestClassifier

    clf = RandomForestClassifier(n_estimators=n_estimators, max_features=max_features, min_samples_leaf=min_samples_leaf, oob_score=True, random_state=seed, n_jobs=n_jobs)
    return _fit_forest(clf, ds.X, ds.y, bar)


def fit_regressor(ds: Dataset, n_estimators: int, max_features: int, seed: int = 0, n_jobs: int = 2, min_samples_leaf: int = 1, bar=None):
    from sklearn.ensemble import RandomForestRegressor

    reg = RandomForestRegressor(n_estimators=n_estimators, max_features=max_features, min_samples_leaf=min_samples_leaf, oob_score=True, random_state=seed, n_jobs=n_jobs)
    return _fit_forest(reg, ds.X, ds.y, bar)


#: Where ``aftc train`` reads its configuration by default: beside the shipped models.
TRAINING_CONFIG = "training.toml"


def default_training_config() -> Path:
    """The committed configuration the shipped models are built from (``models/training.toml``)."""
    from importlib import resources

    return Path(str(resources.files("aftc_companion.models"))) / TRAINING_CONFIG


def _training_config_model():
    from datetime import datetime
    from typing import Literal

    from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, model_validator

    class ModelSpec(BaseModel):
        model_config = ConfigDict(extra="forbid")
        name: Literal["paper_classifier", "paper_hard_over", "paper_slow_varying", "witness_classifier"]
        task: Literal["classifier", "regressor"]
        n_estimators: int = Field(ge=1, le=100_000)
        max_features: int = Field(ge=1)
        min_samples_leaf: int = Field(1, ge=1)

    class WitnessRecipe(BaseModel):
        model_config = ConfigDict(extra="forbid")
        runs_per_class: int = Field(300, ge=1)
        normal_runs: int = Field(400, ge=1)
        onset_span: int = Field(300, ge=1)
        duration_s: float = Field(3.0, gt=1.0)
        normal_per_run: int = Field(40, ge=1)
        early_extra: int = Field(3, ge=0, le=40)
        noise_scales: tuple[float, float] = (0.4, 3.0)
        nominal_noise_share: float = Field(0.5, ge=0, le=1)

    class TrainingConfig(BaseModel):
        """``models/training.toml``: see that file's comments."""

        model_config = ConfigDict(extra="forbid")
        seed: int = Field(0, ge=0, le=2**31 - 1)
        n_jobs: int = Field(2, ge=1, le=64)
        created_utc: AwareDatetime | None = None
        witness: WitnessRecipe = WitnessRecipe()
        models: tuple[ModelSpec, ...]

        @model_validator(mode="after")
        def _check(self):
            names = [m.name for m in self.models]
            if len(set(names)) != len(names) or not names:
                raise ValueError("models: each name once, at least one")
            for m in self.models:
                want = "regressor" if m.name in ("paper_hard_over", "paper_slow_varying") else "classifier"
                if m.task != want:
                    raise ValueError(f"models: {m.name} is a {want}")
            return self

        def stamp(self, environ=None) -> datetime | None:
            """The manifests' created_utc: $SOURCE_DATE_EPOCH, else the file's, else None (now)."""
            import os
            from datetime import timezone

            env = (os.environ if environ is None else environ).get("SOURCE_DATE_EPOCH")
            if env:
                return datetime.fromtimestamp(int(env), timezone.utc)
            return self.created_utc

    return TrainingConfig


def load_training_config(path: str | Path | None = None, **overrides):
    """The training configuration from TOML (default :func:`default_training_config`);
    ValueError with one line naming the key."""
    from pydantic import ValidationError

    from aftc_companion.io.tomlfile import read_toml, validation_line

    path = Path(path) if path is not None else default_training_config()
    values = read_toml(path, str(path))
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return _training_config_model()(**values)
    except ValidationError as exc:
        raise ValueError(f"{path}: {validation_line(exc)}") from None


def train_default_models(directory: str | Path, config=None, *, seed: int | None = None, log=print, only: Sequence[str] | None = None, progress: bool | None = False, workers: int = 1, scheduler: str | None = None) -> dict:
    """Train and save the models of ``config`` (a :func:`load_training_config` result; default
    the committed ``models/training.toml``), or those named in ``only``; ``seed`` overrides the
    file's. ``progress``: tqdm bars on stderr (None: only on a terminal). Returns a summary.

    The training data's simulated runs fly in this process (``workers`` 1), on a local pool of
    ``workers`` processes, or on the Dask cluster at ``scheduler``, in batches of ``BATCH``
    runs through :func:`~aftc_companion.research.jobs.run_jobs`; the same bytes on any of
    them. The forests are fitted and compiled here (``n_jobs`` threads of the configuration)."""
    import functools

    from aftc_companion.research.forest_compiler import save_forest
    from aftc_companion.research.jobs import run_jobs

    executor = None if workers <= 1 and scheduler is None else functools.partial(run_jobs, workers=workers, scheduler=scheduler, models=False)

    cfg = load_training_config() if config is None else config
    if seed is not None:
        cfg = cfg.model_copy(update={"seed": seed})
    seed = cfg.seed
    stamp = cfg.stamp()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    summary = {}
    specs = [s for s in cfg.models if only is None or s.name in only]
    data: dict[str, Dataset] = {}
    if any(s.name.startswith("paper_") for s in specs):
        t = time.perf_counter()
        paper = paper_datasets(seed, progress=progress, executor=executor)
        data |= {"paper_classifier": paper["classifier"], "paper_hard_over": paper["hard_over"], "paper_slow_varying": paper["slow_varying"]}
        log(f"paper datasets: {', '.join(f'{k} {len(v)} rows' for k, v in paper.items())} ({time.perf_counter() - t:.1f} s)")
    if any(s.name == "witness_classifier" for s in specs):
        t = time.perf_counter()
        data["witness_classifier"] = wit = witness_dataset(seed=seed, progress=progress, executor=executor, **cfg.witness.model_dump())
        log(f"witness dataset: {len(wit)} rows, classes {np.bincount(wit.y).tolist()} ({time.perf_counter() - t:.1f} s)")
    for spec in specs:
        name, task, n, m, leaf = spec.name, spec.task, spec.n_estimators, spec.max_features, spec.min_samples_leaf
        ds = data[name]
        t = time.perf_counter()
        with progress_bar(n, f"{name} fit", progress, unit="tree") as bar:
            fit = fit_classifier if task == "classifier" else fit_regressor
            model = fit(ds, n, m, seed, n_jobs=cfg.n_jobs, min_samples_leaf=leaf, bar=bar)
        t_fit = time.perf_counter() - t
        oob = float(1.0 - model.oob_score_) if task == "classifier" else float(np.mean((model.oob_prediction_ - ds.y) ** 2))
        training = {"seed": seed, "rows": len(ds), "n_estimators": n, "max_features": m, "min_samples_leaf": leaf, "sample_rate_hz": 1000.0, "oob_error" if task == "classifier" else "oob_mse": oob, **ds.meta}
        t = time.perf_counter()
        with progress_bar(1, f"{name} compile", progress, unit="model") as bar:
            save_forest(directory, name, model, feature_names=list(ds.feature_names), classes=[int(c) for c in model.classes_] if task == "classifier" else None, training=training, compress=True, created_utc=stamp)
            bar.update(1)
        summary[name] = training
        size = (directory / f"{name}.onnx.gz").stat().st_size
        log(f"{name}: {task}, {n} trees, m={m}, min leaf {leaf}, rows {len(ds)}, OOB {'error' if task == 'classifier' else 'MSE'} {oob:.4g}, {size / 1024:.0f} KiB gzip (fit {t_fit:.1f} s, compile {time.perf_counter() - t:.1f} s)")
    return summary
