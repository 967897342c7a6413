"""The forests' array cache: a verified model's tree arrays, kept so that the next load need not
parse its ONNX graph again.

Parsing the 10.7 MB witness classifier and building its 4.1 MB of node records took 0.26 s and
raised the daemon's peak memory by 105 MB (measured 2026-12-22: 60 -> 165 MB), two thirds of it
NumPy's temporaries over 147 508 nodes and 370 000 leaf weights. Once a model file has been
verified against its manifest and parsed, its arrays are written here (``aftc warm-up`` does it
for the shipped models); a later load that finds the very same stored file (its SHA-256) reads
them back in a few milliseconds instead.

An entry is ``<build folder>/forests/<sha256 of the stored model file>.npz`` (the build folder of
:mod:`aftc_companion.io.kernels`), written atomically, read with ``allow_pickle=False`` (NumPy's
format holds no code), holding the node records, roots and leaf weights and one JSON string: the
cache format, the SHA-256 of the stored file and of the ONNX inside it, and the graph's
:class:`~aftc_companion.core.forest.GraphInfo`. What comes back is checked as a parsed model is:
the graph against its manifest (the loader does that), the arrays by
:meth:`~aftc_companion.core.trees.TreeArrays.from_arrays`, so a damaged or forged entry cannot
send the walk out of its arrays; any problem means the entry is ignored and the ONNX parsed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from aftc_companion.core.forest import GraphInfo
from aftc_companion.core.trees import TreeArrays
from aftc_companion.io.kernels import search_dirs, writable_dir

__all__ = ["CACHE_FORMAT", "cache_path", "read_entry", "write_entry"]

CACHE_FORMAT = 1


def _name(source_sha256: str) -> str:
    if len(source_sha256) != 64 or any(c not in "0123456789abcdef" for c in source_sha256):
        raise ValueError(f"not a SHA-256: {source_sha256!r}")
    return f"{source_sha256}.npz"


def cache_path(source_sha256: str) -> Path:
    """Where the warm-up writes the entry of the stored model file with this SHA-256."""
    return writable_dir() / "forests" / _name(source_sha256)


def read_entry(source_sha256: str, onnx_sha256: str) -> tuple[TreeArrays, GraphInfo] | None:
    """The cached arrays and graph info of a stored model file, or None when no folder holds a
    sound entry for it (missing, unreadable, another format, another model, arrays that fail
    :meth:`TreeArrays.from_arrays`)."""
    name = _name(source_sha256)
    for d in search_dirs():
        path = d / "forests" / name
        if not path.is_file():
            continue
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode("utf-8"))
                if meta.get("format") != CACHE_FORMAT or meta.get("source_sha256") != source_sha256 or meta.get("onnx_sha256") != onnx_sha256:
                    continue
                g = meta["graph"]
                info = GraphInfo(
                    task=g["task"], n_features=int(g["n_features"]), n_estimators=int(g["n_estimators"]),
                    classes=None if g["classes"] is None else tuple(int(c) for c in g["classes"]),
                    input_name=str(g["input_name"]), output_name=str(g["output_name"]),
                    opset={str(k): int(v) for k, v in g["opset"].items()}, metadata=dict(g["metadata"]), exact_format=bool(g["exact_format"]),
                )
                trees = TreeArrays.from_arrays(z["nodes"], z["roots"], z["values"], bool(meta["binary"]), info.n_features)
            return trees, info
    return None


def write_entry(source_sha256: str, onnx_sha256: str, trees: TreeArrays, info: GraphInfo) -> Path:
    """Write the entry of a verified, parsed model file (atomically: a reader never sees half of
    one); OSError when the build folder cannot be written."""
    path = cache_path(source_sha256)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": CACHE_FORMAT, "source_sha256": source_sha256, "onnx_sha256": onnx_sha256, "binary": trees.binary, "graph": dataclasses.asdict(info)}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, nodes=trees.nodes, roots=trees.roots, values=trees.values, meta=np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path
