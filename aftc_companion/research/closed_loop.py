"""The active controller in process: the shim's vehicle with the companion in the loop.

An edge module (it needs the simulator). Each firmware step: sense, hand the
companion the sample at MAVLink precision (:func:`quantize_sample`), feed its
theta_AFTC back through the external-pitch hook at the precision the ODOMETRY
quaternion carries (:func:`correction_roundtrip`), actuate. The MAVLink
lockstep run does the very same arithmetic over UDP.
"""

from __future__ import annotations

import numpy as np

from sitl_shim import kernel as K
from sitl_shim.scenario import ScenarioConfig, ScenarioResult, Trace
from sitl_shim.vehicle import Vehicle

from aftc_companion.core.diagnosis import Diagnoser, DiagnoserConfig, DiagnoserModels
from aftc_companion.core.samples import correction_roundtrip, quantize_sample

__all__ = ["run_aftc"]


def run_aftc(config: ScenarioConfig, models: DiagnoserModels, diagnoser_config: DiagnoserConfig | None = None) -> ScenarioResult:
    """Run ``config`` with the diagnoser closing the loop (controller 'aftc')."""
    veh = Vehicle(config.sim, seed=config.seed, reference=[(r.t_s, r.pitch_rad) for r in config.reference], faults=config.faults, gusts=[(g.t_s, g.moment_nm) for g in config.gusts])
    diag = Diagnoser(models, diagnoser_config)
    n = config.n_steps
    rows = np.empty((n, K.N_TRACE))
    for k in range(n):
        veh.sense()
        s = quantize_sample(veh.sample())
        out = diag.update(s)
        if out.theta_aftc_rad is None:
            rows[k] = veh.actuate()
        else:
            rows[k] = veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
    cfg = config if config.controller == "aftc" else config.model_copy(update={"controller": "aftc"})
    trace = Trace(rows)
    result = ScenarioResult(config=cfg, trace=trace, detections=[d.to_json() for d in diag.detections], factors=veh.factors)
    result.diagnoser = diag  # type: ignore[attr-defined]
    return result
