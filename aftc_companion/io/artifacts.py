"""Model artifacts on disk: ``<name>.onnx[.gz]`` and ``<name>.manifest.json``.

Storage must not execute code when loaded, so pickle and joblib are out: an ONNX file is a
protobuf message, and parsing it only decodes data. The JSON manifest next to it records the
format version, the feature schema (names and their SHA-256), the training setup, the library
versions and the model's SHA-256 and size, which are checked *before* the bytes reach the
ONNX parser or onnxruntime. A gzip-compressed model is read at most one byte beyond the size
the manifest allows (no gzip bomb).
"""

from __future__ import annotations

import contextlib
import gzip
import hashlib
import io
import json
import os
import re
import tempfile
import zlib
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, JsonValue, ValidationError, model_validator

from aftc_companion import __version__ as _AFTC_VERSION
from aftc_companion.core.forest import (
    METADATA_KEY,
    ForestRegressorRuntime,
    ForestRuntime,
    GraphInfo,
    ModelArtifactError,
    inspect_graph,
    parse_onnx,
)

__all__ = [
    "FORMAT_VERSION",
    "ModelArtifactError",
    "ModelManifest",
    "feature_schema_hash",
    "load_artifact",
    "save_artifact",
]

#: Version of the on-disk artifact layout (``<name>.onnx`` + ``<name>.manifest.json``).
FORMAT_VERSION = 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
_SHA256_RE = r"^[0-9a-f]{64}$"



def _check_feature_names(names: Sequence[str]) -> tuple[str, ...]:
    if isinstance(names, str):
        raise TypeError("feature_names must be a sequence of strings, not a string")
    names = tuple(names)
    for n in names:
        if not isinstance(n, str) or not n or "\n" in n:
            raise ValueError(f"feature names must be non-empty single-line strings, got {n!r}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate feature names: {dup}")
    return names


def feature_schema_hash(feature_names: Sequence[str]) -> str:
    """SHA-256 (hex) of the feature names joined by newlines, in order.

    Names must be unique, non-empty and free of newlines, so the join is unambiguous.
    """
    names = _check_feature_names(feature_names)
    return hashlib.sha256("\n".join(names).encode("utf-8")).hexdigest()


class ModelManifest(BaseModel):
    """``<name>.manifest.json``: provenance and integrity data for ``<name>.onnx``."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    format_version: Literal[1]
    name: str = Field(pattern=_NAME_RE.pattern)
    task: Literal["classifier", "regressor"]
    aftc_companion_version: str
    sklearn_version: str
    skl2onnx_version: str
    onnx_opset: dict[str, int]
    n_estimators: int = Field(gt=0)
    max_features: int = Field(gt=0)
    n_features: int = Field(gt=0)
    feature_names: tuple[str, ...]
    feature_schema_hash: str = Field(pattern=_SHA256_RE)
    classes: tuple[int, ...] | None = None
    training: dict[str, JsonValue]
    created_utc: AwareDatetime
    onnx_sha256: str = Field(pattern=_SHA256_RE)
    onnx_bytes: int = Field(gt=0)
    compression: Literal["gzip"] | None = None  # gzip: stored as <name>.onnx.gz; hash and size are of the ONNX bytes

    @model_validator(mode="after")
    def _consistent(self) -> ModelManifest:
        if len(self.feature_names) != self.n_features:
            raise ValueError(
                f"n_features={self.n_features} but {len(self.feature_names)} feature_names"
            )
        if feature_schema_hash(self.feature_names) != self.feature_schema_hash:
            raise ValueError("feature_schema_hash does not match feature_names")
        if self.max_features > self.n_features:
            raise ValueError("max_features exceeds n_features")
        if self.task == "classifier":
            if not self.classes or len(self.classes) < 2:
                raise ValueError("classes: a classifier needs at least two classes")
            if len(set(self.classes)) != len(self.classes):
                raise ValueError("classes: duplicate class labels")
        elif self.classes is not None:
            raise ValueError("classes: must be null for a regressor")
        return self


def _format_validation_error(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<manifest>"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600; a model is package data, readable by all
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _gz_path(onnx_path: Path) -> Path:
    return onnx_path.with_name(onnx_path.name + ".gz")


def _gunzip(path: Path, data: bytes, expected_bytes: int) -> bytes:
    """Decompress, reading at most one byte more than the manifest allows (no gzip bombs)."""
    try:
        with gzip.GzipFile(fileobj=io.BytesIO(data)) as fh:
            out = fh.read(expected_bytes + 1)
    except (OSError, EOFError, zlib.error) as exc:
        raise ModelArtifactError(f"{path} is corrupt or modified: not a valid gzip stream ({exc})") from exc
    return out


def _paths(directory: str | os.PathLike[str], name: str) -> tuple[Path, Path]:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ModelArtifactError(
            f"invalid artifact name {name!r}: use letters, digits, '_', '.', '-' (max 128)"
        )
    d = Path(directory)
    return d / f"{name}.onnx", d / f"{name}.manifest.json"


def save_artifact(
    directory: str | os.PathLike[str],
    name: str,
    onnx_bytes: bytes,
    *,
    feature_names: Sequence[str],
    classes: Sequence[int] | None = None,
    training: Mapping[str, Any],
    compress: bool = False,
    created_utc: datetime | None = None,
) -> Path:
    """Write ``<name>.onnx`` and ``<name>.manifest.json`` into ``directory``. Returns the manifest path.

    ``created_utc`` (an aware datetime) stamps the manifest; by default the wall clock. A fixed
    stamp makes the manifest a function of its inputs (``aftc train``'s reproducible builds).

    With ``compress`` the model is stored gzip-compressed as ``<name>.onnx.gz``
    (tree ensembles shrink about tenfold); the manifest's hash and size stay
    those of the ONNX bytes, checked after decompression.

    ``onnx_bytes`` come from :func:`~aftc_companion.research.forest_compiler.compile_forest`
    (:func:`~aftc_companion.research.forest_compiler.save_forest` compiles and saves a fitted
    forest in one call). ``classes`` is optional for classifiers: if given, it must
    equal the model's class order. It must be None for regressors. ``training`` is a
    free JSON-serialisable dict (seed, data sizes, fault sizes, hyperparameters...);
    numpy scalars and arrays are converted. Both files are written atomically, the
    ONNX file first, so a manifest never points at a half-written model.
    """
    onnx_path, manifest_path = _paths(directory, name)
    if not isinstance(onnx_bytes, (bytes, bytearray, memoryview)):
        raise TypeError(f"save_artifact takes compiled ONNX bytes, got {type(onnx_bytes).__name__}; compile a forest with compile_forest")
    onnx_bytes = bytes(onnx_bytes)
    info = inspect_graph(parse_onnx(onnx_bytes))
    meta = info.metadata
    if not info.exact_format:
        raise ModelArtifactError(
            "ONNX graph lacks compile_forest's exactness structure (float32 input rounding, "
            "float64 thresholds/leaf weights); pass bytes produced by compile_forest"
        )
    missing = {"sklearn_version", "skl2onnx_version", "max_features"} - set(meta)
    if missing:
        raise ModelArtifactError(
            f"ONNX bytes lack {METADATA_KEY} metadata {sorted(missing)}; "
            "pass bytes produced by compile_forest"
        )
    names = _check_feature_names(feature_names)
    if len(names) != info.n_features:
        raise ValueError(f"{len(names)} feature_names given for a {info.n_features}-feature model")
    if info.task == "classifier":
        if classes is not None and tuple(int(c) for c in classes) != info.classes:
            raise ValueError(f"classes {list(classes)} differ from the model's {list(info.classes or ())}")
        model_classes = info.classes
    else:
        if classes is not None:
            raise ValueError("classes must be None for a regressor")
        model_classes = None
    try:
        training_json = json.loads(json.dumps(dict(training), default=_json_default))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"training must be JSON-serialisable: {exc}") from exc

    try:
        manifest = ModelManifest(
            format_version=FORMAT_VERSION,
            name=name,
            task=info.task,  # type: ignore[arg-type]
            aftc_companion_version=_AFTC_VERSION,
            sklearn_version=str(meta["sklearn_version"]),
            skl2onnx_version=str(meta["skl2onnx_version"]),
            onnx_opset=info.opset,
            n_estimators=info.n_estimators,
            max_features=int(meta["max_features"]),
            n_features=info.n_features,
            feature_names=names,
            feature_schema_hash=feature_schema_hash(names),
            classes=model_classes,
            training=training_json,
            created_utc=datetime.now(timezone.utc) if created_utc is None else created_utc,
            onnx_sha256=hashlib.sha256(onnx_bytes).hexdigest(),
            onnx_bytes=len(onnx_bytes),
            compression="gzip" if compress else None,
        )
    except ValidationError as exc:
        raise ValueError(f"invalid manifest: {_format_validation_error(exc)}") from exc

    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    if compress:
        _atomic_write(_gz_path(onnx_path), gzip.compress(onnx_bytes, compresslevel=6, mtime=0))
        onnx_path.unlink(missing_ok=True)
    else:
        _atomic_write(onnx_path, onnx_bytes)
        _gz_path(onnx_path).unlink(missing_ok=True)
    _atomic_write(manifest_path, (manifest.model_dump_json(indent=2) + "\n").encode("utf-8"))
    return manifest_path


def load_artifact(
    directory: str | os.PathLike[str],
    name: str,
    *,
    expected_feature_names: Sequence[str] | None = None,
    engine: str = "numba",
    cache: Literal["read", "write", "off"] = "read",
) -> tuple[ForestRuntime | ForestRegressorRuntime, ModelManifest]:
    """Load and verify ``<name>.onnx`` against ``<name>.manifest.json``.

    Order of checks: manifest JSON and schema; ONNX size and SHA-256 (before anything
    parses the model); ONNX parse, a protobuf decode that cannot execute code; the
    graph's task, input width, classes, tree count and opsets against the manifest;
    optionally the feature schema against ``expected_feature_names``; then the
    runtime (``engine``: numba's tree walk, or an onnxruntime session). Every failure raises :class:`ModelArtifactError`.

    ``cache`` (numba engine): ``read`` takes the tree arrays of the forests' array cache when it
    holds the very file stored here (:mod:`aftc_companion.io.forest_cache`: the file's SHA-256,
    whose content was verified and parsed when the entry was written; the arrays and the graph
    are checked again), instead of decompressing and parsing it; ``write`` also writes the entry
    after a parse (``aftc warm-up``); ``off`` neither.
    """
    onnx_path, manifest_path = _paths(directory, name)
    try:
        text = manifest_path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ModelArtifactError(f"missing manifest file {manifest_path}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelArtifactError(f"cannot read manifest {manifest_path}: {exc}") from exc
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelArtifactError(f"manifest {manifest_path} is not valid JSON: {exc}") from exc
    if not isinstance(raw, dict):
        raise ModelArtifactError(f"manifest {manifest_path} must be a JSON object")
    try:
        manifest = ModelManifest.model_validate_json(text)
    except ValidationError as exc:
        raise ModelArtifactError(
            f"manifest {manifest_path} violates the schema: {_format_validation_error(exc)}"
        ) from exc
    if manifest.name != name:
        raise ModelArtifactError(f"manifest {manifest_path} is for {manifest.name!r}, not {name!r}")

    if manifest.compression == "gzip":
        onnx_path = _gz_path(onnx_path)
    try:
        data = onnx_path.read_bytes()
    except FileNotFoundError as exc:
        raise ModelArtifactError(f"missing model file {onnx_path}") from exc
    except OSError as exc:
        raise ModelArtifactError(f"cannot read model file {onnx_path}: {exc}") from exc
    cls_of = {"classifier": ForestRuntime, "regressor": ForestRegressorRuntime}
    use_cache = engine == "numba" and cache != "off"
    stored_sha = hashlib.sha256(data).hexdigest() if use_cache else None
    if use_cache and cache == "read":
        from aftc_companion.io.forest_cache import read_entry

        entry = read_entry(stored_sha, manifest.onnx_sha256)
        if entry is not None:
            trees, info = entry
            _check_graph(info, manifest, onnx_path, expected_feature_names)
            runtime = cls_of[info.task](None, feature_names=manifest.feature_names, engine=engine, _info=info, _trees=trees)
            return runtime, manifest
    if manifest.compression == "gzip":
        data = _gunzip(onnx_path, data, manifest.onnx_bytes)
    digest = hashlib.sha256(data).hexdigest()
    if len(data) != manifest.onnx_bytes or digest != manifest.onnx_sha256:
        raise ModelArtifactError(
            f"{onnx_path} is corrupt or modified: {len(data)} bytes, sha256 {digest}; the "
            f"manifest expects {manifest.onnx_bytes} bytes, sha256 {manifest.onnx_sha256}"
        )

    model = parse_onnx(data)
    info = inspect_graph(model)
    _check_graph(info, manifest, onnx_path, expected_feature_names)
    runtime = cls_of[info.task](data, feature_names=manifest.feature_names, engine=engine, _info=info, _model=model)
    del model  # the protobuf (several times the file) is not kept
    if use_cache and cache == "write" and runtime._trees is not None:
        from aftc_companion.io.forest_cache import write_entry

        write_entry(stored_sha, manifest.onnx_sha256, runtime._trees, info)
    return runtime, manifest


def _check_graph(info: GraphInfo, manifest: ModelManifest, onnx_path: Path, expected_feature_names: Sequence[str] | None) -> None:
    """The graph (parsed, or as the array cache holds it) against its manifest and the expected
    feature schema; ModelArtifactError naming every mismatch."""
    problems = []
    if info.task != manifest.task:
        problems.append(f"graph is a {info.task}, manifest says {manifest.task}")
    if info.n_features != manifest.n_features:
        problems.append(
            f"graph input has {info.n_features} features, manifest says {manifest.n_features}"
        )
    if info.classes != manifest.classes:
        problems.append(f"graph classes {info.classes}, manifest classes {manifest.classes}")
    if info.n_estimators != manifest.n_estimators:
        problems.append(f"graph has {info.n_estimators} trees, manifest says {manifest.n_estimators}")
    if info.opset != manifest.onnx_opset:
        problems.append(f"graph opsets {info.opset}, manifest says {manifest.onnx_opset}")
    if not info.exact_format:
        problems.append(
            "graph lacks the float32 input rounding / float64 thresholds that make it "
            "equal to sklearn (not produced by compile_forest)"
        )
    if problems:
        raise ModelArtifactError(f"{onnx_path} does not match its manifest: " + "; ".join(problems))
    if expected_feature_names is not None:
        try:
            want = feature_schema_hash(expected_feature_names)
        except (TypeError, ValueError) as exc:
            raise ModelArtifactError(f"invalid expected_feature_names: {exc}") from exc
        if want != manifest.feature_schema_hash:
            raise ModelArtifactError(
                f"model {manifest.name!r} was trained on a different feature schema "
                f"(manifest hash {manifest.feature_schema_hash}, expected {want})"
            )


