"""The vehicle's command line: ``aftc sitl`` and ``python -m sitl_shim.mavlink``.

:func:`add_sitl_arguments` is cheap to import (the ``aftc`` command line builds every
parser at start): numpy, pymavlink and the simulator are imported inside :func:`run_sitl`.
At the end of a run the vehicle prints its summary line on stdout, writes the trace
(``--trace``) and then, last, the summary JSON (``--summary-json``, ``docs/mavlink.md``):
a reader that sees the summary finds the trace already in place. Both paths are checked
before the flight, so a missing folder is a one-line error with exit code 2, not a
traceback at the end.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from aftc_companion.core.faults import parse_fault
from aftc_companion.io.argparsing import EXIT_USAGE, OneLineParser, arg_type, bounded, parse_gust, parse_reference

if TYPE_CHECKING:
    from sitl_shim.mavlink.config import MavlinkVehicleConfig
    from sitl_shim.vehicle import Vehicle

__all__ = ["add_sitl_arguments", "run_sitl", "build_parser", "main", "PROG"]

PROG = "python -m sitl_shim.mavlink"
EXIT_FAILURE = 1
EXIT_INTERRUPTED = 130

log = logging.getLogger(__name__)


def add_sitl_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc sitl`` options to ``parser``."""
    links = parser.add_argument_group("links (PX4 SITL ports by default)")
    links.add_argument("--system-id", type=bounded(1, 255, "system-id", int), default=1, metavar="N", help="MAVLink system id of the vehicle (default 1; its companion shares it)")
    links.add_argument("--host", default="127.0.0.1", help="address both links bind to and send to (default 127.0.0.1)")
    links.add_argument("--gcs-port", type=bounded(1, 65535, "gcs-port", int), default=14550, metavar="PORT", help="GCS link destination port (default 14550)")
    links.add_argument("--gcs-local-port", type=bounded(0, 65535, "gcs-local-port", int), default=18570, metavar="PORT", help="GCS link local port, 0 = ephemeral (default 18570)")
    links.add_argument("--onboard-port", type=bounded(1, 65535, "onboard-port", int), default=14540, metavar="PORT", help="onboard (companion) link destination port (default 14540)")
    links.add_argument("--onboard-local-port", type=bounded(0, 65535, "onboard-local-port", int), default=14580, metavar="PORT", help="onboard link local port, 0 = ephemeral (default 14580)")
    links.add_argument("--onboard-rate", type=bounded(0.001, 1e6, "onboard-rate"), default=None, metavar="HZ", help="IMU/attitude streams on the onboard link, Hz of simulated time, capped at the published rate (default: every sample)")
    links.add_argument("--gcs-rate", type=bounded(0.001, 1e6, "gcs-rate"), default=50.0, metavar="HZ", help="IMU/attitude streams on the GCS link (default 50)")
    sensing = parser.add_argument_group("sensing")
    sensing.add_argument("--profile", choices=("paper", "px4"), default="paper", help="paper: the reproduction's 1 kHz pitch sensor; px4: a PX4-like attitude estimate streamed at --rate-hz, no ACTUATOR_CONTROL_TARGET (default paper)")
    sensing.add_argument("--rate-hz", type=bounded(1.0, 1e6, "rate-hz"), default=None, metavar="HZ", help="attitude and IMU rate of the px4 profile, 50 to 1000 (default 250; the paper profile streams every 1 kHz step)")
    sensing.add_argument("--imus", type=bounded(1, 3, "imus", int), default=None, metavar="N", help="IMUs of the px4 profile's vehicle, 1-3 (default 2; the paper profile has 1)")
    run = parser.add_argument_group("clock")
    run.add_argument("--lockstep", action="store_true", help="wait for the companion's ODOMETRY of every step (starts on its first HEARTBEAT)")
    run.add_argument("--lockstep-timeout-ms", type=bounded(1, 60000, "lockstep-timeout-ms"), default=200.0, metavar="MS", help="lockstep: longest wait per step before flying on the own measurement (default 200)")
    run.add_argument("--correction-hold-s", type=bounded(0.0, 60.0, "correction-hold-s"), default=5.0, metavar="S", help="how long the firmware holds the companion's last compensation on its own gyro when the companion falls silent or answers 'failed' (default 5, PX4's EKF2_NOAID_TOUT; 0: off, back to the own measurement at once; docs/mavlink.md)")
    run.add_argument("--speed", type=bounded(0.001, 1000, "speed"), default=None, metavar="X", help="real time: simulated seconds per wall second (default 1)")
    run.add_argument("--duration", type=bounded(0.001, 1e6, "duration"), default=None, metavar="S", help="simulated seconds to run (default: until SIGINT/SIGTERM)")
    sc = parser.add_argument_group("scenario")
    sc.add_argument("--seed", type=bounded(0, 2**63 - 1, "seed", int), default=0, metavar="N", help="seed of model perturbation and noise (default 0)")
    sc.add_argument("--reference", type=arg_type(parse_reference, "reference"), default=None, metavar="DEG@T,DEG@T...", help="pitch reference steps (default 10@0,8@2)")
    sc.add_argument("--fault", action="append", default=[], type=arg_type(parse_fault, "fault"), metavar="[SENSOR=]KIND:SIZE@T", help="scripted fault, as aftc simulate ([SENSOR=]KIND:SIZE@T); repeatable")
    sc.add_argument("--gust", action="append", default=[], type=arg_type(parse_gust, "gust"), metavar="NM@T", help="pitch moment step from T on; repeatable")
    sc.add_argument("--noise-scale", type=bounded(0.0, 100.0, "noise-scale"), default=1.0, metavar="X", help="scale every IMU noise figure (default 1; 0 = noise-free)")
    sec = parser.add_argument_group("MAVLink 2 signing (onboard link)")
    sec.add_argument("--signing-key-file", metavar="PATH", default=None, help="sign the onboard link with the 32-byte key in this file (raw or 64 hex digits); unsigned frames are refused")
    sec.add_argument("--accept-unsigned", action="store_true", help="with --signing-key-file: take unsigned frames too (never badly signed ones)")
    out = parser.add_argument_group("output")
    out.add_argument("--trace", metavar="PATH", help="write the per-step trace at the end (.csv, or .npz for exact values)")
    out.add_argument("--summary-json", metavar="PATH", help="write {stats, faults, metrics} at the end, atomically (docs/mavlink.md); metrics need --trace")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info", help="logging level on stderr (default info)")


def _usage_error(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def run_sitl(args: argparse.Namespace) -> int:
    """Run the MAVLink vehicle from parsed :func:`add_sitl_arguments` options; exit code."""
    from aftc_companion.io.processes import output_path_problem

    prog = getattr(args, "prog", None) or "aftc sitl"
    if args.lockstep and args.speed is not None:
        return _usage_error(prog, "argument --speed: not used with --lockstep (lockstep runs as fast as the companion answers)")
    for option, path in (("--trace", args.trace), ("--summary-json", getattr(args, "summary_json", None))):
        if path and (problem := output_path_problem(path)):
            return _usage_error(prog, f"argument {option}: {problem}")
    if not logging.getLogger().handlers:
        logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    import asyncio

    from pydantic import ValidationError

    from sitl_shim.mavlink.config import MavlinkVehicleConfig
    from sitl_shim.params import ImuParams, Px4SensingParams, SimulationParams
    from sitl_shim.scenario import DEFAULT_REFERENCE
    from sitl_shim.vehicle import Vehicle

    try:
        config = MavlinkVehicleConfig(
            system_id=getattr(args, "system_id", 1),
            onboard_rate_hz=args.onboard_rate,
            gcs_rate_hz=args.gcs_rate,
            lockstep=args.lockstep,
            lockstep_timeout_ms=args.lockstep_timeout_ms,
            correction_hold_s=args.correction_hold_s,
            speed=1.0 if args.speed is None else args.speed,
            duration_s=args.duration,
            record_trace=bool(args.trace),
            signing_key_file=getattr(args, "signing_key_file", None),
            accept_unsigned=getattr(args, "accept_unsigned", False),
        )
        if config.signing_key_file is not None:
            from aftc_companion.io.link import Signing

            Signing.from_file(config.signing_key_file)
    except ValidationError as exc:  # before ValueError: pydantic's is one
        err = exc.errors()[0]
        return _usage_error(prog, f"{'.'.join(map(str, err['loc']))}: {err['msg']}")
    except (OSError, ValueError) as exc:
        return _usage_error(prog, f"argument --signing-key-file: {exc}")
    imu, px4 = ImuParams(), Px4SensingParams()
    if args.noise_scale != 1.0:
        imu = ImuParams(**{k: v * args.noise_scale for k, v in imu.model_dump().items()})
        px4 = px4.scaled(args.noise_scale)
    profile = getattr(args, "profile", "paper")
    try:
        sim = SimulationParams(imu=imu, px4=px4, profile=profile, rate_hz=getattr(args, "rate_hz", None), imus=getattr(args, "imus", None))
    except ValidationError as exc:
        message = exc.errors()[0]["msg"].removeprefix("Value error, ")
        which = "--imus" if message.startswith("imus") else "--rate-hz"
        message = message.removeprefix("rate_hz: ").removeprefix("imus: ")
        return _usage_error(prog, f"argument {which}: {message.replace('profile=' + repr('px4'), '--profile px4')}")
    reference = tuple((r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE) if args.reference is None else args.reference
    try:
        vehicle = Vehicle(sim=sim, seed=args.seed, reference=reference, faults=args.fault, gusts=args.gust)
    except ValueError as exc:
        return _usage_error(prog, f"argument --fault: {exc}")
    Vehicle(sim=vehicle.sim).step()  # load the compiled kernel now, not on the real-time clock
    try:
        return asyncio.run(_serve(args, vehicle, config, reference, prog))
    except KeyboardInterrupt:  # a second Ctrl-C
        return EXIT_INTERRUPTED


async def _serve(args: argparse.Namespace, vehicle: Vehicle, config: MavlinkVehicleConfig, reference: Sequence[tuple[float, float]], prog: str) -> int:
    import asyncio
    import contextlib
    import gc
    import signal

    from aftc_companion.io.link import LinkError, UdpLink
    from aftc_companion.io.processes import write_json_atomic
    from sitl_shim.mavlink.config import LinkRole
    from sitl_shim.mavlink.summary import vehicle_summary
    from sitl_shim.mavlink.vehicle import MavlinkVehicle

    opened = []
    try:
        gcs = await UdpLink.open_udpout(args.host, args.gcs_port, local_port=args.gcs_local_port)
        opened.append(gcs)
        onboard = await UdpLink.open_udpout(args.host, args.onboard_port, local_port=args.onboard_local_port)
        opened.append(onboard)
    except LinkError as exc:
        for link in opened:
            link.close()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):  # not the main thread, or no signals here
            loop.add_signal_handler(sig, stop.set)
    log.info(
        "sitl: system %d; GCS link %s:%d -> %s:%d; onboard link %s:%d -> %s:%d; %s",
        config.system_id, *gcs.local_address, args.host, args.gcs_port, *onboard.local_address, args.host, args.onboard_port,
        "lockstep" if config.lockstep else f"real time x{config.speed:g}",
    )
    log.info("sitl: %s profile, samples at %g Hz", vehicle.sim.profile, vehicle.sim.stream_rate_hz)
    async with MavlinkVehicle(vehicle, {LinkRole.GCS: gcs, LinkRole.ONBOARD: onboard}, config) as mv:
        # a firmware has no garbage collector: what lives for the whole flight stays out of
        # Python's, whose full passes would pause the vehicle (and show in the round trips)
        gc.collect()
        gc.freeze()
        stats = await mv.run(stop)
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.remove_signal_handler(sig)
    print(stats.summary_line(), flush=True)
    if args.trace:
        mv.trace().save(args.trace)
    summary_path = getattr(args, "summary_json", None)
    if summary_path:
        try:
            write_json_atomic(summary_path, vehicle_summary(mv, reference, args.gust))
        except OSError as exc:
            print(f"{prog}: error: cannot write the summary {summary_path}: {exc}", file=sys.stderr)
            return EXIT_FAILURE
    return 0


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The stand-alone command line (``aftc sitl`` adds the same options)."""
    parser = OneLineParser(prog=prog, description="The simulated quadrotor as a PX4-like MAVLink vehicle (see docs/mavlink.md).")
    add_sitl_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sitl_shim.mavlink``: parse ``argv`` and run; exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.prog = parser.prog
    return run_sitl(args)
