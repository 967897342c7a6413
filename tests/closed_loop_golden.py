"""Runs of the golden closed-loop cases (see ``test_closed_loop_golden``); ``python -m
tests.closed_loop_golden`` rewrites the file from the current code."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from aftc_companion.core.diagnosis import DiagnoserConfig, Method
from aftc_companion.core.faults import parse_fault
from aftc_companion.research.closed_loop import run_aftc
from aftc_companion.research.holdout import holdout_config
from aftc_companion.io.models import load_models
from sitl_shim.params import ImuParams, SimulationParams
from sitl_shim.scenario import ScenarioConfig

GOLDEN_PATH = Path(__file__).parent / "data" / "closed_loop_golden.json"


def load_golden_models() -> dict:
    return {m: load_models(m) for m in Method}


def case_config(case: dict) -> ScenarioConfig:
    if case.get("holdout"):
        return holdout_config(*case["holdout"])
    scale = case.get("noise_scale", 1.0)
    imu = ImuParams(**{k: v * scale for k, v in ImuParams().model_dump().items()})
    faults = tuple(parse_fault(f) for f in case["faults"])
    return ScenarioConfig(controller="aftc", seed=case["seed"], faults=faults, sim=SimulationParams(imu=imu))


def run_case(case: dict, models: dict) -> tuple[str, list]:
    """(SHA-256 of the trace, detections JSON) of one case."""
    res = run_aftc(case_config(case), models[Method(case["method"])], DiagnoserConfig.for_method(case["method"]))
    digest = hashlib.sha256(np.ascontiguousarray(res.trace.data, dtype=np.float64).tobytes()).hexdigest()
    return digest, json.loads(json.dumps(res.detections))


def main() -> None:  # pragma: no cover - maintenance
    doc = json.loads(GOLDEN_PATH.read_text(encoding="utf-8"))
    models = load_golden_models()
    for case in doc["cases"]:
        case["trace_sha256"], case["detections"] = run_case(case, models)
    GOLDEN_PATH.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":  # pragma: no cover
    main()
