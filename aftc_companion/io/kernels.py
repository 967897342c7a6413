"""The core's kernels built ahead of time: where ``aftc warm-up`` puts them, whether a build is
this code's, and running a process on one (:func:`select`).

A build is two files in one folder: the extension ``_aftc_kernels.<abi>.so`` (numba's pycc
output, :mod:`aftc_companion.research.kernel_build`) and ``_aftc_kernels.json``, its manifest:
the build key, the versions it was built with, the exported kernels and their signatures. The
key is a SHA-256 over every source file of ``aftc_companion.core``, the kernel modules outside
it (``KERNEL_MODULES``) and the versions of Python, NumPy and numba: any change to those, or an
upgrade, makes the build stale, and a process asked for ``auto`` then runs numba's JIT instead
(and says so) until ``aftc warm-up`` runs again (``make`` does it whenever one of those files
changed).

The build folder (also the forests' array cache, :mod:`aftc_companion.io.forest_cache`) is,
first match wins: ``$AFTC_BUILD_DIR``; ``aftc_companion/_build/`` beside the installed package
(where the warm-up writes when it may); ``$XDG_CACHE_HOME/aftc-companion`` (default
``~/.cache``), where it writes otherwise.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import platform
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from aftc_companion.core import kernels as K

__all__ = [
    "MODULE_NAME",
    "BUILD_FORMAT",
    "KERNEL_MODULES",
    "KERNELS_ENV",
    "BUILD_DIR_ENV",
    "KernelBuild",
    "build_key",
    "search_dirs",
    "writable_dir",
    "find_build",
    "select",
    "extension_filename",
]

MODULE_NAME = "_aftc_kernels"
#: The manifest's layout and the build's conventions; a change makes every build stale.
BUILD_FORMAT = 1
#: The modules that define kernels (a test holds the list to the tree): the core's, and the
#: link's sample lane.
KERNEL_MODULES = (
    "aftc_companion.core.control",
    "aftc_companion.core.features",
    "aftc_companion.core.trees",
    "aftc_companion.core.witness",
    "aftc_companion.core.tracker",
    "aftc_companion.core.diagnosis.model_free",
    "aftc_companion.core.diagnosis.imu_vote",
    "aftc_companion.core.diagnosis.nominal",
    "aftc_companion.core.estimator",
    "aftc_companion.io.sample_lane",
)
#: How a process that calls :func:`select` runs its kernels: auto (default), aot, aot-checked, jit.
KERNELS_ENV = "AFTC_KERNELS"
#: A build folder searched first, and written by the warm-up when set.
BUILD_DIR_ENV = "AFTC_BUILD_DIR"


@dataclass(frozen=True)
class KernelBuild:
    """A build found on disk: its folder, extension file and manifest."""

    directory: Path
    extension: Path
    manifest: dict


def _core_dir() -> Path:
    return Path(K.__file__).resolve().parent


def _beside_package() -> Path:
    """``aftc_companion/_build/`` of the package this module runs from."""
    return _core_dir().parent / "_build"


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "none"


def build_key() -> str:
    """SHA-256 (hex) of the core's sources, the other kernel modules' (``KERNEL_MODULES``) and
    the versions a build depends on."""
    import numpy as np

    h = hashlib.sha256()
    h.update(f"format {BUILD_FORMAT}\n".encode())
    h.update(f"python {sys.implementation.cache_tag} {platform.machine()} {sys.platform}\n".encode())
    h.update(f"numpy {np.__version__} numba {_version('numba')} llvmlite {_version('llvmlite')}\n".encode())
    root = _core_dir()
    package = root.parent
    outside = [package / Path(*name.split(".")[1:]).with_suffix(".py") for name in KERNEL_MODULES if not name.startswith("aftc_companion.core.")]
    for path in [*sorted(root.rglob("*.py")), *outside]:
        h.update(path.relative_to(package).as_posix().encode() + b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def extension_filename() -> str:
    """The extension's file name for this interpreter (``_aftc_kernels.cpython-311-x86_64-linux-gnu.so``)."""
    return MODULE_NAME + importlib.machinery.EXTENSION_SUFFIXES[0]


def search_dirs() -> list[Path]:
    """The build folders looked in, in order."""
    dirs = []
    env = os.environ.get(BUILD_DIR_ENV)
    if env:
        dirs.append(Path(env))
    dirs.append(_beside_package())
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    dirs.append(Path(cache) / "aftc-companion")
    return dirs


def writable_dir() -> Path:
    """Where the warm-up writes: ``$AFTC_BUILD_DIR``, else beside the package when it may write
    there, else the user's cache."""
    env = os.environ.get(BUILD_DIR_ENV)
    if env:
        return Path(env)
    beside = _beside_package()
    parent = beside if beside.exists() else beside.parent
    if os.access(parent, os.W_OK | os.X_OK):
        return beside
    return search_dirs()[-1]


def _read_build(directory: Path, key: str) -> tuple[KernelBuild | None, str]:
    ext = directory / extension_filename()
    man = directory / f"{MODULE_NAME}.json"
    if not ext.is_file() or not man.is_file():
        return None, f"no build in {directory}"
    try:
        manifest = json.loads(man.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return None, f"unreadable manifest {man}: {exc}"
    if not isinstance(manifest, dict) or manifest.get("format") != BUILD_FORMAT:
        return None, f"{man}: another build format"
    if manifest.get("key") != key:
        return None, f"the build in {directory} is stale (the core or numba/NumPy changed since aftc warm-up)"
    if manifest.get("extension") != ext.name:
        return None, f"{man} names another extension"
    return KernelBuild(directory, ext, manifest), "ok"


def find_build() -> tuple[KernelBuild | None, str]:
    """The first usable build of :func:`search_dirs`, or None and why none is."""
    key = build_key()
    reasons = []
    for d in search_dirs():
        build, why = _read_build(d, key)
        if build is not None:
            return build, why
        reasons.append(why)
    stale = [r for r in reasons if "stale" in r]
    return None, (stale[0] if stale else "no ahead-of-time build (run aftc warm-up)")


def _load(build: KernelBuild):
    spec = importlib.util.spec_from_file_location(MODULE_NAME, build.extension)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {build.extension}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    missing = [e["export"] for e in build.manifest.get("kernels", []) if not hasattr(module, e["export"])]
    if missing:
        raise ImportError(f"{build.extension} lacks {', '.join(missing)}")
    return module


def select(requested: str | None = None) -> tuple[str, str]:
    """Fix how this process runs the core's kernels, before any kernel module is imported:
    ``requested`` (default ``$AFTC_KERNELS``, else ``auto``) is ``jit``, ``aot``, ``aot-checked``
    or ``auto`` (the build when there is a usable one, else JIT). Returns (the mode in force, why).

    Raises ValueError for an unknown mode and RuntimeError when ``aot`` is asked for and no
    usable build exists (or the mode was fixed already, another way).
    """
    requested = requested or os.environ.get(KERNELS_ENV) or "auto"
    if requested not in (*K.MODES, "auto"):
        raise ValueError(f"{KERNELS_ENV} must be auto, jit, aot or aot-checked, got {requested!r}")
    current = K.mode()
    if current is not None:
        if requested in ("auto", current):
            return current, "fixed earlier in this process"
        raise RuntimeError(f"the kernels already run as {current}, not {requested}: choose before importing the core")
    if requested == "jit":
        return "jit", "asked for"
    build, why = find_build()
    if build is not None:
        try:
            module = _load(build)
        except ImportError as exc:
            build, why = None, f"the build in {build.directory} does not load: {exc}"
    if build is None:
        if requested != "auto":
            raise RuntimeError(f"{requested} kernels asked for, but {why}")
        return "jit", why
    K.use_aot(module, checked=requested == "aot-checked")
    return K.mode(), f"built {build.manifest.get('built', '?')} in {build.directory}"
