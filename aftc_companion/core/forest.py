"""Random-forest inference for the diagnoser: compiled ONNX forests, walked by numba.

Why ONNX
--------
The diagnoser evaluates a 500-tree classifier and two regressors (136 and 92 trees)
once per 20 ms control tick on one feature row. scikit-learn's ``predict_proba``
pays Python/joblib overhead per tree (about 29 ms per row on the 2-core target), far
beyond budget, so the forests are compiled, and stored as ONNX.

Storage must not execute code when loaded, so pickle and joblib are out. An ONNX file
is a protobuf message: parsing it only decodes data (numbers, strings, a graph of
standard operators), and loading it cannot execute code. A JSON manifest next to it
records where the model came from and what it expects
(:mod:`aftc_companion.io.artifacts`); the forests are compiled from scikit-learn by
:mod:`aftc_companion.research.forest_compiler`, whose docstring shows why their outputs
equal scikit-learn's.

This module checks that a graph is one compiled forest (one tree-ensemble node, standard
operators, no external data, the float32 input rounding and float64 thresholds of the
compiler) and runs it on one thread, on pre-bound single-row buffers, with one of two
engines (``engine=``):

* ``numba`` (default): the tree-ensemble node read into flat arrays and walked in compiled
  code (:mod:`aftc_companion.core.trees`), with the graph's semantics; its outputs equal
  onnxruntime's bit for bit (``tests/test_forest.py``).
* ``onnxruntime``: the same graph in an onnxruntime session (one thread, no spinning), the
  reference the tests compare against; onnxruntime is a test dependency only.

Why not onnxruntime in the daemon: its session held 126 MB for the 10.7 MB witness
classifier (146 594 nodes), the arrays hold 4.1 MB, and a single row costs about the same
(measured here, warm: 14.5 against 17.6 us for the witness classifier, 41 against 54 us
for the paper's; cold, both are dominated by the cache misses of walking the trees).

Measured latency (``python -m aftc_companion.research.forest_compiler``)
------------------------------------------------------
2-core Xeon dev machine, 500 trees, max_features=8, 72 features, 5 classes, trained on
4000 rows (about 1000 nodes per tree, depth about 23), one 1-D row per call, medians,
onnxruntime engine:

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

import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import onnx
from onnx import TensorProto, numpy_helper

from aftc_companion.core.trees import TreeArrays

__all__ = [
    "ForestRegressorRuntime",
    "ForestRuntime",
    "GraphInfo",
    "METADATA_KEY",
    "ENGINES",
    "ModelArtifactError",
    "inspect_graph",
    "parse_onnx",
    "runtime_from_onnx",
    "tree_arrays",
]

ML_DOMAIN = "ai.onnx.ml"
INPUT_NAME = "X"
#: Key of the compiler's provenance JSON in the ONNX ``metadata_props`` (a key of the stored files: keep it).
METADATA_KEY = "aftc_companion.forest"
TREE_OPS = {"classifier": "TreeEnsembleClassifier", "regressor": "TreeEnsembleRegressor"}
# Smallest magnitude that rounds to +-inf when cast to float32 (round-to-nearest-even):
# FLT_MAX + half an ulp (2**103). Any |x| >= this, or NaN/inf, is rejected, which is
# the same set of rows that sklearn's float32 check_array rejects.
_F32_OVERFLOW = float(np.finfo(np.float32).max) + 2.0**103


class ModelArtifactError(ValueError):
    """A model artifact is missing, malformed, corrupt, or does not match its manifest."""


def attr_map(node: onnx.NodeProto) -> dict[str, onnx.AttributeProto]:
    """The attributes of an ONNX node by name."""
    return {a.name: a for a in node.attribute}


# --------------------------------------------------------------------------------------
# Graph inspection (shared by the runtime and the artifact loader)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GraphInfo:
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


def parse_onnx(data: bytes) -> onnx.ModelProto:
    """Decode ONNX bytes (a protobuf decode: it cannot execute code)."""
    try:
        return onnx.load_model_from_string(data)
    except Exception as exc:  # protobuf DecodeError and friends
        raise ModelArtifactError(f"not a valid ONNX model: {exc}") from exc


def inspect_graph(model: onnx.ModelProto) -> GraphInfo:
    """What a compiled-forest graph is; ModelArtifactError when it is not one."""
    graph = model.graph
    if model.functions:
        raise ModelArtifactError("ONNX model defines local functions; not a compiled forest")
    for t in _iter_tensors(graph):
        if t.data_location == TensorProto.EXTERNAL or len(t.external_data) > 0:
            raise ModelArtifactError("ONNX model references external tensor data; refusing it")
    opset = {(o.domain or "ai.onnx"): int(o.version) for o in model.opset_import}
    if set(opset) - {"ai.onnx", ML_DOMAIN}:
        raise ModelArtifactError(f"ONNX model uses unsupported operator domains {sorted(opset)}")

    trees = [n for n in graph.node if n.domain == ML_DOMAIN and n.op_type in TREE_OPS.values()]
    if len(trees) != 1:
        raise ModelArtifactError(f"expected exactly one tree-ensemble node, found {len(trees)}")
    tree = trees[0]
    task = "classifier" if tree.op_type == TREE_OPS["classifier"] else "regressor"
    attrs = attr_map(tree)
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
        if prop.key == METADATA_KEY:
            try:
                metadata = json.loads(prop.value)
            except json.JSONDecodeError as exc:
                raise ModelArtifactError(f"bad {METADATA_KEY} metadata JSON: {exc}") from exc
    return GraphInfo(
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
    attrs = attr_map(tree)
    prefix = "class" if task == "classifier" else "target"
    for key in ("nodes_values_as_tensor", f"{prefix}_weights_as_tensor"):
        if key not in attrs or attrs[key].t.data_type != TensorProto.DOUBLE:
            return False
    return "nodes_values" not in attrs and f"{prefix}_weights" not in attrs



# --------------------------------------------------------------------------------------
# Runtime
# --------------------------------------------------------------------------------------


#: The engines that run a compiled forest: ``numba`` (default; :mod:`aftc_companion.core.trees`)
#: and ``onnxruntime`` (the reference, imported only when asked for).
ENGINES = ("numba", "onnxruntime")


def _session_options():
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def _tree_node(model: onnx.ModelProto) -> onnx.NodeProto:
    return next(n for n in model.graph.node if n.domain == ML_DOMAIN and n.op_type in TREE_OPS.values())


def _ints(attr: onnx.AttributeProto) -> np.ndarray:
    # streamed: a list of the (hundreds of thousands of) ints first would double the peak
    return np.fromiter(attr.ints, dtype=np.int64, count=len(attr.ints))


def tree_arrays(model: onnx.ModelProto, info: GraphInfo) -> TreeArrays:
    """The tree-ensemble node of a compiled-forest graph (``info.exact_format``) as
    :class:`TreeArrays`; ModelArtifactError when it is not one the engine can walk."""
    if not info.exact_format:
        raise ModelArtifactError("the numba engine runs compile_forest's exact graphs only (float32 input rounding, float64 thresholds)")
    node = _tree_node(model)
    a = attr_map(node)
    prefix = "class" if info.task == "classifier" else "target"
    post = a["post_transform"].s.decode() if "post_transform" in a else "NONE"
    if post != "NONE":
        raise ModelArtifactError(f"tree ensemble post_transform {post!r} (a compiled forest has NONE)")
    for key in ("base_values", "base_values_as_tensor"):
        if key in a and (np.any(np.asarray(a[key].floats)) or (a[key].HasField("t") and np.any(numpy_helper.to_array(a[key].t)))):
            raise ModelArtifactError("tree ensemble has base values (a compiled forest has none)")
    if info.task == "regressor":
        agg = a["aggregate_function"].s.decode() if "aggregate_function" in a else "SUM"
        n_targets = a["n_targets"].i if "n_targets" in a else 1
        if agg != "SUM" or n_targets != 1:
            raise ModelArtifactError(f"regressor aggregate {agg!r} over {n_targets} targets (a compiled forest sums one)")
    width = len(info.classes) if info.classes is not None else 1
    try:
        ids = _ints(a[f"{prefix}_ids"])
        # two classes with weights in one column: onnxruntime's binary case, (1 - p, p)
        binary = width == 2 and bool(np.all(ids == 0))
        if width == 2 and not binary and np.unique(ids).size < 2:
            raise ModelArtifactError("a two-class forest with weights for the second class only (onnxruntime reads it otherwise)")
        return TreeArrays.from_attributes(
            tree_ids=_ints(a["nodes_treeids"]),
            node_ids=_ints(a["nodes_nodeids"]),
            feature_ids=_ints(a["nodes_featureids"]),
            modes=[m.decode() for m in a["nodes_modes"].strings],
            thresholds=numpy_helper.to_array(a["nodes_values_as_tensor"].t),
            true_ids=_ints(a["nodes_truenodeids"]),
            false_ids=_ints(a["nodes_falsenodeids"]),
            weight_tree_ids=_ints(a[f"{prefix}_treeids"]),
            weight_node_ids=_ints(a[f"{prefix}_nodeids"]),
            weight_columns=ids,
            weights=numpy_helper.to_array(a[f"{prefix}_weights_as_tensor"].t),
            width=1 if binary else width,
            n_features=info.n_features,
            binary=binary,
        )
    except KeyError as exc:
        raise ModelArtifactError(f"tree ensemble lacks the attribute {exc.args[0]!r}") from None
    except ValueError as exc:
        raise ModelArtifactError(f"malformed tree ensemble: {exc}") from exc


class _ForestSession:
    """One compiled forest, run on one thread by the numba engine (or onnxruntime)."""

    task: ClassVar[str]

    def __init__(
        self,
        onnx_bytes: bytes,
        *,
        feature_names: Sequence[str] | None = None,
        engine: str = "numba",
        _info: GraphInfo | None = None,
        _model: onnx.ModelProto | None = None,
    ) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        model = _model if _model is not None else (parse_onnx(bytes(onnx_bytes)) if _info is None or engine == "numba" else None)
        info = _info if _info is not None else inspect_graph(model)
        if info.task != self.task:
            raise ModelArtifactError(
                f"{type(self).__name__} needs a {self.task} graph, got a {info.task} graph"
            )
        if feature_names is not None and len(feature_names) != info.n_features:
            raise ValueError(
                f"{len(feature_names)} feature names given for a {info.n_features}-feature model"
            )
        self.engine = engine
        self.n_features: int = info.n_features
        self.n_estimators: int = info.n_estimators
        self.feature_names: tuple[str, ...] | None = (
            tuple(feature_names) if feature_names is not None else None
        )
        self._info = info
        self._input_name = info.input_name
        self._output_names = [info.output_name]
        self._width = len(info.classes) if info.classes is not None else 1
        self._lock = threading.Lock()
        self._row_in = np.zeros((1, self.n_features), dtype=np.float64)
        self._trees: TreeArrays | None = None
        self._session = None
        if engine == "numba":
            assert model is not None
            self._trees = tree_arrays(model, info)
            self._row_out = np.zeros((1, self._width), dtype=np.float64)
            self._trees.predict(self._row_in, self._row_out)  # compiled (or loaded from cache) now, not in flight
            return
        import onnxruntime as ort

        try:
            self._session = ort.InferenceSession(
                bytes(onnx_bytes), _session_options(), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise ModelArtifactError(f"onnxruntime failed to load the model: {exc}") from exc
        # Pre-bound single-row buffers: the 20 ms loop reuses them, allocating only the
        # float64 copy that is returned.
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
        if self._trees is not None:
            if a.shape[0] == 1:
                with self._lock:
                    self._row_in[...] = a
                    self._trees.predict(self._row_in, self._row_out)
                    return self._row_out.copy()
            return self._trees.predict(np.ascontiguousarray(a))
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
        engine: str = "numba",
        _info: GraphInfo | None = None,
        _model: onnx.ModelProto | None = None,
    ) -> None:
        super().__init__(onnx_bytes, feature_names=feature_names, engine=engine, _info=_info, _model=_model)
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
    onnx_bytes: bytes, *, feature_names: Sequence[str] | None = None, engine: str = "numba"
) -> ForestRuntime | ForestRegressorRuntime:
    """Build the right runtime (classifier or regressor) for compiled forest bytes."""
    model = parse_onnx(bytes(onnx_bytes))
    info = inspect_graph(model)
    cls = ForestRuntime if info.task == "classifier" else ForestRegressorRuntime
    return cls(onnx_bytes, feature_names=feature_names, engine=engine, _info=info, _model=model)


