"""``aftc warm-up``: everything compiled and cached before anything flies.

Run once after an install (``make`` runs it whenever a core file changed); each step in a
process of its own, so that each finds the kernels in the mode it needs:

1. **The core's kernels ahead of time** (:mod:`aftc_companion.research.kernel_build`, numba's
   pycc): the daemon then runs with neither numba nor llvmlite, with nothing to compile, ever.
2. **Their check**: the diagnosis's warm-up streams (both engines, every method, a confirmed
   fault each; :func:`aftc_companion.core.diagnosis.warmup.warm_up_digest`) run once with numba's
   JIT and once with the new build, its calls checked against the declared signatures
   (``aot-checked``); the build is kept only when both give the very same bytes.
3. **numba's caches** for everything that still runs on the JIT: the diagnosis (the JIT run of
   step 2), the simulated vehicle in both profiles (its step kernels, the px4 estimator), the
   scenario runner and its parallel batch kernel, the closed loop, the training's offline tracker
   and batch features.
4. **The forests' array cache** (:mod:`aftc_companion.io.forest_cache`) for the shipped models
   (or ``--models-dir``): the daemon then reads their arrays instead of parsing their graphs.

``python -m aftc_companion.research.warmup probe|fill`` are steps 2 and 3-4 as child processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["run_warmup", "probe", "fill", "main"]

_METHODS = ("ours", "paper")


def probe(models_dir: str | None = None) -> dict[str, str]:
    """The warm-up digest of each method's diagnosis, in this process's kernel mode."""
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.core.diagnosis.warmup import warm_up_digest
    from aftc_companion.io.models import load_models

    return {m: warm_up_digest(load_models(m, models_dir), DiagnoserConfig.for_method(m)) for m in _METHODS}


def fill(models_dir: str | None = None) -> dict[str, float]:
    """Run everything that uses numba's JIT once (filling its cache) and write the forests'
    array cache; seconds per part."""
    import math

    import numpy as np

    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.core.diagnosis.warmup import warm_up
    from aftc_companion.core.faults import parse_fault
    from aftc_companion.core.feature_sets import FeatureSet, compute_features
    from aftc_companion.core.tracker import TrackerConfig, track_arrays
    from aftc_companion.io.models import load_models
    from aftc_companion.research.closed_loop import run_aftc
    from sitl_shim.params import SimulationParams
    from sitl_shim.scenario import ScenarioConfig, run_batch, run_scenario
    from sitl_shim.vehicle import Vehicle

    took: dict[str, float] = {}

    def part(name: str, fn) -> None:
        t = time.perf_counter()
        fn()
        took[name] = round(time.perf_counter() - t, 2)

    models = {}

    def forests() -> None:
        for m in _METHODS:
            models[m] = load_models(m, models_dir, cache="write")

    part("forests", forests)
    part("diagnosis", lambda: [warm_up(models[m], DiagnoserConfig.for_method(m)) for m in _METHODS])

    def vehicles() -> None:
        for sim in (SimulationParams(), SimulationParams(profile="px4")):
            v = Vehicle(sim=sim, faults=[parse_fault("hard_over:2@0.01")])
            for k in range(50):
                v.sense()
                v.actuate(0.1 if k % 2 else None, v.time_s)

    part("vehicle", vehicles)
    fault = (parse_fault("hard_over:2@0.1"),)
    part("scenario", lambda: run_scenario(ScenarioConfig(duration_s=0.2, faults=fault)))
    part("batch", lambda: run_batch([ScenarioConfig(duration_s=0.2, seed=s, faults=fault) for s in range(2)]))
    part("closed_loop", lambda: run_aftc(ScenarioConfig(duration_s=0.3, faults=fault), models["ours"]))

    def offline() -> None:
        n = 2000
        t = np.arange(n) * 1e-3
        track_arrays(TrackerConfig(), 0.1 * np.sin(t), np.zeros(n), np.full(n, 0.1), np.zeros(n), np.cos(t) * 0.1, np.zeros(n))
        el = np.sin(np.arange(400.0)).reshape(2, 200) * 1e-3
        y = np.tile(0.1 + 1e-4 * np.sin(np.arange(1000.0) * math.pi / 7), (2, 1))
        compute_features(FeatureSet.WITNESS, el, y, y - 0.1)
        compute_features(FeatureSet.PAPER, el)

    part("offline", offline)
    return took


def _child(argv: list[str], mode: str, timeout_s: float = 1800.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, AFTC_KERNELS=mode)
    return subprocess.run([sys.executable, "-m", *argv], env=env, capture_output=True, text=True, timeout=timeout_s)


def _why(proc: subprocess.CompletedProcess) -> str:
    """A failed child's last line of error output."""
    return (proc.stderr.strip().splitlines() or ["no output"])[-1]


def _remove_build(directory: Path) -> None:
    from aftc_companion.io.kernels import MODULE_NAME, extension_filename

    for name in (f"{MODULE_NAME}.json", extension_filename()):  # the manifest first: no reader takes half a build
        try:
            (directory / name).unlink()
        except FileNotFoundError:
            pass


def run_warmup(args: argparse.Namespace) -> int:
    """``aftc warm-up`` from its parsed options; returns the exit code."""
    from aftc_companion.io.kernels import find_build, writable_dir

    say = print
    models_dir = getattr(args, "models_dir", None)
    extra = ["--models-dir", models_dir] if models_dir else []
    out = writable_dir()
    t0 = time.perf_counter()
    aot_ok = False
    if not getattr(args, "jit_only", False):
        t = time.perf_counter()
        r = _child(["aftc_companion.research.kernel_build", str(out)], "jit")
        if r.returncode != 0:
            say(f"kernels ahead of time: FAILED ({_why(r)}); the daemon will run numba's JIT")
        else:
            say(f"kernels ahead of time: {r.stdout.strip()} ({time.perf_counter() - t:.1f} s)")
            digests = {}
            for mode in ("jit", "aot-checked"):
                p = _child(["aftc_companion.research.warmup", "probe", *extra], mode)
                digests[mode] = json.loads(p.stdout) if p.returncode == 0 and p.stdout.strip() else None
                if digests[mode] is None:
                    say(f"  check with {mode} kernels failed: {_why(p)}")
            if digests["jit"] is not None and digests["jit"] == digests["aot-checked"]:
                aot_ok = True
                say(f"  checked: every method's warm-up streams give the same bytes as numba's JIT, every call as its signature says ({', '.join(_METHODS)})")
            else:
                _remove_build(out)
                say("  check FAILED: the build disagrees with numba's JIT (or did not run); removed, the daemon will run numba's JIT")
    t = time.perf_counter()
    r = _child(["aftc_companion.research.warmup", "fill", *extra], "jit")
    if r.returncode != 0:
        say(f"numba's caches: FAILED ({_why(r)})")
        return 1
    took = json.loads(r.stdout)
    say(f"numba's caches and the forests' arrays: {time.perf_counter() - t:.1f} s ({', '.join(f'{k} {v:g} s' for k, v in took.items())})")
    build, why = find_build()
    say(f"warm-up done in {time.perf_counter() - t0:.1f} s; the daemon's kernels: " + (f"ahead of time, in {build.directory}" if build is not None else f"numba's JIT ({why})"))
    if getattr(args, "require_aot", False) and not aot_ok:
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aftc_companion.research.warmup")
    parser.add_argument("step", choices=("probe", "fill"))
    parser.add_argument("--models-dir", default=None)
    args = parser.parse_args(argv)
    from aftc_companion.io.kernels import select

    select()  # $AFTC_KERNELS, before the first kernel module
    doc = probe(args.models_dir) if args.step == "probe" else fill(args.models_dir)
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
