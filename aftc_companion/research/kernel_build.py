"""Build the core's kernels ahead of time with numba's pycc: ``python -m aftc_companion.research.kernel_build DIR``.

Run by ``aftc warm-up`` in a process of its own (its kernels must be numba's: the build compiles
the very Python functions that :func:`aftc_companion.core.kernels.kernel` defines, whose calls to
other kernels resolve to numba dispatchers). Every kernel module (the core's and the link's sample lane, ``io.kernels.KERNEL_MODULES``) is imported, every
exported kernel (one with a signature) is compiled with its signature and the error model the
JIT uses (``error_model="numpy"``: a division by zero gives inf or NaN, never an exception), for
the generic CPU of this architecture (the extension must never meet an instruction its machine
lacks), into the extension ``_aftc_kernels`` and its manifest (:mod:`aftc_companion.io.kernels`).
The files are written to a temporary folder and moved into ``DIR`` at the end, the manifest last,
so a reader never takes a half-written build. Prints one line; exit code 0, or 1 with the reason.

pycc is numba's ahead-of-time compiler, pending deprecation since numba 0.57 (still in 0.68);
without it (or without a C compiler, or setuptools) the build fails and every process runs numba's
JIT, as before this module existed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path

from aftc_companion.io.kernels import KERNEL_MODULES

__all__ = ["build", "main"]


def _numba_type(arg, records):
    from numba import from_dtype, types

    dtype = from_dtype(arg.numpy_dtype(records))
    if not arg.is_array:
        return dtype
    return types.Array(dtype, arg.dims, "C" if arg.contiguous else "A")


def numba_signature(spec):
    """The numba signature of an exported kernel's :class:`~aftc_companion.core.kernels.Signature`."""
    from numba import types

    sig = spec.parsed()
    args = [_numba_type(a, spec.records) for a in sig.args]
    if not sig.results:
        ret = types.void
    elif sig.tuple_result:
        ret = types.Tuple([_numba_type(r, spec.records) for r in sig.results])
    else:
        ret = _numba_type(sig.results[0], spec.records)
    return ret(*args)


def build(out_dir: Path) -> dict:
    """Compile every exported kernel into ``out_dir`` (created); returns the manifest written."""
    from aftc_companion.core import kernels as K
    from aftc_companion.io.kernels import BUILD_FORMAT, MODULE_NAME, build_key, extension_filename

    if K.mode() not in (None, "jit"):
        raise RuntimeError(f"the build needs numba's kernels, this process runs {K.mode()}")
    for name in KERNEL_MODULES:
        importlib.import_module(name)
    specs = [s for s in K.registry() if s.signature is not None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending deprecation
        import numba.pycc.compiler as pycc_compiler
        from numba.pycc import CC

    base_flags = pycc_compiler.Flags

    class _Flags(base_flags):  # the JIT's error model for the exported kernels themselves
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.error_model = K.JIT_OPTIONS["error_model"]

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="aftc-kernels-", dir=out_dir) as tmp:
        cc = CC(MODULE_NAME)
        cc.output_dir = tmp
        cc.verbose = False
        for spec in specs:
            cc.export(spec.export_name, numba_signature(spec))(spec.pyfunc)
        pycc_compiler.Flags = _Flags
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cc.compile()
        finally:
            pycc_compiler.Flags = base_flags
        built = Path(tmp) / extension_filename()
        if not built.is_file():
            raise RuntimeError(f"pycc wrote no {built.name}")
        import numpy as np
        from numba import __version__ as numba_version

        manifest = {
            "format": BUILD_FORMAT,
            "key": build_key(),
            "extension": built.name,
            "built": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "compile_s": round(time.perf_counter() - t0, 2),
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "numba": numba_version,
            "target_cpu": "generic",
            "kernels": [{"kernel": s.qualified_name, "export": s.export_name, "signature": s.signature} for s in specs],
        }
        (Path(tmp) / f"{MODULE_NAME}.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        os.replace(built, out_dir / built.name)
        os.replace(Path(tmp) / f"{MODULE_NAME}.json", out_dir / f"{MODULE_NAME}.json")
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aftc_companion.research.kernel_build", description="Build the core's kernels ahead of time into DIR.")
    parser.add_argument("out_dir", type=Path)
    args = parser.parse_args(argv)
    try:
        manifest = build(args.out_dir)
    except Exception as exc:  # a missing compiler, pycc gone, a kernel pycc cannot compile: JIT it is
        print(f"kernel build failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        shutil.rmtree(args.out_dir / "__pycache__", ignore_errors=True)
        return 1
    print(f"built {len(manifest['kernels'])} kernels ahead of time into {args.out_dir} in {manifest['compile_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
