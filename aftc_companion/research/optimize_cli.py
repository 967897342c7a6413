"""The ``aftc optimize`` options, light enough for ``aftc --help`` (the search is in
:mod:`aftc_companion.research.optimize`, imported when the command runs)."""

from __future__ import annotations

import argparse
from typing import Any

from aftc_companion.io.argparsing import arg_type, bounded

__all__ = ["MODELS", "add_optimize_arguments", "run_optimize_command"]

#: Table 2's three forests, by their shipped names.
MODELS = ("paper_classifier", "paper_hard_over", "paper_slow_varying")


def _parse_models(text: str) -> tuple[str, ...]:
    models = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in models if m not in MODELS]
    if bad or not models:
        raise ValueError(f"models are {', '.join(MODELS)}; got {text!r}")
    return models


def add_optimize_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc optimize`` options to ``parser``."""
    parser.add_argument("--config", metavar="FILE", help="TOML: models, seeds, sparrow settings, search spaces (keys in docs/optimize.md; default the paper's)")
    parser.add_argument("--out", metavar="DIR", help="write curves.json (the convergence curves) and optimize.json (everything) into DIR")
    parser.add_argument("--seed", type=bounded(0, 2**31 - 1, "seed", int), default=None, metavar="N", help="first search seed (seeds N..N+K-1 with --seeds K; default the config's 0-4)")
    parser.add_argument("--seeds", type=bounded(1, 1000, "seeds", int), default=None, metavar="K", help="number of search seeds (default 5)")
    parser.add_argument("--models", type=arg_type(_parse_models, "models"), default=None, metavar="M,M", help=f"subset of {','.join(MODELS)} (default all)")
    parser.add_argument("--workers", type=bounded(1, 64, "workers", int), default=1, metavar="N", help="worker processes, one (model, seed) job each (default 1)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS", help="run the (model, seed) jobs on the Dask cluster at this scheduler (tcp://HOST:8786; the distributed extra; --workers is then ignored)")
    parser.add_argument("--quick", action="store_true", help="a small run for tests: 5 iterations, 2 seeds, 20 rows per class, n <= 60")


def run_optimize_command(args: argparse.Namespace, error) -> int:
    """The CLI: ``error(message)`` reports a bad argument (one line, exit 2)."""
    from aftc_companion.research.optimize import QUICK, load_optimize_config, run_optimize

    overrides: dict[str, Any] = dict(QUICK) if args.quick else {}
    if args.models is not None:
        overrides["models"] = args.models
    if args.seed is not None or args.seeds is not None:
        k = args.seeds or len(overrides.get("seeds", range(5)))
        first = args.seed or 0
        overrides["seeds"] = tuple(range(first, first + k))

    try:
        cfg = load_optimize_config(args.config, **overrides)
    except ValueError as exc:
        error(f"argument --config: {exc}" if args.config else str(exc))
        return 2
    if args.workers > 1 or args.scheduler is not None:
        from aftc_companion.research.jobs import run_jobs

        def map_fn(fn, jobs):  # the search loads no model: none is loaded or shipped
            return run_jobs(fn, jobs, args.workers, scheduler=args.scheduler, models=False)
    else:
        map_fn = map
    run_optimize(cfg, args.out, map_fn=map_fn)
    return 0
