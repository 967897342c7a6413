"""Scenario runner: pure, seeded runs of the simulated vehicle (paper Sec. 4).

:func:`run_scenario` runs one scenario; :func:`run_batch` advances N of them
together as arrays (the leading axis of every kernel array), in parallel over
the machine's cores, for Monte Carlo speed. Both go through the same compiled
per-scenario loop with the same seeded inputs, so a scenario gives the same
trace, bit for bit, alone or inside any batch.

The sensing profile (``config.sim.profile``: ``paper`` or ``px4``, and
``config.sim.rate_hz``) travels in the simulation parameters; a batch may mix
profiles (it runs one kernel call per profile). Only the passive controller
(``pftc``: the LADRC firmware on its own measurement) runs here; the active controller closes the loop through the
companion's diagnoser, which lives above this package
(:mod:`aftc_companion`), and plugs in through :class:`sitl_shim.vehicle.Vehicle`'s
external-pitch hook.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sitl_shim import kernel as K
from aftc_companion.core.faults import FaultSpec
from sitl_shim.imu_events import imu_events
from sitl_shim.metrics import ScenarioMetrics, compute_metrics, step_responses
from sitl_shim.params import SimulationParams
from sitl_shim.vehicle import build_vehicle_arrays, draw_noise, fault_table, noise_width, reference_table, schedule_table, sensor_width, trace_names

__all__ = [
    "ReferenceStep",
    "GustStep",
    "ScenarioConfig",
    "Trace",
    "ScenarioResult",
    "run_scenario",
    "run_batch",
    "DEFAULT_REFERENCE",
    "merge_references",
    "scenario_metrics",
]

MAX_DURATION_S = 3600.0


class ReferenceStep(BaseModel):
    """The attitude reference takes ``pitch_rad`` (and ``roll_rad``) from ``t_s`` on."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    t_s: float = Field(ge=0, le=MAX_DURATION_S, description="Step time (s).")
    pitch_rad: float = Field(ge=-math.radians(60), le=math.radians(60), description="Reference pitch (rad), within +-60 deg.")
    roll_rad: float = Field(0.0, ge=-math.radians(60), le=math.radians(60), description="Reference roll (rad), within +-60 deg; flown by the px4 profile only (the paper's LADRC holds roll at 0).")

    def row(self) -> tuple[float, float, float]:
        """(t_s, pitch_rad, roll_rad): a row of the kernel's reference schedule."""
        return (self.t_s, self.pitch_rad, self.roll_rad)


class GustStep(BaseModel):
    """An external pitch moment of ``moment_nm`` acts from ``t_s`` on (Fig. 5b)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    t_s: float = Field(ge=0, le=MAX_DURATION_S, description="Onset time (s).")
    moment_nm: float = Field(ge=-5, le=5, description="Pitch moment disturbance (N m).")


#: Sec. 4: 10 deg, changed to 8 deg at 2 s.
DEFAULT_REFERENCE = (
    ReferenceStep(t_s=0.0, pitch_rad=math.radians(10.0)),
    ReferenceStep(t_s=2.0, pitch_rad=math.radians(8.0)),
)


class ScenarioConfig(BaseModel):
    """One simulated flight: controller, seed, schedule of references, faults and gusts."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    controller: Literal["pftc", "aftc"] = Field("pftc", description="pftc: LADRC alone; aftc: with the companion's diagnoser and compensation.")
    seed: int = Field(0, ge=0, lt=2**63, description="Seed of the model perturbation and the sensor noise.")
    duration_s: float = Field(3.0, gt=0, le=MAX_DURATION_S, description="Run length (s). Paper Sec. 4: 3 s.")
    reference: tuple[ReferenceStep, ...] = Field(DEFAULT_REFERENCE, description="Attitude reference steps (pitch; roll in the px4 profile).")
    faults: tuple[FaultSpec, ...] = Field((), description="Pitch-sensor faults, in any order.")
    gusts: tuple[GustStep, ...] = Field((), description="Pitch moment disturbance steps.")
    sim: SimulationParams = Field(default_factory=SimulationParams, description="Vehicle, IMU and firmware parameters.")

    @model_validator(mode="after")
    def _check(self) -> ScenarioConfig:
        if len(self.faults) > 16:
            raise ValueError("faults: at most 16 per scenario")
        if self.sim.profile != "px4" and any(r.roll_rad != 0.0 for r in self.reference):
            raise ValueError("reference: roll steps need profile='px4' (the paper profile's LADRC holds roll at 0)")
        return self

    @property
    def n_steps(self) -> int:
        """Number of firmware steps in the run."""
        return int(round(self.duration_s / self.sim.firmware.dt_s))

    @property
    def profile(self) -> str:
        """The sensing profile of the run (``sim.profile``)."""
        return self.sim.profile

    @property
    def rate_hz(self) -> float:
        """Rate of the published samples (``sim.stream_rate_hz``, Hz)."""
        return self.sim.stream_rate_hz


@dataclass(frozen=True)
class Trace:
    """Per-step record of a run: ``data[k, j]`` is channel ``names[j]`` at step k.

    The paper profile's names are :data:`sitl_shim.kernel.TRACE_NAMES`; a px4 trace appends
    :data:`sitl_shim.kernel.TRACE_NAMES_PX4`'s (give ``names``, or
    :func:`sitl_shim.vehicle.trace_names` of the parameters).
    """

    data: np.ndarray
    names: tuple[str, ...] = K.TRACE_NAMES

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.shape[1] != len(self.names):
            raise ValueError(f"a trace of {len(self.names)} channels needs (steps, {len(self.names)}) data, got {self.data.shape}")

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self.names.index(name)]

    @property
    def published(self) -> np.ndarray:
        """Boolean mask of the steps that published a sample (all of them in the paper profile)."""
        if "published" in self.names:
            return self["published"] != 0.0
        return np.ones(self.data.shape[0], dtype=bool)

    def save(self, path: str | Path) -> None:
        """Write as CSV (header of channel names) or, for a ``.npz`` path, as NumPy arrays."""
        path = Path(path)
        if path.suffix == ".npz":
            np.savez_compressed(path, **{n: self.data[:, i] for i, n in enumerate(self.names)})
        else:
            np.savetxt(path, self.data, delimiter=",", header=",".join(self.names), comments="", fmt="%.9g")


@dataclass
class ScenarioResult:
    """Traces, metrics and (for aftc) confirmed diagnoses of one run.

    ``metrics`` are computed from the trace when first read (a Monte Carlo
    batch that only needs traces does not pay for them).
    """

    config: ScenarioConfig
    trace: Trace
    detections: list[dict] = field(default_factory=list)
    factors: np.ndarray | None = None
    #: changes a companion confirmed but found too small to report, one dict each (its Observation's JSON)
    unreported: list[dict] = field(default_factory=list)

    @functools.cached_property
    def metrics(self) -> ScenarioMetrics:
        return scenario_metrics(self.config, self.trace)

    def to_json(self) -> dict:
        """The ``aftc simulate --json`` document."""
        return {
            "controller": self.config.controller,
            "profile": self.config.sim.profile,
            "rate_hz": self.config.sim.stream_rate_hz,
            "seed": self.config.seed,
            "duration_s": self.config.duration_s,
            "faults": [f.to_json() for f in sorted(self.config.faults, key=lambda f: f.t_s)],
            "reference": [_reference_json(r) for r in self.config.reference],
            "gusts": [{"t_s": g.t_s, "moment_nm": g.moment_nm} for g in self.config.gusts],
            "detections": list(self.detections),
            "unreported": list(self.unreported),
            "metrics": self.metrics.to_json(),
            **self._px4_json(),
        }

    def _px4_json(self) -> dict:
        """The px4 profile's IMUs and what their selection did (the paper profile's document has neither)."""
        if self.config.sim.profile != "px4":
            return {}
        tr = self.trace
        first_fault = min((f.t_s for f in self.config.faults), default=math.inf)
        responses = step_responses(tr["time_s"], {"pitch": tr["pitch_true_rad"], "roll": tr["roll_true_rad"]}, {"pitch": tr["reference_rad"], "roll": tr["reference_roll_rad"]}, first_fault)
        return {"imus": self.config.sim.imu_count, "imu_events": [e.to_json() for e in imu_events(tr.names, tr.data)], "responses": responses}


def merge_references(pitch: Sequence[tuple[float, float]], roll: Sequence[tuple[float, float]]) -> tuple[ReferenceStep, ...]:
    """One schedule of attitude steps from a pitch and a roll schedule, (t_s, rad) each.

    A step at every time either schedule changes, holding the other's value in force (0 before
    its first step).
    """
    def held(steps, t):
        value = 0.0
        for ts, v in sorted(steps):
            if ts <= t:
                value = v
        return value

    times = sorted({t for t, _ in pitch} | {t for t, _ in roll})
    return tuple(ReferenceStep(t_s=t, pitch_rad=held(pitch, t), roll_rad=held(roll, t)) for t in times)


def _reference_json(r: ReferenceStep) -> dict:
    """A reference step in the JSON: ``roll_deg`` only where a roll is commanded (the paper's documents stay as they were)."""
    doc = {"t_s": r.t_s, "pitch_deg": math.degrees(r.pitch_rad)}
    if r.roll_rad != 0.0:
        doc["roll_deg"] = math.degrees(r.roll_rad)
    return doc


def scenario_metrics(config: ScenarioConfig, trace: Trace) -> ScenarioMetrics:
    """Metrics of a finished run of ``config``."""
    d = trace.data
    return compute_metrics(
        d[:, K.T_TIME],
        d[:, K.T_PITCH_TRUE],
        d[:, K.T_REF],
        d[:, K.T_REF_TD],
        [(r.t_s, r.pitch_rad) for r in config.reference],
        [f.t_s for f in config.faults],
        config.sim.firmware.dt_s,
    )


def _require_pftc(configs: Sequence[ScenarioConfig]) -> None:
    for c in configs:
        if c.controller != "pftc":
            raise ValueError(
                "sitl_shim runs the passive controller only; run controller='aftc' through "
                "aftc_companion (which closes the loop with the diagnoser)"
            )


def run_batch(configs: Sequence[ScenarioConfig]) -> list[ScenarioResult]:
    """Run N passive-controller scenarios together; same results as one by one.

    All scenarios must share one step count (duration and dt). Scenarios of different
    profiles (and px4 vehicles with different numbers of IMUs) run as separate kernel calls (their arrays differ in width); the results come
    back in the order of ``configs``.
    """
    configs = list(configs)
    if not configs:
        return []
    _require_pftc(configs)
    n_steps = configs[0].n_steps
    if any(c.n_steps != n_steps for c in configs):
        raise ValueError("run_batch: every scenario must have the same number of steps")
    results: list[ScenarioResult | None] = [None] * len(configs)
    for group in dict.fromkeys((c.sim.profile, noise_width(c.sim)) for c in configs):
        index = [i for i, c in enumerate(configs) if (c.sim.profile, noise_width(c.sim)) == group]
        for i, res in zip(index, _run_group([configs[i] for i in index], n_steps), strict=True):
            results[i] = res
    return results  # type: ignore[return-value]


def _run_group(configs: list[ScenarioConfig], n_steps: int) -> list[ScenarioResult]:
    """Run scenarios of one profile in one kernel call."""
    n = len(configs)
    sim0 = configs[0].sim
    names = trace_names(sim0)
    width = noise_width(sim0)
    px4 = sim0.profile == "px4"
    n_faults = max(1, max(len(c.faults) for c in configs))
    n_refs_max = max(1, max(len(c.reference) for c in configs))
    n_gusts_max = max(1, max(len(c.gusts) for c in configs))
    x = np.empty((n, K.N_X))
    fw = np.empty((n, K.N_FW))
    sens = np.empty((n, sensor_width(sim0)))
    p = np.empty((n, K.N_PARAMS))
    faults = np.empty((n, n_faults, K.N_F))
    fault_state = np.full((n, n_faults), np.nan)
    refs = np.empty((n, n_refs_max, 3))
    gusts = np.empty((n, n_gusts_max, 2))
    n_refs = np.empty(n, dtype=np.int64)
    n_gusts = np.empty(n, dtype=np.int64)
    noise = np.empty((n, n_steps, width), dtype=np.float32)
    published = np.zeros((n, n_steps if px4 else 1), dtype=np.uint8)
    factors = []
    noise_rngs = []
    for i, c in enumerate(configs):
        arr = build_vehicle_arrays(c.sim, c.seed)
        noise_rngs.append(arr.noise_rng)
        x[i], fw[i], sens[i], p[i] = arr.x, arr.fw, arr.sens, arr.p
        factors.append(arr.factors)
        faults[i] = fault_table(c.faults, c.sim.firmware.dt_s, rows=n_faults, imus=c.sim.imu_count)
        refs[i] = reference_table(c.sim, [r.row() for r in c.reference], rows=n_refs_max)
        gusts[i] = schedule_table([(g.t_s, g.moment_nm) for g in c.gusts], rows=n_gusts_max)
        n_refs[i] = len(c.reference)
        n_gusts[i] = len(c.gusts)
        if arr.schedule is not None:
            published[i] = arr.schedule.flags(0, n_steps)
    # the draws release the GIL: fill the per-scenario noise on every core
    with ThreadPoolExecutor(max_workers=min(n, os.cpu_count() or 1)) as pool:
        list(pool.map(lambda i: draw_noise(noise_rngs[i], n_steps, out=noise[i], width=width), range(n)))
    trace = np.empty((n, n_steps, len(names)))
    if n == 1:
        K.run_one(x[0], fw[0], sens[0], p[0], faults[0], fault_state[0], refs[0], n_refs[0], gusts[0], n_gusts[0], noise[0], published[0], trace[0])
    else:
        K.run_batch_kernel(x, fw, sens, p, faults, fault_state, refs, n_refs, gusts, n_gusts, noise, published, trace)
    return [ScenarioResult(config=c, trace=Trace(trace[i], names), factors=factors[i]) for i, c in enumerate(configs)]


def run_scenario(config: ScenarioConfig) -> ScenarioResult:
    """Run one passive-controller scenario (pure: same config, same result)."""
    return run_batch([config])[0]
