"""A non-editable install: the project's wheel in a fresh virtual environment, run from a
folder outside the clone (issue 8, item 5).

The wheel is built offline (``pip wheel --no-build-isolation``, with the test environment's
setuptools) from a copy of the working tree, so the clone gets no ``build/`` directory and
nothing stale from one can reach the wheel. The new environment has no pip and none of the
dependencies of its own: it installs the wheel with this environment's pip (``pip --python``),
and only after that sees this environment's site-packages through a ``.pth`` line. A path
in a ``.pth`` file is appended to ``sys.path`` as it is, without reading the ``.pth`` files
inside it, so the editable install's finder there never runs and the project can only be
imported from the wheel.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from aftc_companion.core.diagnosis import Method
from aftc_companion.io.models import model_names

from .mavlink_peers import LOCALHOST, REPO_ROOT

#: setuptools that reads this pyproject.toml (PEP 639 ``license = "MIT"``).
MIN_SETUPTOOLS = (77,)
BUILD_TIMEOUT_S = 120.0
COMMAND_TIMEOUT_S = 120.0
#: What ``python -m venv`` gets to run in (it makes no network access).
VENV_TIMEOUT_S = 60.0
MODELS_IN_WHEEL = "aftc_companion/models/"
FAULT = "hard_over:2@1.5"  # the paper's 2 deg hard-over, 1.5 s into a 3 s run
FAULT_T_S = 1.5
DEMO_DURATION_S = 2.5
#: Not copied into the build tree: version control, environments and build output.
_NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", "out")


def _run(argv: list[str], *, cwd: Path, timeout_s: float, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout_s, check=False)


def _free_udp_ports(count: int) -> list[int]:
    """Distinct UDP ports on 127.0.0.1 that were free a moment ago (held together while chosen)."""
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    try:
        for s in sockets:
            s.bind((LOCALHOST, 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def _setuptools_version() -> tuple[int, ...] | None:
    try:
        return tuple(int(p) for p in importlib.metadata.version("setuptools").split(".")[:2] if p.isdigit())
    except importlib.metadata.PackageNotFoundError:
        return None


def _site_packages(python: Path | str, cwd: Path) -> list[str]:
    """purelib and platlib of an interpreter (one path when they are the same)."""
    code = "import json, sysconfig; p = sysconfig.get_paths(); print(json.dumps(sorted({p['purelib'], p['platlib']})))"
    done = _run([str(python), "-c", code], cwd=cwd, timeout_s=VENV_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The project's wheel, built offline from a copy of the working tree."""
    found = _setuptools_version()
    if found is None or found < MIN_SETUPTOOLS:
        pytest.skip(f"an offline wheel build needs setuptools>={MIN_SETUPTOOLS[0]} here (found {found}); pip install -e '.[test]'")
    root = tmp_path_factory.mktemp("build")
    source = root / "src"
    shutil.copytree(REPO_ROOT, source, ignore=_NOT_SOURCE)
    out = root / "wheelhouse"
    argv = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "--disable-pip-version-check", "-q", "-w", str(out), str(source)]
    done = _run(argv, cwd=root, timeout_s=BUILD_TIMEOUT_S)
    assert done.returncode == 0, f"pip wheel failed:\n{done.stdout}\n{done.stderr}"
    (built,) = out.glob("aftc_companion-*.whl")
    return built


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> dict[str, object]:
    """A fresh virtual environment with the wheel installed; returns its python, aftc and env."""
    root = tmp_path_factory.mktemp("venv")
    venv = root / "venv"
    done = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=root, timeout_s=VENV_TIMEOUT_S)
    if done.returncode != 0:
        pytest.skip(f"cannot create a virtual environment here: {done.stderr.strip()}")
    python = venv / "bin" / "python"
    argv = [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "--disable-pip-version-check", "-q", str(wheel)]
    done = _run(argv, cwd=root, timeout_s=BUILD_TIMEOUT_S)
    assert done.returncode == 0, f"pip install of the wheel failed:\n{done.stdout}\n{done.stderr}"
    # The dependencies, already installed here; after the install, so pip never saw them.
    ours = _site_packages(sys.executable, root)
    theirs = _site_packages(python, root)
    Path(theirs[0], "_test_install_dependencies.pth").write_text("".join(f"{p}\n" for p in ours), encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON") and k not in {"AFTC_MODELS_DIR", "VIRTUAL_ENV"}}
    elsewhere = root / "elsewhere"  # the working directory: not the clone, not its parent
    elsewhere.mkdir()
    return {"python": python, "aftc": venv / "bin" / "aftc", "env": env, "cwd": elsewhere, "site": Path(theirs[0])}


def test_wheel_carries_the_models_and_their_manifests(wheel):
    with zipfile.ZipFile(wheel) as zf:
        shipped = {n[len(MODELS_IN_WHEEL):]: zf.read(n) for n in zf.namelist() if n.startswith(MODELS_IN_WHEEL)}
    needed = {name for method in Method for name in model_names(method).values()}
    for name in needed:
        assert f"{name}.onnx.gz" in shipped, f"{name}.onnx.gz is not in {wheel.name}"
        assert f"{name}.manifest.json" in shipped, f"{name}.manifest.json is not in {wheel.name}"
    source = REPO_ROOT / "models"
    for path in source.iterdir():
        if path.name.endswith((".onnx.gz", ".manifest.json")):
            assert path.name in shipped, f"models/{path.name} is not in {wheel.name}"
            assert shipped[path.name] == path.read_bytes(), f"{path.name} in {wheel.name} differs from models/"


def test_the_installed_copy_is_the_one_imported(installed):
    code = "import aftc_companion, sitl_shim, aftc_companion.models as m; print(aftc_companion.__file__); print(sitl_shim.__file__); print(m.__file__)"
    done = _run([str(installed["python"]), "-c", code], cwd=installed["cwd"], env=installed["env"], timeout_s=COMMAND_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    for line in done.stdout.splitlines():
        assert Path(line).is_relative_to(installed["site"]), f"imported from {line}, not from the wheel"


def test_installed_simulate_detects_the_fault(installed):
    argv = [str(installed["aftc"]), "simulate", "--controller", "aftc", "--fault", FAULT, "--json", "-"]
    done = _run(argv, cwd=installed["cwd"], env=installed["env"], timeout_s=COMMAND_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    detections = json.loads(done.stdout)["detections"]
    assert any(d["kind"] == "hard_over" and d["t_s"] >= FAULT_T_S for d in detections), detections


def test_installed_demo_runs(installed):
    gcs_port, onboard_port = _free_udp_ports(2)  # the local ports: 0, the system picks
    argv = [
        str(installed["aftc"]), "demo", "--lockstep", "--quiet", "--duration", str(DEMO_DURATION_S), "--fault", FAULT,
        "--gcs-port", str(gcs_port), "--gcs-local-port", "0", "--onboard-port", str(onboard_port), "--onboard-local-port", "0",
    ]
    done = _run(argv, cwd=installed["cwd"], env=installed["env"], timeout_s=COMMAND_TIMEOUT_S)
    assert done.returncode == 0, f"aftc demo exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
