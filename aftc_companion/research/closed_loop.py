"""The active controller in process: the shim's vehicle with the companion in the loop.

An edge module (it needs the simulator). Each firmware step: sense, hand the
companion the sample at MAVLink precision (:func:`quantize_sample`), feed its
theta_AFTC back through the external-pitch hook at the precision the ODOMETRY
quaternion carries (:func:`correction_roundtrip`), actuate. The MAVLink
lockstep run does the very same arithmetic over UDP.
"""

from __future__ import annotations

import numpy as np

from sitl_shim.scenario import ScenarioConfig, ScenarioResult, Trace
from sitl_shim.vehicle import Vehicle

from aftc_companion.core.diagnosis import Diagnoser, DiagnoserConfig, DiagnoserModels
from aftc_companion.core.samples import correction_roundtrip, quantize_sample

__all__ = ["aftc_loop", "aftc_step", "airborne_at", "run_aftc"]


def airborne_at(config: ScenarioConfig) -> float | None:
    """When the diagnoser in the loop learns the vehicle is airborne: at its start in the px4
    profile, where the simulated PX4 says so as a real one does (the daemon waits for it);
    never in the paper profile, whose reproduction diagnoses from the first sample."""
    return 0.0 if config.sim.profile == "px4" else None


def run_aftc(config: ScenarioConfig, models: DiagnoserModels, diagnoser_config: DiagnoserConfig | None = None, *, airborne_at_s: float | None = None) -> ScenarioResult:
    """Run ``config`` with the diagnoser closing the loop (controller 'aftc').

    Every published sample (every step in the paper profile; at ``config.rate_hz`` in the px4
    profile) goes to the diagnoser and its answer to the firmware. ``airborne_at_s`` tells the
    diagnoser the vehicle is armed and airborne from that time (the daemon learns it from the
    autopilot); None tells it nothing, and it diagnoses from the first sample, as the paper.
    """
    veh, diag = aftc_loop(config, models, diagnoser_config, airborne_at_s=airborne_at_s)
    n = config.n_steps
    rows = np.empty((n, len(veh.trace_names)))
    for k in range(n):
        rows[k] = aftc_step(veh, diag)
    cfg = config if config.controller == "aftc" else config.model_copy(update={"controller": "aftc"})
    trace = Trace(rows, veh.trace_names)
    result = ScenarioResult(config=cfg, trace=trace, detections=[d.to_json() for d in diag.detections], factors=veh.factors, unreported=[o.to_json() for o in diag.observations])
    result.diagnoser = diag  # type: ignore[attr-defined]
    return result


def aftc_loop(config: ScenarioConfig, models: DiagnoserModels, diagnoser_config: DiagnoserConfig | None = None, *, airborne_at_s: float | None = None) -> tuple[Vehicle, Diagnoser]:
    """The vehicle of ``config`` and a diagnoser for it, told the flight phase as :func:`run_aftc`
    says; :func:`aftc_step` then flies them one firmware step at a time."""
    veh = Vehicle(config.sim, seed=config.seed, reference=[r.row() for r in config.reference], faults=config.faults, gusts=[(g.t_s, g.moment_nm) for g in config.gusts])
    diag = Diagnoser(models, diagnoser_config)
    if airborne_at_s is not None:
        diag.set_flight_phase(True, True, airborne_at_s)
    return veh, diag


def aftc_step(veh: Vehicle, diag: Diagnoser) -> np.ndarray:
    """One firmware step of the active loop (see the module docstring); the trace row."""
    veh.sense()
    if not veh.published:
        return veh.actuate()
    s = quantize_sample(veh.sample())
    out = diag.update(s)
    if out.theta_aftc_rad is None:
        return veh.actuate()
    return veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
