"""The forests' array cache: the same forest as a parse, and no stored file can mislead the walk."""

from __future__ import annotations

import gzip
import hashlib
import shutil

import numpy as np
import pytest

from aftc_companion.core.trees import NODE, TreeArrays
from aftc_companion.io import forest_cache
from aftc_companion.io.artifacts import load_artifact
from aftc_companion.io.models import default_models_dir, model_names

MODEL = model_names("ours")["classifier"]
N_ROWS = 64


@pytest.fixture
def build_dir(tmp_path, monkeypatch):
    """A build folder of this test's own, searched first and written to."""
    monkeypatch.setenv("AFTC_BUILD_DIR", str(tmp_path / "build"))
    models = tmp_path / "models"
    models.mkdir()
    for f in default_models_dir().glob(f"{MODEL}.*"):
        shutil.copy(f, models / f.name)
    # the same ONNX in another gzip container: a stored file no other build folder has cached
    gz = models / f"{MODEL}.onnx.gz"
    gz.write_bytes(gzip.compress(gzip.decompress(gz.read_bytes()), compresslevel=1, mtime=1))
    return tmp_path / "build", models


def _rows(n_features: int) -> np.ndarray:
    return np.random.default_rng(0).normal(0.0, 1.0, (N_ROWS, n_features))


def _entry(build, models):
    stored = (models / f"{MODEL}.onnx.gz").read_bytes()
    return build / "forests" / f"{hashlib.sha256(stored).hexdigest()}.npz"


def test_a_cached_forest_predicts_what_the_parsed_one_does(build_dir, monkeypatch):
    build, models = build_dir
    parsed, manifest = load_artifact(models, MODEL, cache="off")
    written, _ = load_artifact(models, MODEL, cache="write")
    assert _entry(build, models).is_file()

    def no_parse(*a, **k):
        raise AssertionError("parsed although the cache holds the file")

    monkeypatch.setattr("aftc_companion.io.artifacts.parse_onnx", no_parse)
    cached, manifest2 = load_artifact(models, MODEL)
    X = _rows(parsed.n_features)
    assert np.array_equal(cached.predict_proba(X), parsed.predict_proba(X))
    assert np.array_equal(written.predict_proba(X), parsed.predict_proba(X))
    assert manifest2 == manifest and cached.feature_names == parsed.feature_names and cached.n_estimators == parsed.n_estimators


def test_a_changed_model_file_is_not_read_from_the_cache(build_dir):
    build, models = build_dir
    load_artifact(models, MODEL, cache="write")
    gz = models / f"{MODEL}.onnx.gz"
    data = bytearray(gz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    gz.write_bytes(bytes(data))
    from aftc_companion.core.errors import ModelArtifactError

    with pytest.raises(ModelArtifactError):  # the damaged file is checked as before, not served from the cache
        load_artifact(models, MODEL)


@pytest.mark.parametrize("damage", ["leaf_row", "child_outside_tree", "feature", "roots", "values_nan", "meta_model"])
def test_a_damaged_entry_is_ignored_and_the_model_parsed(build_dir, damage):
    build, models = build_dir
    parsed, _ = load_artifact(models, MODEL, cache="write")
    path = _entry(build, models)
    with np.load(path) as z:
        arrays = {k: z[k].copy() for k in z.files}
    nodes, values = arrays["nodes"], arrays["values"]
    leaves = np.flatnonzero((nodes["link"] >> 24) == 255)
    branches = np.flatnonzero((nodes["link"] >> 24) != 255)
    if damage == "leaf_row":
        nodes["link"][leaves[3]] = np.uint32((255 << 24) | values.shape[0])
    elif damage == "child_outside_tree":
        nodes["link"][branches[0]] = (nodes["link"][branches[0]] & np.uint32(0xFF000000)) | np.uint32(nodes.size)
    elif damage == "feature":
        nodes["link"][branches[1]] = np.uint32((200 << 24) | 1)
    elif damage == "roots":
        arrays["roots"][1] = arrays["roots"][0]
    elif damage == "values_nan":
        values[0, 0] = np.nan
    else:
        import json

        meta = json.loads(bytes(arrays["meta"]).decode())
        meta["onnx_sha256"] = "0" * 64
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(path, **arrays)
    sha = path.stem
    assert forest_cache.read_entry(sha, _manifest_sha(models)) is None
    again, _ = load_artifact(models, MODEL)  # parsed, the same forest
    X = _rows(parsed.n_features)
    assert np.array_equal(again.predict_proba(X), parsed.predict_proba(X))


def _manifest_sha(models) -> str:
    import json

    return json.loads((models / f"{MODEL}.manifest.json").read_text())["onnx_sha256"]


def test_tree_arrays_from_arrays_checks_the_walk():
    nodes = np.zeros(3, dtype=NODE)
    # a stump: node 0 splits feature 0, true child 1, false child 2 (offset 2); leaves rows 0, 1
    nodes["link"] = [(0 << 24) | 2, (255 << 24) | 0, (255 << 24) | 1]
    values = np.array([[1.0], [2.0]])
    t = TreeArrays.from_arrays(nodes, np.array([0], dtype=np.int32), values, False, 1)
    out = t.predict(np.array([[-1.0], [1.0]]))
    assert out[:, 0].tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match="outside its own tree"):
        bad = nodes.copy()
        bad["link"][0] = (0 << 24) | 3
        TreeArrays.from_arrays(bad, np.array([0], dtype=np.int32), values, False, 1)
    with pytest.raises(ValueError, match="outside the inputs"):
        TreeArrays.from_arrays(nodes, np.array([0], dtype=np.int32), values, False, 0)
    with pytest.raises(ValueError, match="NODE"):
        TreeArrays.from_arrays(nodes.astype([("threshold", np.float64), ("link", np.uint32)]), np.array([0], dtype=np.int32), values, False, 1)
