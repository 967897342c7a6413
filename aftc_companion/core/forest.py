"""Random-forest inference for the diagnoser: sklearn -> ONNX compiler, runtime, artifacts.

Why ONNX
--------
The diagnoser evaluates a 500-tree classifier and two regressors (136 and 92 trees)
once per 20 ms control tick on one feature row. scikit-learn's ``predict_proba``
pays Python/joblib overhead per tree (about 29 ms per row on the 2-core target), far
beyond budget. The same forest compiled to an ONNX ``TreeEnsembleClassifier`` and run
by onnxruntime on one thread walks the trees in compiled code.

Storage must not execute code when loaded, so pickle and joblib are out. An ONNX file
is a protobuf message: parsing it only decodes data (numbers, strings, a graph of
standard operators), and loading it cannot execute code. A JSON manifest next to it
records where the model came from and what it expects. Its SHA-256 and size are
checked *before* the bytes reach the ONNX parser or onnxruntime.

Exactness (outputs equal scikit-learn's to 1e-5; in practice to about 3e-8)
----------------------------------------------------------------------------
sklearn casts ``X`` to float32 and then, at every split, compares the float32 value
promoted to double with a float64 threshold: ``(double)(float)x <= t``. Thresholds
are midpoints between two float32 training values, computed in double, so they are
usually *not* float32 numbers. If a converter rounds ``t`` to the nearest float32,
the comparison flips for inputs lying between ``t`` and ``float32(t)``. A single
flipped vote in a 500-tree forest moves a probability by 0.002. Nearest rounding
goes *up*, and so can flip, at about 28 % of the split nodes of a typical forest.

What skl2onnx 1.20 does (measured, 500 trees, 5 classes, 72 features, with rows
placed exactly on split thresholds and on their float32 neighbours):

* float input: skl2onnx already rounds thresholds *down* to float32, which is exact
  for float32 inputs. But onnxruntime then adds the votes in float32, which gave a
  max error of 3.5e-6 for probabilities (an upper bound of 5.8e-6 for 500 one-hot
  votes) and 2e-5 *relative* error for a regressor. That is too close to, or over,
  the tolerance.
* double input: votes are added in double, but thresholds are still float32 and
  raw doubles are not rounded to float32 first. This flipped votes (error 0.02).
  The regressor graph it emits is also rejected by onnxruntime (it declares a
  double output where the spec requires float).

So :func:`compile_forest` converts with skl2onnx (float input) and then makes three
mechanical, verified edits:

1. The graph input becomes float64 and is followed by ``Cast(float32)`` and then
   ``Cast(float64)``. Every consumer of the ONNX file therefore gets the same
   float32 rounding that sklearn's ``check_array(dtype=float32)`` applies (both use
   IEEE round-to-nearest-even). onnxruntime's optimiser keeps this lossy cast
   pair; the tests feed raw float64 values around thresholds with all
   optimisations on to prove it.
2. The tree node is moved to ``ai.onnx.ml`` opset 3, and its float32 attributes
   are replaced by ``nodes_values_as_tensor`` holding sklearn's own float64
   thresholds, bit for bit. onnxruntime then evaluates ``(double)(float)x <= t``,
   which is exactly the comparison sklearn makes, so every tree reaches the same
   leaf.
3. ``class_weights_as_tensor`` / ``target_weights_as_tensor`` hold sklearn's leaf
   values in float64. For classifiers these are the normalised per-leaf class
   distributions (one-hot votes for fully grown trees), each times ``1/n_trees``,
   which is what ``RandomForestClassifier.predict_proba`` averages. onnxruntime
   adds them in double.

Before the edits, compile_forest checks that every ONNX node (tree id and node id)
maps to the sklearn node with the same feature, children and leaf/branch kind. It
also checks that skl2onnx's float32 value is ``floor32`` of the sklearn threshold
and that its float32 weight is within 1e-6 of the recomputed double. The only
remaining difference is the float32 output that the ONNX TreeEnsemble{Classifier,
Regressor} schema requires: ``|dy| <= 2**-24 * |y|`` plus double rounding, about
3e-8 for probabilities and about 6e-8 relative for regressions. This matches the
measurements: max error 3.0e-8 on held-out and on-threshold rows.

Measured latency (``python -m aftc_companion.core.forest``)
------------------------------------------------------
2-core Xeon dev machine, 500 trees, max_features=8, 72 features, 5 classes, trained on
4000 rows (about 1000 nodes per tree, depth about 23), one 1-D row per call, medians:

* ``ForestRuntime.predict_proba``, a different row on every call: 0.17 ms.
* The same, with caches flushed (64 MB touched) before each call: 0.47-0.63 ms
  median, under 1 ms p99 (two runs). This is the realistic figure for a 20 ms loop
  that does other work between calls.
* The same row repeated (hot cache): 0.04 ms.
* sklearn ``predict_proba``: 22 ms, warm or cold.

Evaluation time is dominated by cache misses while walking the trees, so it grows
with tree size (training-set size). Float64 nodes cost about 15-20 % over skl2onnx's
stock float32 graph (0.15 ms per row on the same test), which is not exact.
"""

from __future__ import annotations

import contextlib
import gzip
import hashlib
import io
import json
import math
import os
import re
import tempfile
import threading
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    JsonValue,
    ValidationError,
    model_validator,
)

from aftc_companion import __version__ as _AFTC_VERSION

if TYPE_CHECKING:  # sklearn/skl2onnx are needed to compile, not to run or load models
    from sklearn.ensemble import RandomForestClassifier, RandomForestRegressor

__all__ = [
    "FORMAT_VERSION",
    "TARGET_OPSET",
    "ForestRegressorRuntime",
    "ForestRuntime",
    "ModelArtifactError",
    "ModelManifest",
    "compile_forest",
    "feature_schema_hash",
    "load_artifact",
    "runtime_from_onnx",
    "save_artifact",
]

#: Version of the on-disk artifact layout (``<name>.onnx`` + ``<name>.manifest.json``).
FORMAT_VERSION = 1
#: Opsets of the graphs produced by :func:`compile_forest`.
TARGET_OPSET: Mapping[str, int] = MappingProxyType({"ai.onnx": 18, "ai.onnx.ml": 3})

_ML_DOMAIN = "ai.onnx.ml"
_INPUT_NAME = "X"
_METADATA_KEY = "aftc_companion.forest"  # a key of the stored ONNX files: keep it
_TREE_OPS = {"classifier": "TreeEnsembleClassifier", "regressor": "TreeEnsembleRegressor"}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
_SHA256_RE = r"^[0-9a-f]{64}$"
# Smallest magnitude that rounds to +-inf when cast to float32 (round-to-nearest-even):
# FLT_MAX + half an ulp (2**103). Any |x| >= this, or NaN/inf, is rejected, which is
# the same set of rows that sklearn's float32 check_array rejects.
_F32_OVERFLOW = float(np.finfo(np.float32).max) + 2.0**103


class ModelArtifactError(ValueError):
    """A model artifact is missing, malformed, corrupt, or does not match its manifest."""


# --------------------------------------------------------------------------------------
# Compilation
# --------------------------------------------------------------------------------------


def _task_of(estimator: object) -> str:
    from sklearn.ensemble import RandomForestClassifier, RandomForestRegressor

    if isinstance(estimator, RandomForestClassifier):
        return "classifier"
    if isinstance(estimator, RandomForestRegressor):
        return "regressor"
    raise TypeError(
        "compile_forest expects a fitted RandomForestClassifier or RandomForestRegressor, "
        f"got {type(estimator).__name__}"
    )


def _check_fitted(estimator: Any) -> None:
    if not getattr(estimator, "estimators_", None):
        raise ValueError(f"{type(estimator).__name__} is not fitted (no estimators_)")
    if int(estimator.n_outputs_) != 1:
        raise ValueError(
            f"only single-output forests are supported, got n_outputs_={estimator.n_outputs_}"
        )


def _int_classes(estimator: RandomForestClassifier) -> list[int]:
    classes = np.asarray(estimator.classes_)
    if classes.dtype.kind not in "iu":
        raise ValueError(
            f"class labels must be integers, got dtype {classes.dtype} ({classes[:5]!r}...)"
        )
    return [int(c) for c in classes]


def _resolved_max_features(estimator: Any) -> int:
    return int(estimator.estimators_[0].max_features_)


def _attr_map(node: onnx.NodeProto) -> dict[str, onnx.AttributeProto]:
    return {a.name: a for a in node.attribute}


def _forest_arrays(estimator: Any) -> dict[str, np.ndarray]:
    trees = [e.tree_ for e in estimator.estimators_]
    counts = np.array([t.node_count for t in trees], dtype=np.int64)
    return {
        "counts": counts,
        "offsets": np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64),
        "threshold": np.concatenate([t.threshold for t in trees]).astype(np.float64),
        "feature": np.concatenate([t.feature for t in trees]).astype(np.int64),
        "left": np.concatenate([t.children_left for t in trees]).astype(np.int64),
        "right": np.concatenate([t.children_right for t in trees]).astype(np.int64),
        "value": np.concatenate([t.value[:, 0, :] for t in trees]).astype(np.float64),
    }


def _floor_to_float32(t: np.ndarray) -> np.ndarray:
    """Largest float32 <= t (elementwise); for float32 x: ``x <= t  <=>  x <= floor32(t)``."""
    f = t.astype(np.float32)
    return np.where(f.astype(np.float64) > t, np.nextafter(f, np.float32(-np.inf)), f)


def _flat_index(ar: dict[str, np.ndarray], tree_ids: np.ndarray, node_ids: np.ndarray) -> np.ndarray:
    n_trees = len(ar["counts"])
    if tree_ids.size and (tree_ids.min() < 0 or tree_ids.max() >= n_trees):
        raise RuntimeError("skl2onnx graph references a tree id outside the forest")
    if node_ids.size and (node_ids.min() < 0 or np.any(node_ids >= ar["counts"][tree_ids])):
        raise RuntimeError("skl2onnx graph references a node id outside its tree")
    return ar["offsets"][tree_ids] + node_ids


def _upgrade_tree_node(node: onnx.NodeProto, estimator: Any, task: str) -> None:
    """Swap skl2onnx's float32 thresholds/weights for sklearn's exact float64 values.

    Checks first that the ONNX node encodes the same forest structure.
    """
    ar = _forest_arrays(estimator)
    attrs = _attr_map(node)
    tree_ids = np.asarray(attrs["nodes_treeids"].ints, dtype=np.int64)
    node_ids = np.asarray(attrs["nodes_nodeids"].ints, dtype=np.int64)
    idx = _flat_index(ar, tree_ids, node_ids)
    total = int(ar["counts"].sum())
    if idx.size != total or np.unique(idx).size != total:
        raise RuntimeError("skl2onnx graph does not contain every sklearn tree node exactly once")

    modes = np.asarray([m.decode() for m in attrs["nodes_modes"].strings])
    is_branch_onnx = modes == "BRANCH_LEQ"
    if not np.all(is_branch_onnx | (modes == "LEAF")):
        raise RuntimeError(f"unexpected node modes {sorted(set(modes))}")
    is_branch = ar["left"][idx] != -1
    if not np.array_equal(is_branch_onnx, is_branch):
        raise RuntimeError("skl2onnx graph and sklearn trees disagree on leaf/branch nodes")
    b = is_branch
    feat = np.asarray(attrs["nodes_featureids"].ints, dtype=np.int64)
    true_ids = np.asarray(attrs["nodes_truenodeids"].ints, dtype=np.int64)
    false_ids = np.asarray(attrs["nodes_falsenodeids"].ints, dtype=np.int64)
    if not (
        np.array_equal(feat[b], ar["feature"][idx][b])
        and np.array_equal(true_ids[b], ar["left"][idx][b])
        and np.array_equal(false_ids[b], ar["right"][idx][b])
    ):
        raise RuntimeError("skl2onnx graph and sklearn trees disagree on split features/children")

    thresholds = np.where(b, ar["threshold"][idx], 0.0)
    old_values = np.asarray(attrs["nodes_values"].floats, dtype=np.float32)
    if not np.array_equal(old_values[b], _floor_to_float32(thresholds[b])):
        raise RuntimeError("skl2onnx thresholds are not floor32 of the sklearn thresholds")

    n_trees = len(estimator.estimators_)
    prefix = "class" if task == "classifier" else "target"
    leaf_tree = np.asarray(attrs[f"{prefix}_treeids"].ints, dtype=np.int64)
    leaf_node = np.asarray(attrs[f"{prefix}_nodeids"].ints, dtype=np.int64)
    leaf_out = np.asarray(attrs[f"{prefix}_ids"].ints, dtype=np.int64)
    rows = _flat_index(ar, leaf_tree, leaf_node)
    if np.any(ar["left"][rows] != -1):
        raise RuntimeError("skl2onnx graph puts leaf weights on a branch node")
    if task == "classifier":
        n_classes = len(estimator.classes_)
        # Exactly sklearn's DecisionTreeClassifier.predict_proba normalisation.
        proba = ar["value"][:, :n_classes].copy()
        normalizer = proba.sum(axis=1)
        normalizer[normalizer == 0.0] = 1.0
        proba /= normalizer[:, None]
        # Binary forests: skl2onnx stores only P(class 1), under class id 0.
        cols = np.ones_like(leaf_out) if n_classes == 2 else leaf_out
        if cols.size and (cols.min() < 0 or cols.max() >= n_classes):
            raise RuntimeError("skl2onnx graph references a class outside classes_")
        weights = proba[rows, cols] / n_trees
    else:
        if np.any(leaf_out != 0):
            raise RuntimeError("unexpected regression target id")
        weights = ar["value"][rows, 0] / n_trees
    old_weights = np.asarray(attrs[f"{prefix}_weights"].floats, dtype=np.float64)
    if not np.allclose(old_weights, weights, rtol=1e-6, atol=1e-30):
        raise RuntimeError("skl2onnx leaf weights do not match the sklearn leaf values")

    kept = [a for a in node.attribute if a.name not in ("nodes_values", f"{prefix}_weights")]
    del node.attribute[:]
    node.attribute.extend(kept)
    node.attribute.append(
        helper.make_attribute(
            "nodes_values_as_tensor", numpy_helper.from_array(thresholds.astype(np.float64), "")
        )
    )
    node.attribute.append(
        helper.make_attribute(
            f"{prefix}_weights_as_tensor", numpy_helper.from_array(weights.astype(np.float64), "")
        )
    )


def compile_forest(estimator: RandomForestClassifier | RandomForestRegressor) -> bytes:
    """Compile a fitted sklearn random forest to exact-precision ONNX bytes.

    The graph has one input ``"X"``: float64 ``[N, n_features]``, rounded to float32
    inside the graph exactly as sklearn does. Classifiers output ``"probabilities"``
    (float32 ``[N, n_classes]``, columns in ``estimator.classes_`` order, vote-share
    ``predict_proba`` semantics, no ZipMap) and ``"label"`` (int64). Regressors output
    one float32 ``[N, 1]`` tensor. See the module docstring for why the result equals
    sklearn (about 3e-8 for probabilities, about 6e-8 relative for regressions).
    Provenance (task, versions, n_estimators, max_features, classes) is stored in the
    model's ``metadata_props`` so that :func:`save_artifact` can also take the bytes.
    """
    import skl2onnx
    import sklearn
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    task = _task_of(estimator)
    _check_fitted(estimator)
    n_features = int(estimator.n_features_in_)
    classes = _int_classes(estimator) if task == "classifier" else None
    options = {id(estimator): {"zipmap": False}} if task == "classifier" else None

    model = convert_sklearn(
        estimator,
        initial_types=[(_INPUT_NAME, FloatTensorType([None, n_features]))],
        target_opset={"": TARGET_OPSET["ai.onnx"], _ML_DOMAIN: TARGET_OPSET[_ML_DOMAIN]},
        options=options,
    )
    trees = [n for n in model.graph.node if n.op_type == _TREE_OPS[task] and n.domain == _ML_DOMAIN]
    if len(trees) != 1 or list(trees[0].input) != [_INPUT_NAME]:
        raise RuntimeError(
            f"unexpected skl2onnx {skl2onnx.__version__} graph: "
            f"{[(n.op_type, list(n.input)) for n in model.graph.node]}"
        )
    tree = trees[0]
    _upgrade_tree_node(tree, estimator, task)

    # float64 input -> float32 (sklearn's rounding) -> float64 (exact) -> tree ensemble.
    tree.input[0] = "X_float64"
    prelude = [
        helper.make_node(
            "Cast", [_INPUT_NAME], ["X_float32"], to=TensorProto.FLOAT, name="round_to_float32"
        ),
        helper.make_node(
            "Cast", ["X_float32"], ["X_float64"], to=TensorProto.DOUBLE, name="cast_to_double"
        ),
    ]
    for k, node in enumerate(prelude):
        model.graph.node.insert(k, node)
    model.graph.input[0].type.tensor_type.elem_type = TensorProto.DOUBLE

    del model.opset_import[:]
    model.opset_import.extend(
        [
            helper.make_opsetid("", TARGET_OPSET["ai.onnx"]),
            helper.make_opsetid(_ML_DOMAIN, TARGET_OPSET[_ML_DOMAIN]),
        ]
    )
    meta = {
        "task": task,
        "n_features": n_features,
        "n_estimators": len(estimator.estimators_),
        "max_features": _resolved_max_features(estimator),
        "classes": classes,
        "sklearn_version": sklearn.__version__,
        "skl2onnx_version": skl2onnx.__version__,
        "aftc_companion_version": _AFTC_VERSION,
    }
    model.graph.name = f"aftc_companion_forest_{task}"  # skl2onnx uses a random uuid
    del model.metadata_props[:]
    helper.set_model_props(model, {_METADATA_KEY: json.dumps(meta, sort_keys=True)})
    model.doc_string = (
        f"aftc_companion random forest {task}: skl2onnx graph with float64 sklearn "
        "thresholds/leaf values (ai.onnx.ml opset 3) and an in-graph float32 rounding "
        "of the input."
    )
    onnx.checker.check_model(model)
    return model.SerializeToString()


# --------------------------------------------------------------------------------------
# Graph inspection (shared by the runtime and the artifact loader)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _GraphInfo:
    task: Literal["classifier", "regressor"]
    n_features: int
    n_estimators: int
    classes: tuple[int, ...] | None
    input_name: str
    output_name: str
    opset: dict[str, int]
    metadata: dict[str, Any]
    #: graph has compile_forest's exactness structure (float32 input rounding, float64
    #: thresholds and leaf weights); load_artifact insists on it.
    exact_format: bool


def _iter_tensors(graph: onnx.GraphProto):
    yield from graph.initializer
    for sparse in graph.sparse_initializer:
        yield sparse.values
        yield sparse.indices
    for node in graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                yield attr.t
            yield from attr.tensors
            if attr.HasField("g"):
                yield from _iter_tensors(attr.g)
            for g in attr.graphs:
                yield from _iter_tensors(g)


def _parse_onnx(data: bytes) -> onnx.ModelProto:
    try:
        return onnx.load_model_from_string(data)
    except Exception as exc:  # protobuf DecodeError and friends
        raise ModelArtifactError(f"not a valid ONNX model: {exc}") from exc


def _inspect(model: onnx.ModelProto) -> _GraphInfo:
    graph = model.graph
    if model.functions:
        raise ModelArtifactError("ONNX model defines local functions; not a compiled forest")
    for t in _iter_tensors(graph):
        if t.data_location == TensorProto.EXTERNAL or len(t.external_data) > 0:
            raise ModelArtifactError("ONNX model references external tensor data; refusing it")
    opset = {(o.domain or "ai.onnx"): int(o.version) for o in model.opset_import}
    if set(opset) - {"ai.onnx", _ML_DOMAIN}:
        raise ModelArtifactError(f"ONNX model uses unsupported operator domains {sorted(opset)}")

    trees = [n for n in graph.node if n.domain == _ML_DOMAIN and n.op_type in _TREE_OPS.values()]
    if len(trees) != 1:
        raise ModelArtifactError(f"expected exactly one tree-ensemble node, found {len(trees)}")
    tree = trees[0]
    task = "classifier" if tree.op_type == _TREE_OPS["classifier"] else "regressor"
    attrs = _attr_map(tree)
    n_estimators = len(set(attrs["nodes_treeids"].ints)) if "nodes_treeids" in attrs else 0

    if len(graph.input) != 1:
        raise ModelArtifactError(f"expected one graph input, found {len(graph.input)}")
    inp = graph.input[0]
    ttype = inp.type.tensor_type
    dims = list(ttype.shape.dim)
    if ttype.elem_type != TensorProto.DOUBLE or len(dims) != 2 or not dims[1].HasField("dim_value"):
        raise ModelArtifactError(
            f"graph input {inp.name!r} must be float64 [N, n_features]; got "
            f"{TensorProto.DataType.Name(ttype.elem_type)} with {len(dims)} dims"
        )
    n_features = int(dims[1].dim_value)

    classes: tuple[int, ...] | None = None
    if task == "classifier":
        if "classlabels_int64s" not in attrs:
            raise ModelArtifactError("classifier node has no integer class labels")
        classes = tuple(int(c) for c in attrs["classlabels_int64s"].ints)
        if len(tree.output) != 2:
            raise ModelArtifactError("classifier node must have (label, probabilities) outputs")
        output_name = tree.output[1]
    else:
        output_name = tree.output[0]
    outputs = {o.name: o for o in graph.output}
    if output_name not in outputs:
        raise ModelArtifactError(f"tree output {output_name!r} is not a graph output")
    out_dims = list(outputs[output_name].type.tensor_type.shape.dim)
    want = len(classes) if classes is not None else 1
    if len(out_dims) != 2 or (out_dims[1].HasField("dim_value") and out_dims[1].dim_value != want):
        got = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in out_dims]
        raise ModelArtifactError(
            f"graph output {output_name!r} has shape {got}, expected [N, {want}]"
        )

    exact_format = _has_exact_structure(graph, tree, inp.name, task)

    metadata: dict[str, Any] = {}
    for prop in model.metadata_props:
        if prop.key == _METADATA_KEY:
            try:
                metadata = json.loads(prop.value)
            except json.JSONDecodeError as exc:
                raise ModelArtifactError(f"bad {_METADATA_KEY} metadata JSON: {exc}") from exc
    return _GraphInfo(
        task=task,
        n_features=n_features,
        n_estimators=n_estimators,
        classes=classes,
        input_name=inp.name,
        output_name=output_name,
        opset=opset,
        metadata=metadata if isinstance(metadata, dict) else {},
        exact_format=exact_format,
    )


def _has_exact_structure(graph: onnx.GraphProto, tree: onnx.NodeProto, input_name: str, task: str) -> bool:
    """Input -> Cast(float32) -> Cast(float64) -> tree, with float64 thresholds/weights."""
    producers = {out: n for n in graph.node for out in n.output}

    def cast_to(node: onnx.NodeProto | None, to: int) -> bool:
        if node is None or node.op_type != "Cast" or node.domain not in ("", "ai.onnx"):
            return False
        return any(a.name == "to" and a.i == to for a in node.attribute)

    to_double = producers.get(tree.input[0])
    if not cast_to(to_double, TensorProto.DOUBLE):
        return False
    assert to_double is not None
    to_float = producers.get(to_double.input[0])
    if not cast_to(to_float, TensorProto.FLOAT) or to_float is None or to_float.input[0] != input_name:
        return False
    attrs = _attr_map(tree)
    prefix = "class" if task == "classifier" else "target"
    for key in ("nodes_values_as_tensor", f"{prefix}_weights_as_tensor"):
        if key not in attrs or attrs[key].t.data_type != TensorProto.DOUBLE:
            return False
    return "nodes_values" not in attrs and f"{prefix}_weights" not in attrs


# --------------------------------------------------------------------------------------
# Runtime
# --------------------------------------------------------------------------------------


def _session_options() -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


class _ForestSession:
    """One single-threaded onnxruntime session around a compiled forest graph."""

    task: ClassVar[str]

    def __init__(
        self,
        onnx_bytes: bytes,
        *,
        feature_names: Sequence[str] | None = None,
        _info: _GraphInfo | None = None,
    ) -> None:
        info = _info if _info is not None else _inspect(_parse_onnx(bytes(onnx_bytes)))
        if info.task != self.task:
            raise ModelArtifactError(
                f"{type(self).__name__} needs a {self.task} graph, got a {info.task} graph"
            )
        if feature_names is not None and len(feature_names) != info.n_features:
            raise ValueError(
                f"{len(feature_names)} feature names given for a {info.n_features}-feature model"
            )
        try:
            self._session = ort.InferenceSession(
                bytes(onnx_bytes), _session_options(), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise ModelArtifactError(f"onnxruntime failed to load the model: {exc}") from exc
        self.n_features: int = info.n_features
        self.n_estimators: int = info.n_estimators
        self.feature_names: tuple[str, ...] | None = (
            tuple(feature_names) if feature_names is not None else None
        )
        self._info = info
        self._input_name = info.input_name
        self._output_names = [info.output_name]
        self._width = len(info.classes) if info.classes is not None else 1
        # Pre-bound single-row buffers: the 20 ms loop reuses them, allocating only the
        # float64 copy that is returned.
        self._lock = threading.Lock()
        self._row_in = np.zeros((1, self.n_features), dtype=np.float64)
        self._row_out = np.zeros((1, self._width), dtype=np.float32)
        self._binding = self._session.io_binding()
        self._binding.bind_ortvalue_input(
            self._input_name, ort.OrtValue.ortvalue_from_numpy(self._row_in)
        )
        self._binding.bind_ortvalue_output(
            info.output_name, ort.OrtValue.ortvalue_from_numpy(self._row_out)
        )

    def _feature_label(self, j: int) -> str:
        if self.feature_names is not None:
            return f"feature {j} ({self.feature_names[j]!r})"
        return f"feature {j}"

    def _validate(self, X: Any) -> np.ndarray:
        a = np.asarray(X)
        if a.dtype.kind not in "fiu":
            raise ValueError(f"features must be a real numeric array, got dtype {a.dtype}")
        if a.dtype != np.float64:
            a = a.astype(np.float64)
        if a.ndim == 1:
            a = a.reshape(1, -1)
        elif a.ndim != 2:
            raise ValueError(
                "expected a 1-D feature row or a 2-D (n_rows, n_features) array, "
                f"got shape {a.shape}"
            )
        if a.shape[1] != self.n_features:
            raise ValueError(
                f"expected {self.n_features} features per row, got {a.shape[1]} "
                f"(input shape {a.shape})"
            )
        ok = np.abs(a) < _F32_OVERFLOW  # False for NaN, +-inf and float32-overflowing values
        if not ok.all():
            i, j = (int(v) for v in np.argwhere(~ok)[0])
            v = a[i, j]
            why = "is not finite" if not math.isfinite(v) else "overflows float32"
            raise ValueError(
                f"row {i}, {self._feature_label(j)}: value {v!r} {why}; the forest refuses "
                "NaN/inf/out-of-range inputs instead of returning a meaningless answer"
            )
        return a

    def _run(self, X: Any) -> np.ndarray:
        a = self._validate(X)
        if a.shape[0] == 1:
            with self._lock:
                self._row_in[...] = a
                self._session.run_with_iobinding(self._binding)
                return self._row_out.astype(np.float64)
        if a.shape[0] == 0:
            return np.empty((0, self._width), dtype=np.float64)
        out = self._session.run(self._output_names, {self._input_name: np.ascontiguousarray(a)})[0]
        return np.asarray(out, dtype=np.float64).reshape(a.shape[0], self._width)


class ForestRuntime(_ForestSession):
    """Compiled random-forest *classifier* (vote-share probabilities).

    ``predict_proba(X)``: ``X`` is one 1-D row or an ``(n, n_features)`` array. Returns
    float64 ``(n, n_classes)``; a 1-D row gives ``(1, n_classes)``. Columns follow
    :attr:`classes` (= ``estimator.classes_``). Raises ValueError for the wrong width or
    for NaN/inf. Thread-safe; single-row calls reuse pre-bound buffers.
    """

    task: ClassVar[str] = "classifier"

    def __init__(
        self,
        onnx_bytes: bytes,
        *,
        feature_names: Sequence[str] | None = None,
        _info: _GraphInfo | None = None,
    ) -> None:
        super().__init__(onnx_bytes, feature_names=feature_names, _info=_info)
        assert self._info.classes is not None
        self.classes: np.ndarray = np.asarray(self._info.classes, dtype=np.int64)
        self.n_classes: int = len(self.classes)

    def predict_proba(self, X: Any) -> np.ndarray:
        return self._run(X)


class ForestRegressorRuntime(_ForestSession):
    """Compiled random-forest *regressor*.

    ``predict(X)``: ``X`` is one 1-D row or an ``(n, n_features)`` array. Returns float64
    ``(n,)``; a 1-D row gives ``(1,)``. Raises ValueError for the wrong width or NaN/inf.
    """

    task: ClassVar[str] = "regressor"

    def predict(self, X: Any) -> np.ndarray:
        return self._run(X)[:, 0]


def runtime_from_onnx(
    onnx_bytes: bytes, *, feature_names: Sequence[str] | None = None
) -> ForestRuntime | ForestRegressorRuntime:
    """Build the right runtime (classifier or regressor) for compiled forest bytes."""
    info = _inspect(_parse_onnx(bytes(onnx_bytes)))
    cls = ForestRuntime if info.task == "classifier" else ForestRegressorRuntime
    return cls(onnx_bytes, feature_names=feature_names, _info=info)


# --------------------------------------------------------------------------------------
# Artifacts
# --------------------------------------------------------------------------------------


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
    estimator_or_onnx: RandomForestClassifier | RandomForestRegressor | bytes,
    *,
    feature_names: Sequence[str],
    classes: Sequence[int] | None = None,
    training: Mapping[str, Any],
    compress: bool = False,
) -> Path:
    """Write ``<name>.onnx`` and ``<name>.manifest.json`` into ``directory``. Returns the manifest path.

    With ``compress`` the model is stored gzip-compressed as ``<name>.onnx.gz``
    (tree ensembles shrink about tenfold); the manifest's hash and size stay
    those of the ONNX bytes, checked after decompression.

    ``estimator_or_onnx`` is a fitted forest (compiled here) or bytes from
    :func:`compile_forest`. ``classes`` is optional for classifiers: if given, it must
    equal the model's class order. It must be None for regressors. ``training`` is a
    free JSON-serialisable dict (seed, data sizes, fault sizes, hyperparameters...);
    numpy scalars and arrays are converted. Both files are written atomically, the
    ONNX file first, so a manifest never points at a half-written model.
    """
    onnx_path, manifest_path = _paths(directory, name)
    if isinstance(estimator_or_onnx, (bytes, bytearray, memoryview)):
        onnx_bytes = bytes(estimator_or_onnx)
    else:
        onnx_bytes = compile_forest(estimator_or_onnx)
    info = _inspect(_parse_onnx(onnx_bytes))
    meta = info.metadata
    if not info.exact_format:
        raise ModelArtifactError(
            "ONNX graph lacks compile_forest's exactness structure (float32 input rounding, "
            "float64 thresholds/leaf weights); pass bytes produced by compile_forest"
        )
    missing = {"sklearn_version", "skl2onnx_version", "max_features"} - set(meta)
    if missing:
        raise ModelArtifactError(
            f"ONNX bytes lack {_METADATA_KEY} metadata {sorted(missing)}; "
            "pass bytes produced by compile_forest"
        )
    names = _check_feature_names(feature_names)
    if len(names) != info.n_features:
        raise ValueError(f"{len(names)} feature_names given for a {info.n_features}-feature model")
    fitted_names = getattr(estimator_or_onnx, "feature_names_in_", None)
    if fitted_names is not None and tuple(str(n) for n in fitted_names) != names:
        raise ValueError("feature_names differ from the estimator's feature_names_in_")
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
            created_utc=datetime.now(timezone.utc),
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
) -> tuple[ForestRuntime | ForestRegressorRuntime, ModelManifest]:
    """Load and verify ``<name>.onnx`` against ``<name>.manifest.json``.

    Order of checks: manifest JSON and schema; ONNX size and SHA-256 (before anything
    parses the model); ONNX parse, a protobuf decode that cannot execute code; the
    graph's task, input width, classes, tree count and opsets against the manifest;
    optionally the feature schema against ``expected_feature_names``; then the
    onnxruntime session. Every failure raises :class:`ModelArtifactError`.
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
    if manifest.compression == "gzip":
        data = _gunzip(onnx_path, data, manifest.onnx_bytes)
    digest = hashlib.sha256(data).hexdigest()
    if len(data) != manifest.onnx_bytes or digest != manifest.onnx_sha256:
        raise ModelArtifactError(
            f"{onnx_path} is corrupt or modified: {len(data)} bytes, sha256 {digest}; the "
            f"manifest expects {manifest.onnx_bytes} bytes, sha256 {manifest.onnx_sha256}"
        )

    info = _inspect(_parse_onnx(data))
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
                f"model {name!r} was trained on a different feature schema "
                f"(manifest hash {manifest.feature_schema_hash}, expected {want})"
            )

    cls = ForestRuntime if info.task == "classifier" else ForestRegressorRuntime
    runtime = cls(data, feature_names=manifest.feature_names, _info=info)
    return runtime, manifest


# --------------------------------------------------------------------------------------
# Benchmark: python -m aftc_companion.core.forest
# --------------------------------------------------------------------------------------


def _benchmark(
    n_calls: int = 2000, n_cold: int = 300, n_sklearn: int = 50, seed: int = 0
) -> dict[str, float]:
    """Single-row latency in ms, production shape (500 trees, m=8, 72 features, 5 classes)."""
    import time

    from sklearn.ensemble import RandomForestClassifier

    rng = np.random.default_rng(seed)
    X = rng.normal(size=(4000, 72))
    y = np.clip((X[:, 0] + X[:, 1] > 0).astype(int) + 2 * (X[:, 2] > 0.5) + (X[:, 3] > 1.5), 0, 4)
    clf = RandomForestClassifier(n_estimators=500, max_features=8, random_state=seed).fit(X, y)
    rt = ForestRuntime(compile_forest(clf))
    junk = np.ones(64 * 1024 * 1024 // 8)

    def timed(fn: Any, n: int, *, cold: bool = False) -> np.ndarray:
        ts = []
        for i in range(n):
            if cold:
                junk[::8] += 1.0  # touch 64 MB: evict the forest from L1/L2
            t0 = time.perf_counter()
            fn(X[i % len(X)])
            ts.append(time.perf_counter() - t0)
        return np.asarray(ts) * 1e3

    timed(rt.predict_proba, 100)
    warm = timed(rt.predict_proba, n_calls)
    cold = timed(rt.predict_proba, n_cold, cold=True)
    hot = timed(lambda _r: rt.predict_proba(X[0]), n_calls)
    sk = timed(lambda r: clf.predict_proba(r.reshape(1, -1)), n_sklearn)
    return {
        "onnx_varying_rows_ms": float(np.median(warm)),
        "onnx_cold_cache_ms": float(np.median(cold)),
        "onnx_cold_cache_p99_ms": float(np.percentile(cold, 99)),
        "onnx_same_row_ms": float(np.median(hot)),
        "sklearn_ms": float(np.median(sk)),
    }


if __name__ == "__main__":  # pragma: no cover
    print("single-row latency, 500 trees / max_features 8 / 72 features / 5 classes (ms):")
    for key, value in _benchmark().items():
        print(f"  {key:24s} {value:8.4f}")
