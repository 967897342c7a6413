"""``aftc report RUN... [--out DIR]``: PNG figures of runs, in the manner of the paper, and a page.

The command's shell: its options and exit codes; the reading and drawing are in
:mod:`aftc_companion.research.figures` (imported when the command runs, so that building the
parser stays light: no numpy, no matplotlib). See that module and ``docs/report.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aftc_companion.io.argparsing import EXIT_USAGE

__all__ = ["add_report_arguments", "run_report"]

EXIT_OK = 0
EXIT_CORRUPT = 1


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc report`` options to ``parser``."""
    parser.add_argument("runs", nargs="+", metavar="RUN", help="outputs of aftc simulate (--json with its --trace), evaluate (--json), replay (--json) or demo (its --workdir)")
    parser.add_argument("--out", default="aftc-report", metavar="DIR", help="directory for the PNG figures and report.md (default ./aftc-report)")
    parser.add_argument("--no-rerun", dest="rerun", action="store_false", help="paper suite: leave out Fig. 10-13, which are re-run in process (seed 0, about a second each)")


def run_report(args: argparse.Namespace, *, replayer=None) -> int:
    """``aftc report`` from its parsed options; returns the exit code."""
    prog = getattr(args, "prog", None) or "aftc report"
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"{prog}: error: argument --out: {out} is not a directory", file=sys.stderr)
        return EXIT_USAGE
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(f"{prog}: error: matplotlib is not installed (pip install 'aftc-companion[report]')", file=sys.stderr)
        return EXIT_CORRUPT
    from aftc_companion.research.figures import ReportInputError, build_report

    try:
        figures = build_report(args.runs, out, rerun=args.rerun, replayer=replayer)
    except ReportInputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.code
    except OSError as exc:
        print(f"{prog}: error: {exc.filename or out}: {exc.strerror}", file=sys.stderr)
        return EXIT_CORRUPT
    for f in figures:
        print(f"{out / f.file}  {f.caption}")
    print(f"{out / 'report.md'}: {len(figures)} figure" + ("" if len(figures) == 1 else "s"))
    return EXIT_OK
