"""``aftc run``: the daemon's command line, ``python -m aftc_companion.apps.daemon`` alike.

Exit codes of :func:`run_daemon`: 0 after a clean stop (duration, SIGINT, SIGTERM), 1 when
the link cannot be opened, 2 for a bad setting (one line naming the field) or unusable models.
Only :func:`add_run_arguments` is needed to build the parser; it imports the settings alone.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import gc
import logging
import signal
import sys
from collections.abc import Sequence

from aftc_companion.apps.daemon.settings import CompanionSettings, SettingsError, load_settings
from aftc_companion.io.argparsing import OneLineParser

__all__ = ["add_run_arguments", "run_daemon", "build_parser", "main"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


_SETTING_OPTIONS = {name: f"--{name.replace('_', '-')}" for name in CompanionSettings.model_fields}


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config`` and one option per setting to ``parser`` (unset options stay unset)."""
    parser.add_argument("--config", metavar="PATH", default=None, help="TOML file of settings (overridden by AFTC_* environment variables, which command-line options override)")
    for name, info in CompanionSettings.model_fields.items():
        opt = _SETTING_OPTIONS[name]
        help_ = (info.description or "").replace("%", "%%")
        if info.annotation is bool:
            parser.add_argument(opt, dest=name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_)
        else:
            parser.add_argument(opt, dest=name, default=argparse.SUPPRESS, metavar=name.upper(), help=help_)


def run_daemon(args: argparse.Namespace) -> int:
    """Run the daemon from parsed :func:`add_run_arguments` options; returns the exit code."""
    prog = getattr(args, "prog", None) or "aftc run"
    cli = {name: getattr(args, name) for name in CompanionSettings.model_fields if hasattr(args, name)}
    try:
        settings = load_settings(getattr(args, "config", None), cli)
    except SettingsError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    # the kernels' mode is fixed before the first kernel module is imported (next lines): the
    # ahead-of-time build where there is one (no numba in this process), else numba's JIT
    from aftc_companion.io.kernels import select as select_kernels

    try:
        kernels, kernels_why = select_kernels()
    except (ValueError, RuntimeError) as exc:
        print(f"{prog}: error: kernels: {exc}", file=sys.stderr)
        return EXIT_USAGE
    from aftc_companion.apps.daemon.logs import configure_logging
    from aftc_companion.core.forest import ModelArtifactError
    from aftc_companion.core.method import Method
    from aftc_companion.io.models import load_models
    from aftc_companion.io.processes import numba_without_scipy_blas, output_path_problem

    for name in ("summary_json", "tlog", "state_file"):  # refused now, not after the whole run
        path = getattr(settings, name)
        if path is not None and (problem := output_path_problem(path)):
            print(f"{prog}: error: {name}: {problem}", file=sys.stderr)
            return EXIT_USAGE
    if settings.signing_key_file is not None:
        from aftc_companion.io.link import Signing

        try:
            Signing.from_file(settings.signing_key_file)
        except (OSError, ValueError) as exc:
            print(f"{prog}: error: signing_key_file: {exc}", file=sys.stderr)
            return EXIT_USAGE
    configure_logging(settings.log_format, settings.log_level)
    log = logging.getLogger("aftc_companion.daemon")
    if kernels == "jit" and kernels_why != "asked for":
        log.warning("kernels: numba's JIT (%s); aftc warm-up builds them ahead of time", kernels_why, extra={"aftc": {"event": "kernels", "mode": kernels}})
    else:
        log.info("kernels: %s, %s", kernels, kernels_why, extra={"aftc": {"event": "kernels", "mode": kernels}})
    try:
        # numba's first compilation or cache load (the forest's, here) would import scipy.linalg
        # only to see whether np.dot could compile: 13 MB resident that no kernel here uses
        with numba_without_scipy_blas():
            models = load_models(settings.method, settings.models_dir)
    except (ModelArtifactError, OSError) as exc:
        print(f"{prog}: error: models_dir: {exc}", file=sys.stderr)
        return EXIT_USAGE
    loader = None
    if kernels != "jit" and Method(settings.method) is Method.OURS:
        # checked now (a bad file is a one-line error at the start, not in flight) and run once by
        # the warm-up (the decisions' Python paths, cold, took 16-21 ms on the first one), then
        # dropped: held again only once a stream with the applied control asks for them (never
        # beside a PX4); on numba's JIT they are kept (its kernels' memory dwarfs them)
        loader = functools.partial(load_models, settings.method, settings.models_dir)
    try:
        with asyncio.Runner(loop_factory=_loop_factory()) as runner:
            return runner.run(_serve(settings, models, loader, prog))
    except KeyboardInterrupt:  # a second Ctrl-C
        return 130


def _loop_factory():
    """uvloop's event loop where it is installed (libuv's, in C), else asyncio's own: a
    datagram in and an answer out cost about a third of the CPU (measured at 1 kHz on
    loopback, an echo alone: 61-90 us a datagram with asyncio's loop, 23-34 us with uvloop)."""
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


async def _serve(settings: CompanionSettings, models, loader, prog: str) -> int:
    from aftc_companion.apps.daemon.companion import Companion
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.core.diagnosis.warmup import warm_up
    from aftc_companion.io.link import LinkError, open_link
    from aftc_companion.io.processes import release_freed_memory

    # compile and settle before the socket exists: a socket bound while the kernels compile
    # fills with samples nobody reads, then drops the rest (measured: the first 130-280
    # samples of a late start were stale answers and a gap)
    warm_up(models, DiagnoserConfig.for_method(settings.method))
    if loader is not None:
        models = None  # loaded again when a stream needs them (Companion's models_loader)
    # everything built so far (modules, models, compiled kernels) lives as long as the
    # process: kept out of the cyclic collector, whose full passes over it took ~30 ms
    # and delayed the samples behind them
    gc.collect()
    gc.freeze()
    release_freed_memory()
    try:
        link = await open_link(settings.connection)
    except LinkError as exc:
        print(f"{prog}: error: connection: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    try:
        async with Companion(settings, link, models=models, models_loader=loader, warm=False) as companion:
            await companion.run(stop)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
    return EXIT_OK


def build_parser(prog: str = "python -m aftc_companion.apps.daemon") -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description="The AFTC companion daemon (see docs/daemon.md).")
    add_run_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.prog = parser.prog
    return run_daemon(args)

