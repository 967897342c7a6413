"""Test oracles: plain, independent re-computations that the project's code is held to.

:func:`reference_features`
    Eq. 16 features of one window straight from ``pywt.WaveletPacket`` and
    ``scipy.stats``, the oracle of :mod:`aftc_companion.core.features` (it lives in
    :mod:`aftc_companion.research.baselines`, where ``aftc bench`` also uses it as
    the naive path). scipy is a test dependency because of it.
:func:`audit_artifact_directory`
    What is in a model directory, file by file, read as data: every file must be
    a manifest that validates or an ONNX model (plain or gzip) whose SHA-256 and
    size match its manifest and that onnx parses and checks, and no payload,
    decompressed, may be a pickle stream.
"""

from __future__ import annotations

import fnmatch
import gzip
import hashlib
import io
import pickletools
from pathlib import Path

import numpy as np
import onnx
from pydantic import ValidationError

from aftc_companion.io.artifacts import ModelManifest
from aftc_companion.research.baselines import reference_features

__all__ = ["GZIP_MAGIC", "audit_artifact_directory", "is_pickle_stream", "reference_features"]

#: The two bytes every gzip member starts with (RFC 1952).
GZIP_MAGIC = b"\x1f\x8b"
#: Decompressed size the audit reads at most (the largest shipped model is ~71 MB).
MAX_PAYLOAD_BYTES = 512 * 1024 * 1024
_MANIFEST_SUFFIX = ".manifest.json"
_MODEL_SUFFIXES = (".onnx", ".onnx.gz")


# --------------------------------------------------------------------------- features (Eq. 16)


# --------------------------------------------------------------------------- model artifacts


def is_pickle_stream(data: bytes) -> bool:
    """True when ``data`` opens with a complete pickle (any protocol), read by pickletools.

    :func:`pickletools.genops` decodes opcodes without executing any; a stream that
    reaches its STOP opcode is a pickle. An ONNX protobuf fails at once (its first
    byte, a field tag, is no pickle opcode).
    """
    try:
        for _ in pickletools.genops(io.BytesIO(data)):
            pass
    except Exception:  # ValueError (unknown opcode, truncated), and friends
        return False
    return True


def _payload(path: Path) -> bytes:
    """The file's bytes, gunzipped when they are gzip (by content, not by name)."""
    data = path.read_bytes()
    if data[:2] == GZIP_MAGIC:
        with gzip.GzipFile(fileobj=io.BytesIO(data)) as fh:
            data = fh.read(MAX_PAYLOAD_BYTES + 1)
        assert len(data) <= MAX_PAYLOAD_BYTES, f"{path.name}: decompresses past {MAX_PAYLOAD_BYTES} bytes"
    return data


def audit_artifact_directory(directory: str | Path, *, skip: tuple[str, ...] = ()) -> dict[str, ModelManifest]:
    """Check every file under ``directory``; return the manifests by model name.

    ``skip`` holds :func:`fnmatch.fnmatch` patterns of paths relative to ``directory``
    that are not models, such as the models package's ``__init__.py`` and
    ``__pycache__/*``. Every other file
    must be ``<name>.manifest.json`` (valid against :class:`ModelManifest`, naming
    ``<name>``) or the ``<name>.onnx[.gz]`` its manifest names, whose payload matches
    the manifest's size and SHA-256, parses as ONNX and passes ``onnx.checker``; no
    payload, decompressed, may be a pickle stream. Fails by AssertionError naming
    the file.
    """
    directory = Path(directory)
    files = sorted(
        p for p in directory.rglob("*")
        if p.is_file() and not any(fnmatch.fnmatch(p.relative_to(directory).as_posix(), pattern) for pattern in skip)
    )
    manifests: dict[str, ModelManifest] = {}
    for path in files:
        if path.name.endswith(_MANIFEST_SUFFIX):
            try:
                manifest = ModelManifest.model_validate_json(path.read_bytes())
            except ValidationError as exc:
                raise AssertionError(f"{path.name} is not a valid manifest: {exc}") from exc
            assert path.name == manifest.name + _MANIFEST_SUFFIX, f"{path.name} is the manifest of {manifest.name!r}"
            manifests[manifest.name] = manifest
    models: set[str] = set()
    for path in files:
        data = _payload(path)
        assert not is_pickle_stream(data), f"{path.name} holds a pickle stream"
        if path.name.endswith(_MANIFEST_SUFFIX):
            continue
        suffix = next((s for s in _MODEL_SUFFIXES if path.name.endswith(s)), None)
        assert suffix is not None, f"{path.name} is neither a manifest nor an ONNX model"
        name = path.name[: -len(suffix)]
        assert name in manifests, f"{path.name} has no manifest"
        manifest = manifests[name]
        expected = ".onnx.gz" if manifest.compression == "gzip" else ".onnx"
        assert suffix == expected, f"{path.name}: its manifest stores the model as {name}{expected}"
        assert (path.read_bytes()[:2] == GZIP_MAGIC) == (suffix == ".onnx.gz"), f"{path.name}: gzip or not, against its name"
        assert len(data) == manifest.onnx_bytes, f"{path.name}: {len(data)} bytes, its manifest says {manifest.onnx_bytes}"
        assert hashlib.sha256(data).hexdigest() == manifest.onnx_sha256, f"{path.name}: SHA-256 differs from its manifest"
        model = onnx.load_model_from_string(data)
        onnx.checker.check_model(model)
        assert model.graph.node, f"{path.name}: an ONNX graph without nodes"
        models.add(name)
    assert set(manifests) == models, f"manifests without a model: {sorted(set(manifests) - models)}"
    return manifests
