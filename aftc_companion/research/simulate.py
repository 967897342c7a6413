"""``aftc simulate``: one seeded scenario in process, passive (pftc) or with the companion (aftc).

The JSON document is the contract of ``docs/simulate.md``.
"""

from __future__ import annotations

import argparse
import json
import sys

from aftc_companion.core.diagnosis import DiagnoserConfig
from aftc_companion.core.faults import FaultSpec, sensor_words
from aftc_companion.core.forest import ModelArtifactError
from aftc_companion.io.argparsing import EXIT_USAGE
from aftc_companion.io.models import load_models
from aftc_companion.research.closed_loop import airborne_at, run_aftc
from sitl_shim.metrics import PX4_SITL_STEP_RESPONSE
from sitl_shim.params import ImuParams, Px4SensingParams, SimulationParams
from sitl_shim.scenario import DEFAULT_REFERENCE, GustStep, ReferenceStep, ScenarioConfig, merge_references, run_scenario

__all__ = ["run_simulate", "simulation_params"]


def simulation_params(noise_scale: float = 1.0, uncertainty: float | None = None, profile: str = "paper", rate_hz: float | None = None, imus: int | None = None) -> SimulationParams:
    """The simulation parameters of the command-line options (every noise figure scaled)."""
    imu = ImuParams()
    kwargs: dict = {"profile": profile, "rate_hz": rate_hz, "imus": imus}
    if noise_scale != 1.0:
        imu = ImuParams(**{k: v * noise_scale for k, v in imu.model_dump().items()})
        kwargs["px4"] = Px4SensingParams().scaled(noise_scale)
    kwargs["imu"] = imu
    if uncertainty is not None:
        kwargs["uncertainty"] = uncertainty
    return SimulationParams(**kwargs)


def run_simulate(args: argparse.Namespace) -> int:
    """Run ``aftc simulate`` from its parsed options; returns the exit code."""
    try:
        sim = simulation_params(args.noise_scale, args.uncertainty, args.profile, args.rate_hz, getattr(args, "imus", None))
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        msg = exc.errors()[0]["msg"] if hasattr(exc, "errors") else str(exc)
        which = "--imus" if "imus" in msg else "--rate-hz"
        print(f"aftc simulate: error: argument {which}: {msg.removeprefix('Value error, ')}", file=sys.stderr)
        return EXIT_USAGE
    pitch = [(r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE] if args.reference is None else list(args.reference)
    roll = list(getattr(args, "roll_reference", None) or ())
    if roll and args.profile != "px4":
        print("aftc simulate: error: argument --roll-reference: roll steps need --profile px4 (the paper profile's LADRC holds roll at 0)", file=sys.stderr)
        return EXIT_USAGE
    flight = getattr(args, "endurance_flight", None)
    if flight is not None:
        # one flight of the endurance suite, alone: its programme, gusts, fault, seed and envelope
        from aftc_companion.research.endurance import endurance_config

        config = endurance_config(flight, args.profile, args.rate_hz, getattr(args, "imus", None), args.duration).model_copy(update={"controller": args.controller})
    else:
        reference = merge_references(pitch, roll) if roll else tuple(ReferenceStep(t_s=t, pitch_rad=r) for t, r in pitch)
        config = ScenarioConfig(
            controller=args.controller,
            seed=args.seed,
            duration_s=args.duration,
            reference=reference,
            faults=tuple(args.fault),
            gusts=tuple(GustStep(t_s=t, moment_nm=nm) for t, nm in args.gust),
            sim=sim,
        )
    if config.controller == "aftc":
        dcfg = DiagnoserConfig.for_method(args.method)
        try:
            models = load_models(args.method)
        except ModelArtifactError as exc:
            print(f"aftc simulate: error: models: {exc}", file=sys.stderr)
            return EXIT_USAGE
        result = run_aftc(config, models, dcfg, airborne_at_s=airborne_at(config))
    else:
        result = run_scenario(config)
    doc = result.to_json()
    if args.json == "-":
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        _print_summary(doc)
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(doc, fh, indent=2)
                fh.write("\n")
    if args.trace:
        result.trace.save(args.trace)
    return 0


def _fmt(v, unit: str = "", digits: int = 3) -> str:
    return "null" if v is None else f"{v:.{digits}f}{unit}"


def _fault_words(f: dict) -> str:
    """``hard_over 2 @ 1.5 s``, with the sensor in front when it is not the pitch (``gyro_y hard_over 20 @ 3 s``)."""
    spec = FaultSpec.from_json(f)
    size = "hold" if f["size"] is None else format(f["size"], "g")
    sensor = "" if spec.sensor == "pitch" else f"{spec.sensor_label} "
    return f"{sensor}{f['kind']} {size} @ {f['t_s']:g} s"


def _sensor_words(d: dict) -> str:
    """A detection's sensor before its kind: none for the pitch, ``imu1 gyro_y``, ``imu? gyro_y`` (the IMU unknown)."""
    sensor = d.get("sensor", "pitch")
    return "" if sensor == "pitch" else sensor_words(sensor, d.get("imu")) + " "


def _print_summary(doc: dict) -> None:
    faults = ", ".join(_fault_words(f) for f in doc["faults"]) or "none"
    m = doc["metrics"]
    print(f"controller {doc['controller']}  seed {doc['seed']}  duration {doc['duration_s']:g} s  faults: {faults}")
    if doc.get("responses"):
        ref = PX4_SITL_STEP_RESPONSE
        (r_lo, r_hi), (o_lo, o_hi) = ref["rise_s"], ref["overshoot_pct"]
        print(f"  steps ({doc['imus']} IMU{'s' if doc['imus'] > 1 else ''}), beside {ref['source']}: rise (10-90 %) {r_lo:g}-{r_hi:g} s, overshoot {o_lo:g}-{o_hi:g} %")
        for r in doc["responses"]:
            rise = "never 90 %" if r["rise_s"] is None else f"{r['rise_s']:.3f} s"
            print(f"    {r['axis']} {r['from_deg']:g} -> {r['to_deg']:g} deg at {r['t_s']:g} s: rise {rise}, overshoot {r['overshoot_pct']:.1f} %")
    for e in doc.get("imu_events", ()):
        print(f"  PX4 {e['kind']}: {e['sensor']} of IMU {e['imu'] if e['imu'] >= 0 else '(unknown)'} at {e['t_s']:.3f} s ({e['reason']}), {e['sensor']} of IMU {e['selected']} selected")
    for d in doc["detections"]:
        size = "" if d.get("size_est") is None else f" size {d['size_est']:.4g}"
        print(f"  detected {_sensor_words(d)}{d['kind']} at {d['t_s']:.3f} s{size}")
    for o in doc.get("unreported", ()):
        print(f"  below the reportable size: {_sensor_words(o)}{o['kind']} at {o['t_s']:.3f} s, size {o['size_est']:.4g} (not reported)")
    print(
        "  settling "
        + _fmt(m["settling_time_s"], " s")
        + "  fault settling "
        + _fmt(m["fault_settling_time_s"], " s")
        + "  overshoot "
        + _fmt(m["overshoot_pct"], " %", 2)
        + "  steady-state error "
        + _fmt(m["steady_state_error_deg"], " deg")
        + "  max error "
        + _fmt(m["max_abs_error_deg"], " deg")
        + "  IAE "
        + _fmt(m["iae_deg_s"], " deg s")
    )
