"""scikit-learn random forests compiled to exact ONNX graphs (training time only).

The diagnoser runs the graphs with :mod:`aftc_companion.core.forest`; scikit-learn and
skl2onnx are needed here, to compile, and nowhere on the run-time path.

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

Latency of the compiled forests: :mod:`aftc_companion.core.forest` (measured by
:func:`latency_benchmark`, ``python -m aftc_companion.research.forest_compiler``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from aftc_companion import __version__ as _AFTC_VERSION
from aftc_companion.io.artifacts import save_artifact
from aftc_companion.core.forest import ENGINES, INPUT_NAME, METADATA_KEY, ML_DOMAIN, TREE_OPS, ForestRuntime, attr_map

if TYPE_CHECKING:
    from sklearn.ensemble import RandomForestClassifier, RandomForestRegressor

__all__ = ["TARGET_OPSET", "compile_forest", "save_forest", "latency_benchmark"]

#: Opsets of the graphs produced by :func:`compile_forest`.
TARGET_OPSET: Mapping[str, int] = MappingProxyType({"ai.onnx": 18, "ai.onnx.ml": 3})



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
    attrs = attr_map(node)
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
        initial_types=[(INPUT_NAME, FloatTensorType([None, n_features]))],
        target_opset={"": TARGET_OPSET["ai.onnx"], ML_DOMAIN: TARGET_OPSET[ML_DOMAIN]},
        options=options,
    )
    trees = [n for n in model.graph.node if n.op_type == TREE_OPS[task] and n.domain == ML_DOMAIN]
    if len(trees) != 1 or list(trees[0].input) != [INPUT_NAME]:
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
            "Cast", [INPUT_NAME], ["X_float32"], to=TensorProto.FLOAT, name="round_to_float32"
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
            helper.make_opsetid(ML_DOMAIN, TARGET_OPSET[ML_DOMAIN]),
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
    helper.set_model_props(model, {METADATA_KEY: json.dumps(meta, sort_keys=True)})
    model.doc_string = (
        f"aftc_companion random forest {task}: skl2onnx graph with float64 sklearn "
        "thresholds/leaf values (ai.onnx.ml opset 3) and an in-graph float32 rounding "
        "of the input."
    )
    onnx.checker.check_model(model)
    return model.SerializeToString()





def save_forest(
    directory: str | Path,
    name: str,
    estimator: RandomForestClassifier | RandomForestRegressor,
    *,
    feature_names: Sequence[str],
    classes: Sequence[int] | None = None,
    training: Mapping[str, Any],
    compress: bool = False,
    created_utc=None,
) -> Path:
    """Compile a fitted forest and store it with its manifest (see :func:`~aftc_companion.io.artifacts.save_artifact`)."""
    fitted_names = getattr(estimator, "feature_names_in_", None)
    if fitted_names is not None and tuple(str(n) for n in fitted_names) != tuple(feature_names):
        raise ValueError("feature_names differ from the estimator's feature_names_in_")
    return save_artifact(directory, name, compile_forest(estimator), feature_names=feature_names, classes=classes, training=training, compress=compress, created_utc=created_utc)


def latency_benchmark(
    n_calls: int = 2000, n_cold: int = 300, n_sklearn: int = 50, seed: int = 0
) -> dict[str, float]:
    """Single-row latency in ms, production shape (500 trees, m=8, 72 features, 5 classes)."""
    import time

    from sklearn.ensemble import RandomForestClassifier

    rng = np.random.default_rng(seed)
    X = rng.normal(size=(4000, 72))
    y = np.clip((X[:, 0] + X[:, 1] > 0).astype(int) + 2 * (X[:, 2] > 0.5) + (X[:, 3] > 1.5), 0, 4)
    clf = RandomForestClassifier(n_estimators=500, max_features=8, random_state=seed).fit(X, y)
    graph = compile_forest(clf)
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

    out: dict[str, float] = {}
    for engine in ENGINES:
        rt = ForestRuntime(graph, engine=engine)
        timed(rt.predict_proba, 100)
        warm = timed(rt.predict_proba, n_calls)
        cold = timed(rt.predict_proba, n_cold, cold=True)
        hot = timed(lambda _r, rt=rt: rt.predict_proba(X[0]), n_calls)
        out |= {
            f"{engine}_varying_rows_ms": float(np.median(warm)),
            f"{engine}_cold_cache_ms": float(np.median(cold)),
            f"{engine}_cold_cache_p99_ms": float(np.percentile(cold, 99)),
            f"{engine}_same_row_ms": float(np.median(hot)),
        }
    sk = timed(lambda r: clf.predict_proba(r.reshape(1, -1)), n_sklearn)
    return out | {"sklearn_ms": float(np.median(sk))}


if __name__ == "__main__":  # pragma: no cover
    print("single-row latency, 500 trees / max_features 8 / 72 features / 5 classes (ms):")
    for key, value in latency_benchmark().items():
        print(f"  {key:24s} {value:8.4f}")

