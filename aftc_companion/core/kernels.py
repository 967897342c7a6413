"""The core's compiled kernels: numba's JIT compiler, or the ahead-of-time build of the same functions.

Every kernel of the core is a plain Python function under :func:`kernel`. A process runs all of
them one way, fixed when its first kernel is defined (on import of the first kernel module):

``jit`` (the default)
    ``numba.njit(cache=True, nogil=True, error_model="numpy")``: compiled at the first call, or
    loaded from numba's cache next to the source (``aftc warm-up`` fills it).
``aot``
    The functions of one extension module that ``aftc warm-up`` built from these very functions
    with numba's ahead-of-time compiler (:mod:`aftc_companion.io.kernels` finds it, checks that
    it was built from this code, and hands it to :func:`use_aot` before any kernel module is
    imported). The process then imports neither numba nor llvmlite (125 MB resident less, measured
    2026-12-22) and nothing compiles in it, ever. The daemon (``aftc run``) runs this way when
    the build is there.
``aot-checked``
    ``aot`` with each call's arguments checked against the kernel's declared signature first:
    the extension's wrappers convert nothing and check nothing (a float array passed for an int
    array is read as ints, a list crashes the process), so the tests run the daemon's paths this
    way to prove that every call site passes what the signature says.

Only the kernels called from Python have a ``signature`` (they are exported); the others are
compiled into those that call them. The signature notation (:func:`parse_signature`)::

    (f8[:, ::1], i8, f8, b1, node[::1]) -> (i8, f8)

scalars ``f8 f4 i8 i4 u8 u4 u1 b1``; arrays ``<dtype>[<dims>]``, the last dimension ``::1`` for a
C-contiguous array (every other ``:``), all ``:`` for any layout; record dtypes by the names
given in ``records``; results ``void``, a scalar or a tuple of scalars. This module imports
nothing outside the standard library until a kernel is defined in ``jit`` mode.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "kernel",
    "KernelSpec",
    "KernelModeError",
    "ArgSpec",
    "Signature",
    "parse_signature",
    "registry",
    "mode",
    "use_aot",
    "JIT_OPTIONS",
    "MODES",
]

#: numba's options for every kernel (the ahead-of-time build compiles with the same error model).
JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}
MODES = ("jit", "aot", "aot-checked")


class KernelModeError(RuntimeError):
    """The kernels cannot run the way asked (mode fixed already, a kernel missing from a build,
    a kernel called from Python that is compiled only into others)."""


_SCALARS = {"f8": "float64", "f4": "float32", "i8": "int64", "i4": "int32", "u8": "uint64", "u4": "uint32", "u1": "uint8", "b1": "bool"}
_ARRAY = re.compile(r"^(\w+)\[([:, 1]*)\]$")


@dataclass(frozen=True)
class ArgSpec:
    """One argument or result type of a signature: a scalar (``dims`` 0) or an array."""

    dtype: str  # a scalar code of _SCALARS, or a record name
    dims: int = 0
    contiguous: bool = False  # C-contiguous (the last dimension ::1)

    @property
    def is_array(self) -> bool:
        return self.dims > 0

    def numpy_dtype(self, records: Mapping[str, Any]):
        """Its (element) dtype as NumPy's: a scalar code's, or the record's of that name."""
        import numpy as np

        return np.dtype(records[self.dtype]) if self.dtype in records else np.dtype(_SCALARS[self.dtype])


@dataclass(frozen=True)
class Signature:
    """A parsed kernel signature: argument types and result types (empty: void; one: a scalar;
    several: a tuple)."""

    args: tuple[ArgSpec, ...]
    results: tuple[ArgSpec, ...]
    tuple_result: bool = False


def _parse_type(text: str, records: Mapping[str, Any]) -> ArgSpec:
    text = text.strip()
    if text in _SCALARS:
        return ArgSpec(text)
    m = _ARRAY.match(text.replace(" ", ""))
    if m is None:
        raise ValueError(f"not a kernel type: {text!r}")
    dtype, dims = m.group(1), m.group(2).split(",")
    if dtype not in _SCALARS and dtype not in records:
        raise ValueError(f"unknown dtype {dtype!r} in {text!r} (records: {sorted(records)})")
    if any(d not in (":", "::1") for d in dims) or "::1" in dims[:-1]:
        raise ValueError(f"array dimensions are ':' or a last '::1', got {text!r}")
    return ArgSpec(dtype, len(dims), dims[-1] == "::1")


def _split_top(text: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur)
    return parts


def parse_signature(text: str, records: Mapping[str, Any] | None = None) -> Signature:
    """``"(args) -> result"`` in the notation of the module docstring; ValueError when malformed."""
    records = records or {}
    head, sep, tail = text.partition("->")
    head, tail = head.strip(), tail.strip()
    if not sep or not (head.startswith("(") and head.endswith(")")):
        raise ValueError(f"a kernel signature is '(args) -> result', got {text!r}")
    args = tuple(_parse_type(a, records) for a in _split_top(head[1:-1]))
    if tail == "void":
        return Signature(args, ())
    if tail.startswith("(") and tail.endswith(")"):
        results = tuple(_parse_type(r, records) for r in _split_top(tail[1:-1]))
        if any(r.is_array for r in results):
            raise ValueError(f"a kernel returns scalars only, got {text!r}")
        return Signature(args, results, tuple_result=True)
    result = _parse_type(tail, records)
    if result.is_array:
        raise ValueError(f"a kernel returns scalars only, got {text!r}")
    return Signature(args, (result,))


@dataclass(frozen=True)
class KernelSpec:
    """One kernel as defined: its module, name, Python function and (exported ones) signature."""

    module: str
    name: str
    pyfunc: Callable
    signature: str | None = None
    records: Mapping[str, Any] = field(default_factory=dict)

    @property
    def export_name(self) -> str:
        """Its name in the ahead-of-time extension: ``diagnosis_nominal___sample_step``."""
        return f"{self.module.removeprefix('aftc_companion.core.').replace('.', '_')}__{self.name}"

    @property
    def qualified_name(self) -> str:
        return f"{self.module}.{self.name}"

    def parsed(self) -> Signature:
        if self.signature is None:
            raise KernelModeError(f"{self.qualified_name} has no signature: it is compiled into other kernels only")
        return parse_signature(self.signature, self.records)


_registry: list[KernelSpec] = []
_state: dict[str, Any] = {"mode": None, "module": None}


def registry() -> tuple[KernelSpec, ...]:
    """Every kernel defined so far in this process, in the order of definition."""
    return tuple(_registry)


def mode() -> str | None:
    """How this process runs its kernels (``jit``, ``aot``, ``aot-checked``); None while no
    kernel is defined and nothing was chosen (the first kernel then fixes ``jit``)."""
    return _state["mode"]


def use_aot(module: Any, *, checked: bool = False) -> None:
    """Run every kernel from ``module``, the ahead-of-time extension (``checked``: each call's
    arguments checked first). Only before the first kernel is defined; KernelModeError after."""
    if _state["mode"] is not None or _registry:
        raise KernelModeError(f"the kernels already run as {_state['mode'] or 'jit'}: choose before importing any kernel module")
    _state["mode"] = "aot-checked" if checked else "aot"
    _state["module"] = module


def _inside_only(spec: KernelSpec) -> Callable:
    def call(*args, **kwargs):
        raise KernelModeError(f"{spec.qualified_name} is compiled into the ahead-of-time kernels that call it and cannot be called from Python; give it a signature to export it")

    call.__name__ = spec.name
    call.__doc__ = spec.pyfunc.__doc__
    return call


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) or (hasattr(x, "dtype") and getattr(x, "shape", None) == () and x.dtype.kind in "iu")


def _checker(spec: KernelSpec, records: Mapping[str, Any]) -> Callable[[tuple], str | None]:
    import numpy as np

    sig = spec.parsed()
    checks = []
    for i, a in enumerate(sig.args):
        if a.is_array:
            want = a.numpy_dtype(records)

            def check(x, i=i, a=a, want=want):
                if type(x) is not np.ndarray:
                    return f"argument {i} must be a numpy array, got {type(x).__name__}"
                if x.dtype != want or x.ndim != a.dims:
                    return f"argument {i} must be {want}[{a.dims}d], got {x.dtype}[{x.ndim}d]"
                if a.contiguous and not x.flags.c_contiguous:
                    return f"argument {i} must be C-contiguous"
                return None
        elif a.dtype == "b1":
            def check(x, i=i):
                return None if isinstance(x, (bool, np.bool_)) else f"argument {i} must be a bool, got {type(x).__name__}"
        elif a.dtype.startswith(("i", "u")):
            def check(x, i=i):
                return None if _is_int(x) else f"argument {i} must be an int, got {type(x).__name__}"
        else:
            def check(x, i=i):
                ok = isinstance(x, float) or _is_int(x) or (hasattr(x, "dtype") and getattr(x, "shape", None) == () and x.dtype.kind == "f")
                return None if ok else f"argument {i} must be a float, got {type(x).__name__}"
        checks.append(check)

    def run(args: tuple) -> str | None:
        if len(args) != len(checks):
            return f"{len(checks)} arguments expected, got {len(args)}"
        for c, x in zip(checks, args):
            why = c(x)
            if why is not None:
                return why
        return None

    return run


def _checked(spec: KernelSpec, fn: Callable) -> Callable:
    check = _checker(spec, spec.records)

    def call(*args):
        why = check(args)
        if why is not None:
            raise TypeError(f"{spec.qualified_name}{spec.signature}: {why}")
        return fn(*args)

    call.__name__ = spec.name
    call.__doc__ = spec.pyfunc.__doc__
    return call


def kernel(signature: str | None = None, *, records: Mapping[str, Any] | None = None) -> Callable[[Callable], Callable]:
    """Define a compiled kernel; ``signature`` exports it (callable from Python in every mode).

    In ``jit`` mode the function is ``numba.njit(**JIT_OPTIONS)`` of it, exactly as before this
    module existed (no signature is imposed: numba specialises on the types it meets, and the
    simulator's kernels call these with their own). In ``aot`` mode an exported kernel is the
    extension's function; one without a signature can only be called by other kernels.
    """
    recs = dict(records or {})
    if signature is not None:
        parse_signature(signature, recs)  # a malformed signature fails at definition, in every mode

    def wrap(fn: Callable) -> Callable:
        spec = KernelSpec(fn.__module__, fn.__name__, fn, signature, recs)
        if _state["mode"] is None:
            _state["mode"] = "jit"
        _registry.append(spec)
        if _state["mode"] == "jit":
            from numba import njit

            return njit(**JIT_OPTIONS)(fn)
        if signature is None:
            return _inside_only(spec)
        compiled = getattr(_state["module"], spec.export_name, None)
        if compiled is None:
            raise KernelModeError(f"the ahead-of-time kernels lack {spec.export_name} ({spec.qualified_name}): rebuild them with aftc warm-up")
        return _checked(spec, compiled) if _state["mode"] == "aot-checked" else compiled

    return wrap
