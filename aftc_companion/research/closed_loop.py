"""The active controller in process: the shim's vehicle with the companion in the loop.

An edge module (it needs the simulator). Each firmware step: sense, hand the
companion the sample at MAVLink precision (:func:`quantize_sample`), feed its
theta_AFTC back through the external-pitch hook at the precision the ODOMETRY
quaternion carries (:func:`correction_roundtrip`), actuate. The MAVLink
lockstep run does the very same arithmetic over UDP. In the px4 profile every IMU's
sample of the step goes to the IMU vote too (``Diagnoser.update_imus``), at SCALED_IMU's
precision (:func:`imu_samples`); with an :class:`ImuFailoverLoop` the daemon's opt-in failover
acts on what it finds, as over MAVLink (the IMU's priority to 0, applied as PX4's VehicleIMU
does by the shim's own rule, the stopped IMU no more fed to the vote).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sitl_shim import kernel as K
from sitl_shim.scenario import ScenarioConfig, ScenarioResult, Trace
from sitl_shim.vehicle import Vehicle

from aftc_companion.core.diagnosis import Detection, Diagnoser, DiagnoserConfig, DiagnoserModels
from aftc_companion.core.samples import correction_roundtrip, quantize_sample
from aftc_companion.io.imu_failover import ImuFailover
from aftc_companion.io.mavlink_codec import scaled_imu_si, scaled_imu_units

__all__ = ["ImuFailoverLoop", "aftc_loop", "aftc_step", "airborne_at", "imu_samples", "run_aftc"]


def airborne_at(config: ScenarioConfig) -> float | None:
    """When the diagnoser in the loop learns the vehicle is airborne: at its start in the px4
    profile, where the simulated PX4 says so as a real one does (the daemon waits for it);
    never in the paper profile, whose reproduction diagnoses from the first sample."""
    return 0.0 if config.sim.profile == "px4" else None


def run_aftc(config: ScenarioConfig, models: DiagnoserModels, diagnoser_config: DiagnoserConfig | None = None, *, airborne_at_s: float | None = None, failover: bool = False) -> ScenarioResult:
    """Run ``config`` with the diagnoser closing the loop (controller 'aftc').

    Every published sample (every step in the paper profile; at ``config.rate_hz`` in the px4
    profile) goes to the diagnoser and its answer to the firmware. ``airborne_at_s`` tells the
    diagnoser the vehicle is armed and airborne from that time (the daemon learns it from the
    autopilot); None tells it nothing, and it diagnoses from the first sample, as the paper.
    ``failover`` (px4 profile) adds the daemon's IMU failover (:class:`ImuFailoverLoop`, the
    result's ``failover``).
    """
    veh, diag = aftc_loop(config, models, diagnoser_config, airborne_at_s=airborne_at_s)
    fo = ImuFailoverLoop(veh) if failover else None
    n = config.n_steps
    rows = np.empty((n, len(veh.trace_names)))
    for k in range(n):
        rows[k] = aftc_step(veh, diag, fo)
    cfg = config if config.controller == "aftc" else config.model_copy(update={"controller": "aftc"})
    trace = Trace(rows, veh.trace_names)
    result = ScenarioResult(config=cfg, trace=trace, detections=[d.to_json() for d in diag.detections], factors=veh.factors, unreported=[o.to_json() for o in diag.observations])
    result.diagnoser = diag  # type: ignore[attr-defined]
    result.failover = fo  # type: ignore[attr-defined]
    return result


def aftc_loop(config: ScenarioConfig, models: DiagnoserModels, diagnoser_config: DiagnoserConfig | None = None, *, airborne_at_s: float | None = None) -> tuple[Vehicle, Diagnoser]:
    """The vehicle of ``config`` and a diagnoser for it, told the flight phase as :func:`run_aftc`
    says; :func:`aftc_step` then flies them one firmware step at a time."""
    veh = Vehicle(config.sim, seed=config.seed, reference=[r.row() for r in config.reference], faults=config.faults, gusts=[(g.t_s, g.moment_nm) for g in config.gusts])
    diag = Diagnoser(models, diagnoser_config)
    if airborne_at_s is not None:
        diag.set_flight_phase(True, True, airborne_at_s)
    return veh, diag


def imu_samples(row: np.ndarray, n_imus: int) -> tuple[list[list[float]], list[list[float]]]:
    """Each IMU's published sample of a px4 trace row as a companion reads it from SCALED_IMU,
    SCALED_IMU2 and SCALED_IMU3 (mrad/s and mG, truncated): (gyros in rad/s, accelerometers in m/s^2)."""
    gyros, accels = [], []
    for i in range(n_imus):
        b = K.T_IMU_PUB + 6 * i
        g, a = scaled_imu_si(*scaled_imu_units(row[b : b + 3], row[b + 3 : b + 6]))
        gyros.append(g)
        accels.append(a)
    return gyros, accels


class ImuFailoverLoop:
    """The daemon's opt-in IMU failover (:mod:`aftc_companion.io.imu_failover`) in the loop:
    a confirmed IMU channel fault the vote names, by the daemon's rules, sets that IMU's priority
    to 0 on the shim's vehicle, which applies it as PX4's VehicleIMU does
    (:meth:`~sitl_shim.vehicle.Vehicle.set_imu_priority`: the IMU stops from the next whole
    second, its voter times it out and fails over); the autopilot's answer is taken as given (the
    shim echoes at once). A stopped IMU is fed to the vote no more (its SCALED_IMU goes silent), and
    the vote starts afresh on those left, as the daemon's join learns them again.

    ``requests`` the failover's (``FailoverRequest``); ``detections`` the IMU vote's, each with the
    IMU as the vehicle numbers it (the vote's own rows after a failover are the IMUs left)."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.rules = ImuFailover((1, 1))
        self.live = tuple(range(vehicle.sim.imu_count))
        self.detections: list = []

    @property
    def requests(self):
        return self.rules.requests

    def before_sense(self) -> None:
        """Apply the priorities due at this step (before the step senses)."""
        self.vehicle.apply_imu_priorities()

    def vote(self, veh: Vehicle, diag: Diagnoser, t_s: float, row: np.ndarray) -> None:
        """The step's samples of the IMUs still running into the vote; its faults failed over."""
        live = tuple(i for i in range(veh.sim.imu_count) if not all(veh.imu_off(i)))
        if live != self.live:
            self.live = live
            diag.restart_imu_vote()
        gyros, accels = imu_samples(row, veh.sim.imu_count)
        events = diag.update_imus(t_s, [gyros[i] for i in live], [accels[i] for i in live])
        for e in events:
            if getattr(e, "imu", None) is not None:
                e = dataclasses.replace(e, imu=live[e.imu])
            self.detections.append(e)
            if not (isinstance(e, Detection) and e.kind.is_fault):
                continue
            if self.rules.consider(e.kind, e.sensor, e.imu, live, t_s, t_s) is not None:
                self.rules.requests[-1].outcome = "confirmed"
                self.rules.requests[-1].answered_value = 0
                veh.set_imu_priority(e.imu, "gyro" if e.sensor.startswith("gyro") else "accel", 0)


def aftc_step(veh: Vehicle, diag: Diagnoser, failover: ImuFailoverLoop | None = None) -> np.ndarray:
    """One firmware step of the active loop (see the module docstring); the trace row."""
    if failover is not None:
        failover.before_sense()
    row = veh.sense()
    if not veh.published:
        return veh.actuate()
    s = quantize_sample(veh.sample())
    out = diag.update(s)
    if failover is not None:
        failover.vote(veh, diag, s.time_s, row)
    elif veh.profile == "px4":
        diag.update_imus(s.time_s, *imu_samples(row, veh.sim.imu_count))
    if out.theta_aftc_rad is None:
        return veh.actuate()
    return veh.actuate(correction_roundtrip(out.theta_aftc_rad, s.roll_rad, s.yaw_rad), s.time_s)
