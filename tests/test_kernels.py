"""The core's kernels two ways: numba's JIT, and the ahead-of-time build that ``aftc warm-up`` makes.

The build is checked where it matters: the daemon's own paths run in ``aot-checked`` mode (each
call's arguments against its signature) give the bytes numba's JIT gives, and a daemon process on
the build imports neither numba nor llvmlite. Where no build exists (``make test`` always makes
one) those tests skip, saying so.
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from aftc_companion.core import kernels as K
from aftc_companion.io import kernels as io_kernels
from aftc_companion.io.kernels import KERNEL_MODULES

ROOT = Path(__file__).resolve().parent.parent
CHILD_TIMEOUT_S = 300.0  # a cold numba cache compiles the JIT side


def _build_or_skip() -> io_kernels.KernelBuild:
    build, why = io_kernels.find_build()
    if build is None:
        pytest.skip(f"no ahead-of-time kernels here: {why}")
    return build


def _child(code: str, mode: str, **env) -> dict:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=CHILD_TIMEOUT_S,
                          env=dict(os.environ, AFTC_KERNELS=mode, **env), cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --- the signature notation ---------------------------------------------------------------


def test_signatures_parse_scalars_arrays_records_and_tuples():
    sig = K.parse_signature("(f8[:, ::1], i8, f8, b1, node[::1], f8[:]) -> (i8, f8)", {"node": np.dtype([("a", np.float32)])})
    assert [(a.dtype, a.dims, a.contiguous) for a in sig.args] == [("f8", 2, True), ("i8", 0, False), ("f8", 0, False), ("b1", 0, False), ("node", 1, True), ("f8", 1, False)]
    assert sig.tuple_result and [r.dtype for r in sig.results] == ["i8", "f8"]
    assert K.parse_signature("() -> void").results == ()
    assert K.parse_signature("(f8[::1]) -> b1").results[0].dtype == "b1"


@pytest.mark.parametrize("bad", ["f8 -> f8", "(f8) f8", "(f9) -> void", "(f8[::1, :]) -> void", "(f8) -> f8[:]", "(rec[:]) -> void", "(f8[x]) -> void"])
def test_malformed_signatures_are_refused_at_definition(bad):
    with pytest.raises(ValueError):
        K.parse_signature(bad)
    with pytest.raises(ValueError):
        K.kernel(bad)


def test_the_build_lists_every_kernel_module():
    """KERNEL_MODULES (what the build imports, and its key hashes) is every module that defines a kernel."""
    found = set()
    for path in (ROOT / "aftc_companion").rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and any(isinstance(d, ast.Call) and getattr(d.func, "id", None) == "kernel" for d in node.decorator_list):
                found.add(".".join(path.relative_to(ROOT).with_suffix("").parts))
    assert found == set(KERNEL_MODULES)


def test_exported_kernels_have_unique_names_and_valid_signatures():
    import importlib

    for name in KERNEL_MODULES:
        importlib.import_module(name)
    specs = [s for s in K.registry() if s.signature is not None]
    assert len(specs) >= 10
    assert len({s.export_name for s in specs}) == len(specs)
    for s in specs:
        s.parsed()


def test_build_key_changes_with_a_core_source(tmp_path, monkeypatch):
    key = io_kernels.build_key()
    assert key == io_kernels.build_key() and len(key) == 64
    package = tmp_path / "aftc_companion"
    core = package / "core"
    shutil.copytree(ROOT / "aftc_companion" / "core", core, ignore=shutil.ignore_patterns("__pycache__"))
    (package / "io").mkdir()
    shutil.copy(ROOT / "aftc_companion" / "io" / "sample_lane.py", package / "io" / "sample_lane.py")
    monkeypatch.setattr(io_kernels, "_core_dir", lambda: core)
    assert io_kernels.build_key() == key
    (core / "tracker.py").write_text((core / "tracker.py").read_text() + "\n# changed\n")
    changed = io_kernels.build_key()
    assert changed != key
    (package / "io" / "sample_lane.py").write_text((package / "io" / "sample_lane.py").read_text() + "\n# changed\n")
    assert io_kernels.build_key() not in (key, changed)


def test_a_stale_or_foreign_build_is_not_taken(tmp_path):
    build = _build_or_skip()
    for name in (build.extension.name, "_aftc_kernels.json"):
        shutil.copy(build.directory / name, tmp_path / name)
    key = io_kernels.build_key()
    assert io_kernels._read_build(tmp_path, key)[0] is not None
    manifest = json.loads((tmp_path / "_aftc_kernels.json").read_text())
    (tmp_path / "_aftc_kernels.json").write_text(json.dumps({**manifest, "key": "0" * 64}))
    got, why = io_kernels._read_build(tmp_path, key)
    assert got is None and "stale" in why
    (tmp_path / "_aftc_kernels.json").write_text("{not json")
    assert io_kernels._read_build(tmp_path, key)[0] is None


def test_select_refuses_unknown_modes_and_a_late_change():
    with pytest.raises(ValueError, match="AFTC_KERNELS"):
        io_kernels.select("fast")
    import aftc_companion.core.tracker  # noqa: F401  (this process runs the JIT)

    assert io_kernels.select("auto")[0] == "jit"
    with pytest.raises(RuntimeError, match="already run as jit"):
        io_kernels.select("aot")


# --- the build itself -------------------------------------------------------------------------

_DAEMON_PATHS = """
import hashlib, json, math, sys
from aftc_companion.io.kernels import select
mode, why = select()
from aftc_companion.core.diagnosis import DiagnoserConfig
from aftc_companion.core.diagnosis.warmup import warm_up_digest
from aftc_companion.core.features import all_finite
from aftc_companion.core.control import Leso3
from aftc_companion.io.models import load_models
import numpy as np
out = {"mode": mode, "digest": {m: warm_up_digest(load_models(m), DiagnoserConfig.for_method(m)) for m in ("ours", "paper")}}
leso = Leso3(100.0, 2.0, 1e-3)
out["leso"] = [leso.update(math.sin(0.01 * k), 0.1) for k in range(50)]
out["finite"] = [all_finite(np.arange(5.0)[::2]), all_finite(np.array([1.0, np.nan]))]
out["numba"] = sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite"))
print(json.dumps(out))
"""


def test_the_build_gives_the_jit_bytes_on_the_daemon_paths_with_every_call_as_declared():
    _build_or_skip()
    jit = _child(_DAEMON_PATHS, "jit")
    aot = _child(_DAEMON_PATHS, "aot-checked")
    assert jit["mode"] == "jit" and aot["mode"] == "aot-checked"
    assert aot["digest"] == jit["digest"]
    assert aot["leso"] == jit["leso"] and aot["finite"] == jit["finite"] == [True, False]
    assert aot["numba"] == [] and "numba" in jit["numba"]


def test_in_aot_mode_a_kernel_compiled_into_others_cannot_be_called_and_wrong_arguments_are_refused():
    _build_or_skip()
    code = """
    import json
    import numpy as np
    from aftc_companion.io.kernels import select
    select()
    from aftc_companion.core import witness, tracker
    from aftc_companion.core.kernels import KernelModeError
    out = {}
    try:
        witness._baseline(np.zeros(300))
    except KernelModeError as exc:
        out["inside"] = str(exc)
    try:
        witness.witness_glr(np.zeros(300, dtype=np.float32))
    except TypeError as exc:
        out["dtype"] = str(exc)
    try:
        witness.witness_glr(np.zeros(600)[::2])
    except TypeError as exc:
        out["layout"] = str(exc)
    try:
        tracker.tracker_step(np.zeros(19), np.zeros(15), 0.1, 0.0, 0.1, 0.0, True, 0.0, np.zeros(7))
    except TypeError as exc:
        out["scalar"] = str(exc)
    out["ok"] = witness.witness_glr(np.zeros(1000))
    print(json.dumps(out))
    """
    out = _child(code, "aot-checked")
    assert "cannot be called from Python" in out["inside"]
    assert "float64" in out["dtype"] and "C-contiguous" in out["layout"] and "must be a float" in out["scalar"]
    assert out["ok"] == 0.0
