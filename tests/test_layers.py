"""The house's layers, read from the code with ``ast``: one direction of dependence, no cycles.

From the bottom up (``docs/architecture.md``):

=================  ============================================  =============================
layer              packages                                      may import (of ours)
=================  ============================================  =============================
core               ``aftc_companion.core``                       core
io                 ``aftc_companion.io``                         core
shim               ``sitl_shim`` (not its ``mavlink``)           core
apps               ``aftc_companion.apps``                       core, io
shim-mavlink       ``sitl_shim.mavlink``                         core, io, shim
research           ``aftc_companion.research``                   core, io, shim
=================  ============================================  =============================

Every layer also imports itself and the root package (``aftc_companion``, which holds only the
version). The command line (``aftc_companion.apps.cli``) alone reaches research and the
simulated vehicle, and only lazily, inside the function that runs the command.
"""

from __future__ import annotations

import ast
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOP_PACKAGES = ("aftc_companion", "sitl_shim")

#: layer -> module prefixes, most specific first wins (see layer_of)
LAYER_PREFIXES = {
    "root": ("aftc_companion",),
    "models": ("aftc_companion.models",),
    "core": ("aftc_companion.core",),
    "io": ("aftc_companion.io",),
    "apps": ("aftc_companion.apps",),
    "research": ("aftc_companion.research",),
    "shim": ("sitl_shim",),
    "shim-mavlink": ("sitl_shim.mavlink",),
}
ALLOWED = {
    "root": set(),
    "models": set(),
    "core": set(),
    "io": {"core"},
    "shim": {"core"},
    "apps": {"core", "io"},
    "shim-mavlink": {"core", "io", "shim"},
    "research": {"core", "io", "shim"},
}
#: (module, layer) pairs allowed only inside a function body (a lazy import)
LAZY_ONLY = {("aftc_companion.apps.cli", "research"), ("aftc_companion.apps.cli", "shim-mavlink")}


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module (the longest prefix that is one of ours)
    line: int
    lazy: bool  # inside a function body


def layer_of(module: str) -> str | None:
    best, best_len = None, -1
    for layer, prefixes in LAYER_PREFIXES.items():
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = layer, len(p)
    return best


def violation(imp: Import) -> str | None:
    """Why an import runs against the layers, or None."""
    src, dst = layer_of(imp.source), layer_of(imp.target)
    if src is None or dst is None or dst == src or dst == "root":
        return None
    if (imp.source, dst) in LAZY_ONLY:
        return None if imp.lazy else f"{imp.source} may import {dst} only inside a function"
    if dst not in ALLOWED[src]:
        return f"{src} must not import {dst}"
    return None


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "models":  # installed as aftc_companion.models
        parts = ["aftc_companion", *parts]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def source_files() -> list[Path]:
    files = [p for top in TOP_PACKAGES for p in (ROOT / top).rglob("*.py")]
    files += list((ROOT / "models").glob("*.py"))
    return sorted(f for f in files if "__pycache__" not in f.parts)


def _is_ours(name: str) -> bool:
    return name.split(".")[0] in TOP_PACKAGES


def imports_of(path: Path, known: set[str]) -> list[Import]:
    """Every import of one of our modules in ``path`` (relative ones resolved)."""
    source = module_name(path)
    package = source if path.name == "__init__.py" else source.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[Import] = []

    def add(name: str, node: ast.AST, lazy: bool) -> None:
        if _is_ours(name):
            found.append(Import(source, name, node.lineno, lazy))

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for alias in child.names:
                    add(alias.name, child, lazy)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")
                    base = base[: len(base) - (child.level - 1)]
                    mod = ".".join(base + ([child.module] if child.module else []))
                else:
                    mod = child.module or ""
                for alias in child.names:  # from pkg import module: an import of the module
                    sub = f"{mod}.{alias.name}"
                    add(sub if sub in known else mod, child, lazy)
            visit(child, inner)

    visit(tree, False)
    return found


@pytest.fixture(scope="module")
def graph() -> list[Import]:
    files = source_files()
    known = {module_name(f) for f in files}
    return [imp for f in files for imp in imports_of(f, known)]


def test_every_import_runs_down_the_layers(graph):
    bad = [f"{i.source}:{i.line} imports {i.target}: {why}" for i in graph if (why := violation(i))]
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return out


def test_no_import_cycle(graph):
    edges: dict[str, set[str]] = {}
    for i in graph:
        edges.setdefault(i.source, set()).add(i.target)
    assert _cycles(edges) == []


# The imports issue 8 found running the wrong way (as of its writing), each refused by the rules.
WRONG_WAY = [
    Import("aftc_companion.apps.daemon", "aftc_companion.research.evaluate", 429, True),  # aftc run loaded the simulator
    Import("aftc_companion.apps.cli", "aftc_companion.research.evaluate", 123, False),  # top-level, not lazy
    Import("aftc_companion.research.evaluate", "sitl_shim.mavlink.vehicle", 1, False),
    Import("sitl_shim.faults", "aftc_companion.io.argparsing", 18, False),  # the shim importing the CLI's parsing
    Import("aftc_companion.apps.demo", "aftc_companion.research.evaluate", 311, True),  # a metric from evaluate
    Import("aftc_companion.apps.demo", "sitl_shim.metrics", 324, True),
    Import("aftc_companion.apps.bench", "sitl_shim.scenario", 37, True),
    Import("aftc_companion.core.diagnoser", "aftc_companion.io.artifacts", 48, False),
    Import("aftc_companion.core.tracker", "sitl_shim.kernel", 1, False),
    Import("aftc_companion.io.link", "aftc_companion.apps.daemon", 1, False),
    Import("sitl_shim.scenario", "sitl_shim.mavlink.vehicle", 1, False),
]


@pytest.mark.parametrize("imp", WRONG_WAY, ids=[f"{i.source}->{i.target}" for i in WRONG_WAY])
def test_the_rules_refuse_the_imports_that_ran_the_wrong_way(imp):
    assert violation(imp) is not None


def test_an_import_cycle_is_found():
    # evaluate and holdout imported each other
    edges = {"aftc_companion.research.evaluate": {"aftc_companion.research.holdout"}, "aftc_companion.research.holdout": {"aftc_companion.research.evaluate"}}
    assert _cycles(edges) == [["aftc_companion.research.evaluate", "aftc_companion.research.holdout"]]


def test_the_reader_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    pkg = tmp_path / "aftc_companion" / "apps"
    pkg.mkdir(parents=True)
    f = pkg / "x.py"
    f.write_text("from . import cli\nfrom ..core import tracker\n\ndef run():\n    from aftc_companion.research import evaluate\n", encoding="utf-8")
    monkeypatch.setattr(__import__(__name__, fromlist=["ROOT"]), "ROOT", tmp_path)
    known = {"aftc_companion.apps.cli", "aftc_companion.core.tracker", "aftc_companion.research.evaluate"}
    got = {(i.target, i.lazy) for i in imports_of(f, known)}
    assert got == {("aftc_companion.apps.cli", False), ("aftc_companion.core.tracker", False), ("aftc_companion.research.evaluate", True)}


def test_pyproject_lists_every_package():
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    listed = set(doc["tool"]["setuptools"]["packages"])
    on_disk = {module_name(p) for p in source_files() if p.name == "__init__.py"}
    assert listed == on_disk


def test_core_imports_no_io_library():
    """The numerical core knows no MAVLink, socket, asyncio or clock (house style 1-2)."""
    banned = re.compile(r"^(pymavlink|mavsdk|socket|asyncio|time|subprocess|multiprocessing)(\.|$)")
    bad = []
    for path in source_files():
        if layer_of(module_name(path)) != "core":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            bad += [f"{module_name(path)}:{node.lineno} imports {n}" for n in names if banned.match(n)]
    assert not bad, bad


def _modules_loaded_by(code: str) -> list[str]:
    import subprocess
    import sys

    probe = f"import sys\n{code}\nprint('\\n'.join(sorted(sys.modules)))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT).stdout.split()


def test_the_command_line_builds_its_parser_without_the_heavy_libraries():
    """``aftc --help`` and argument errors do not pay for the forests, the simulator's kernels
    or the training libraries."""
    loaded = _modules_loaded_by("from aftc_companion.apps import cli\ncli.build_parser()")
    heavy = ("onnxruntime", "onnx", "sklearn", "skl2onnx", "numba", "pywt", "numpy", "pymavlink", "sitl_shim.vehicle", "aftc_companion.core.diagnosis")
    assert [m for m in loaded if m in heavy] == []


def test_the_daemon_loads_neither_the_simulator_nor_the_training_libraries():
    loaded = _modules_loaded_by("import aftc_companion.apps.daemon.companion")
    assert "aftc_companion.core.diagnosis" in loaded  # the probe did load the daemon
    assert [m for m in loaded if m.split(".")[0] in ("sitl_shim", "sklearn", "skl2onnx") or m.startswith("aftc_companion.research")] == []
