"""The vehicle's summary JSON (``--summary-json``): what one run did, for whoever started it.

``{profile, rate_hz, stats, faults, metrics}`` (``docs/mavlink.md``, "Summary JSON"; the px4
profile adds ``imus`` and ``imu_events``, what its IMU selection did): the
sensing profile and its sample rate, the run's counters,
every fault it went through (scripted and commanded), and, when it recorded its trace,
the closed-loop metrics of the flown steps (:func:`sitl_shim.metrics.compute_metrics`)
with the fault-effect settling against a twin flight of the same seed, reference, gusts
and parameters without the fault, flown in process by :func:`sitl_shim.scenario.run_scenario`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

from pydantic import ValidationError

from sitl_shim import kernel as K
from sitl_shim.mavlink.vehicle import MavlinkVehicle
from sitl_shim.metrics import compute_metrics, fault_effect_settling
from sitl_shim.scenario import GustStep, ReferenceStep, ScenarioConfig, Trace, run_scenario
from sitl_shim.vehicle import Vehicle

__all__ = ["vehicle_summary", "flight_metrics"]

log = logging.getLogger(__name__)


def vehicle_summary(mv: MavlinkVehicle, reference: Sequence[tuple[float, float]], gusts: Sequence[tuple[float, float]] = ()) -> dict:
    """The summary of a finished run of ``mv``, which flew ``reference`` and ``gusts`` ((t_s, value) pairs)."""
    faults = mv.faults
    metrics = None
    if mv.config.record_trace and mv.stats.steps > 0:
        metrics = flight_metrics(mv.trace(), mv.vehicle, reference, gusts, [f.spec.t_s for f in faults])
    sim = mv.vehicle.sim
    doc = {"profile": sim.profile, "rate_hz": sim.stream_rate_hz, "stats": mv.stats.to_json(), "faults": [f.to_json() for f in faults], "metrics": metrics}
    if sim.profile == "px4":
        doc["imus"] = sim.imu_count
        doc["imu_events"] = [e.to_json() for e in mv.imu_events]
        doc["imus_off"] = list(mv.imus_off)
    return doc


def flight_metrics(trace: Trace, vehicle: Vehicle, reference: Sequence[tuple[float, float]], gusts: Sequence[tuple[float, float]], fault_onsets_s: Sequence[float]) -> dict:
    """:class:`sitl_shim.metrics.ScenarioMetrics` of ``trace`` and ``fault_effect_settling_s`` (None without a fault).

    ``vehicle`` gives the seed and the simulation parameters of the twin flight.
    """
    data = trace.data
    dt = vehicle.dt_s
    m = compute_metrics(data[:, K.T_TIME], data[:, K.T_PITCH_TRUE], data[:, K.T_REF], data[:, K.T_REF_TD], list(reference), list(fault_onsets_s), dt)
    doc = m.to_json()
    doc["fault_effect_settling_s"] = None
    if fault_onsets_s:
        try:
            config = ScenarioConfig(
                seed=vehicle.seed,
                duration_s=len(data) * dt,
                reference=tuple(ReferenceStep(t_s=t, pitch_rad=r) for t, r in reference),
                gusts=tuple(GustStep(t_s=t, moment_nm=nm) for t, nm in gusts),
                sim=vehicle.sim,
            )
        except ValidationError as exc:  # e.g. a flight longer than the scenario runner's hour
            log.warning("no fault-effect settling: the twin flight cannot be run (%s)", exc.errors()[0]["msg"])
        else:
            twin = run_scenario(config).trace.data
            n = min(len(twin), len(data))
            max_ref = max((abs(r) for _, r in reference), default=0.0)
            effect = fault_effect_settling(data[:n, K.T_PITCH_TRUE], twin[:n, K.T_PITCH_TRUE], data[:n, K.T_REF], min(fault_onsets_s), dt, max_ref)
            doc["fault_effect_settling_s"] = None if effect is None else float(effect)
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in doc.items()}
