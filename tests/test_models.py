"""The shipped models hold data, not code: every file is a manifest that validates or an
ONNX model (gzip) that matches it, and no payload is a pickle (tests/oracles.py).

The audit decompresses what it reads: a gzip file opens with ``1f 8b`` whatever it holds,
so a check of a file's first bytes can never see a pickle inside one. The tests below drop
pickles into a copy of a shipped artifact and show the audit, and the loader, refusing them.
"""

from __future__ import annotations

import tomllib

import gzip
import pickle
import shutil
from pathlib import Path

import pytest

from aftc_companion.core.forest import ModelArtifactError
from aftc_companion.io.artifacts import load_artifact
from aftc_companion.io.models import default_models_dir, model_names

from .oracles import GZIP_MAGIC, audit_artifact_directory, is_pickle_stream

#: What the models package holds besides models: its own module and that module's bytecode.
PACKAGE_FILES = ("__init__.py", "__pycache__/*", "training.toml")  # training.toml: checked below
#: The smallest shipped artifact (about 10 kB gzip), copied for the tampering tests.
SMALL_MODEL = "paper_slow_varying"
#: What a pickled model could be: any object; this one executes nothing when loaded.
PAYLOAD = {"estimator": "RandomForestClassifier", "thresholds": [0.5, 1.5, 2.5]}
PROTOCOLS = (0, 2, pickle.HIGHEST_PROTOCOL)  # text, the first binary, the newest


@pytest.fixture
def artifact_copy(tmp_path: Path) -> Path:
    """A directory holding a copy of one shipped artifact (model and manifest)."""
    for suffix in (".onnx.gz", ".manifest.json"):
        shutil.copy(default_models_dir() / f"{SMALL_MODEL}{suffix}", tmp_path)
    return tmp_path


def test_shipped_models_are_manifests_and_checked_onnx_only():
    manifests = audit_artifact_directory(default_models_dir(), skip=PACKAGE_FILES)
    config = (default_models_dir() / "training.toml").read_bytes()  # aftc train's configuration: data, not code
    assert not is_pickle_stream(config) and tomllib.loads(config.decode("utf-8"))
    needed = {name for method in ("ours", "paper", "contrast") for name in model_names(method).values()}
    assert needed <= set(manifests)
    assert all(m.compression == "gzip" for m in manifests.values())


def test_the_copy_passes_the_audit(artifact_copy: Path):
    assert list(audit_artifact_directory(artifact_copy)) == [SMALL_MODEL]


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_pickle_dropped_into_the_directory_is_caught(artifact_copy: Path, protocol: int):
    (artifact_copy / "model.pkl").write_bytes(pickle.dumps(PAYLOAD, protocol=protocol))
    with pytest.raises(AssertionError, match="model.pkl holds a pickle stream"):
        audit_artifact_directory(artifact_copy)


def test_a_pickle_named_as_onnx_is_caught(artifact_copy: Path):
    (artifact_copy / "extra.onnx").write_bytes(pickle.dumps(PAYLOAD))
    with pytest.raises(AssertionError, match="extra.onnx holds a pickle stream"):
        audit_artifact_directory(artifact_copy)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_gzipped_pickle_in_place_of_the_model_is_caught(artifact_copy: Path, protocol: int):
    path = artifact_copy / f"{SMALL_MODEL}.onnx.gz"
    path.write_bytes(gzip.compress(pickle.dumps(PAYLOAD, protocol=protocol)))
    head = path.read_bytes()[:2]
    assert head == GZIP_MAGIC and not head.startswith(b"\x80")  # what a first-bytes check sees
    with pytest.raises(AssertionError, match=f"{SMALL_MODEL}.onnx.gz holds a pickle stream"):
        audit_artifact_directory(artifact_copy)
    with pytest.raises(ModelArtifactError, match="corrupt or modified"):
        load_artifact(artifact_copy, SMALL_MODEL)


def test_a_model_that_differs_from_its_manifest_is_caught(artifact_copy: Path):
    path = artifact_copy / f"{SMALL_MODEL}.onnx.gz"
    onnx_bytes = gzip.decompress(path.read_bytes())
    path.write_bytes(gzip.compress(onnx_bytes[:-1] + bytes([onnx_bytes[-1] ^ 1])))
    with pytest.raises(AssertionError, match="SHA-256 differs from its manifest"):
        audit_artifact_directory(artifact_copy)


def test_a_file_that_is_no_artifact_is_caught(artifact_copy: Path):
    (artifact_copy / "notes.txt").write_text("trained on Tuesday\n", encoding="utf-8")
    with pytest.raises(AssertionError, match="notes.txt is neither a manifest nor an ONNX model"):
        audit_artifact_directory(artifact_copy)


def test_a_manifest_without_its_model_is_caught(artifact_copy: Path):
    (artifact_copy / f"{SMALL_MODEL}.onnx.gz").unlink()
    with pytest.raises(AssertionError, match="manifests without a model"):
        audit_artifact_directory(artifact_copy)


def test_the_pickle_detector_reads_opcodes_not_a_prefix(artifact_copy: Path):
    onnx_bytes = gzip.decompress((artifact_copy / f"{SMALL_MODEL}.onnx.gz").read_bytes())
    assert not is_pickle_stream(onnx_bytes)
    assert all(is_pickle_stream(pickle.dumps(PAYLOAD, protocol=p)) for p in PROTOCOLS)
    assert not is_pickle_stream(pickle.dumps(PAYLOAD)[:-1])  # no STOP: not a complete pickle
