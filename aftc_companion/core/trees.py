"""A compiled forest's trees as flat arrays, walked by numba: the diagnoser's forest engine.

onnxruntime held 126 MB for the 500-tree witness classifier (10.7 MB of ONNX, 146 594
nodes), more than half the daemon's memory, for a graph that is one tree ensemble behind
two casts. This module reads that one node into one array of node records (6.5 MB with
the leaf weights for the same forest) and walks them in compiled code, with the semantics of the graph
:mod:`aftc_companion.research.forest_compiler` emits (``ai.onnx.ml`` TreeEnsemble, opset 3):

* the input is rounded to float32 and back (the graph's ``Cast`` pair), then every branch
  compares ``x[feature] <= threshold`` in float64 (``BRANCH_LEQ``, the only branch mode
  taken);
* each tree adds its leaf's float64 weights to the scores, trees in order, as onnxruntime
  does on one thread; the result is rounded to float32, the schema's output type, and
  returned as float64. The outputs equal onnxruntime's bit for bit (``tests/test_forest.py``
  compares them on random rows and on rows placed on the split thresholds).

A model cannot hang or crash the walk: every child must come after its parent within its
own tree (sklearn numbers nodes in pre-order), so each walk ends; every index is checked
when the arrays are built, and anything else is a :class:`ValueError` for the loader to
turn into ``ModelArtifactError``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["TreeArrays", "predict_rows"]


#: One node, 24 bytes: a walk step reads one record (one cache line at most), not five arrays;
#: from a cold cache this is 27 % faster per row (162 -> 119 us median, the witness classifier).
NODE = np.dtype(
    [("threshold", np.float64), ("feature", np.int32), ("true_child", np.int32), ("false_child", np.int32), ("leaf", np.int32)],
    align=True,
)


@dataclass(frozen=True)
class TreeArrays:
    """One tree ensemble as flat arrays; node ``i`` is a leaf when ``nodes[i].leaf >= 0``
    (the row of ``values``), a branch ``x[feature] <= threshold ? true_child : false_child``
    otherwise (global node indices)."""

    nodes: np.ndarray  # NODE (n_nodes,)
    roots: np.ndarray  # int32 (n_trees,): each tree's node 0
    values: np.ndarray  # float64 (n_leaves, width): the leaf weights (classes or one target)
    #: a two-class forest stored as onnxruntime's binary case: one weight column, the
    #: second class's share p; the output is (1 - p, p)
    binary: bool = False

    @property
    def n_trees(self) -> int:
        return int(self.roots.size)

    @property
    def width(self) -> int:
        return 2 if self.binary else int(self.values.shape[1])

    @property
    def nbytes(self) -> int:
        return self.nodes.nbytes + self.roots.nbytes + self.values.nbytes

    @classmethod
    def from_attributes(
        cls,
        *,
        tree_ids: np.ndarray,
        node_ids: np.ndarray,
        feature_ids: np.ndarray,
        modes: list[str],
        thresholds: np.ndarray,
        true_ids: np.ndarray,
        false_ids: np.ndarray,
        weight_tree_ids: np.ndarray,
        weight_node_ids: np.ndarray,
        weight_columns: np.ndarray,
        weights: np.ndarray,
        width: int,
        n_features: int,
        binary: bool = False,
    ) -> TreeArrays:
        """Build from a TreeEnsemble node's attributes; ValueError when they are not a
        well-formed forest of ``BRANCH_LEQ`` and ``LEAF`` nodes over ``n_features`` inputs.
        ``binary``: two classes stored as one column (``width`` is then 1)."""
        tree_ids = np.asarray(tree_ids, dtype=np.int64)
        node_ids = np.asarray(node_ids, dtype=np.int64)
        n = tree_ids.size
        arrays = (node_ids, feature_ids, thresholds, true_ids, false_ids)
        if n == 0 or any(np.asarray(a).size != n for a in arrays) or len(modes) != n:
            raise ValueError("tree-ensemble node attributes are empty or of different lengths")
        mode = np.asarray(modes)
        is_leaf = mode == "LEAF"
        if not np.all(is_leaf | (mode == "BRANCH_LEQ")):
            bad = sorted(set(mode[~(is_leaf | (mode == "BRANCH_LEQ"))].tolist()))
            raise ValueError(f"unsupported tree node modes {bad} (a compiled forest has BRANCH_LEQ and LEAF only)")
        # trees 0..T-1, each with nodes 0..n_t-1 (any order in the attributes)
        order = np.lexsort((node_ids, tree_ids))
        t_sorted, n_sorted = tree_ids[order], node_ids[order]
        trees, starts, counts = np.unique(t_sorted, return_index=True, return_counts=True)
        if trees[0] != 0 or not np.array_equal(trees, np.arange(trees.size)):
            raise ValueError("tree ids must be 0..n_trees-1")
        expect = np.arange(n) - np.repeat(starts, counts)
        if not np.array_equal(n_sorted, expect):
            raise ValueError("node ids must be 0..n-1 within each tree, each once")
        offset = np.repeat(starts, counts)  # global position of each sorted node's tree start
        feat = np.asarray(feature_ids, dtype=np.int64)[order]
        thr = np.asarray(thresholds, dtype=np.float64)[order]
        leaf_sorted = is_leaf[order]
        tc = np.asarray(true_ids, dtype=np.int64)[order]
        fc = np.asarray(false_ids, dtype=np.int64)[order]
        branch = ~leaf_sorted
        size = np.repeat(counts, counts)
        for name, child in (("true", tc), ("false", fc)):
            c = child[branch]
            if np.any(c <= n_sorted[branch]) or np.any(c >= size[branch]):
                raise ValueError(f"a branch's {name} child must be a later node of its own tree")
        if np.any(feat[branch] < 0) or np.any(feat[branch] >= n_features):
            raise ValueError(f"a split feature is outside 0..{n_features - 1}")
        if np.any(np.isnan(thr[branch])):
            raise ValueError("a split threshold is NaN")
        leaf_row = np.full(n, -1, dtype=np.int64)
        leaf_row[leaf_sorted] = np.arange(int(leaf_sorted.sum()))
        # the weights: one row per leaf, at most one entry per (leaf, column)
        wt = np.asarray(weight_tree_ids, dtype=np.int64)
        wn = np.asarray(weight_node_ids, dtype=np.int64)
        wc = np.asarray(weight_columns, dtype=np.int64)
        wv = np.asarray(weights, dtype=np.float64)
        if not (wt.size == wn.size == wc.size == wv.size):
            raise ValueError("leaf weight attributes are of different lengths")
        if np.any(wt < 0) or np.any(wt >= trees.size) or np.any(wn < 0) or np.any(wn >= counts[np.clip(wt, 0, trees.size - 1)]):
            raise ValueError("a leaf weight refers to a node that does not exist")
        pos = starts[wt] + wn
        rows = leaf_row[pos]
        if np.any(rows < 0):
            raise ValueError("a leaf weight is on a branch node")
        if np.any(wc < 0) or np.any(wc >= width):
            raise ValueError(f"a leaf weight's column is outside 0..{width - 1}")
        if not np.all(np.isfinite(wv)):
            raise ValueError("a leaf weight is not finite")
        values = np.zeros((int(leaf_sorted.sum()), width), dtype=np.float64)
        flat = rows * width + wc
        if np.unique(flat).size != flat.size:
            raise ValueError("a leaf has two weights for one column")
        values.reshape(-1)[flat] = wv
        nodes = np.zeros(n, dtype=NODE)
        nodes["threshold"] = np.where(branch, thr, 0.0)
        nodes["feature"] = np.where(branch, feat, 0)
        nodes["true_child"] = np.where(branch, offset + tc, 0)
        nodes["false_child"] = np.where(branch, offset + fc, 0)
        nodes["leaf"] = leaf_row
        return cls(nodes=nodes, roots=starts.astype(np.int32), values=values, binary=binary)

    def predict(self, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Scores of the float64 rows ``X`` (n, n_features), float32-rounded, as float64
        (n, width). ``X`` must be C-contiguous float64 and already checked (finite)."""
        if out is None:
            out = np.empty((X.shape[0], self.width), dtype=np.float64)
        predict_rows(X, self.nodes, self.roots, self.values, self.binary, out)
        return out


@njit(cache=True, nogil=True)
def predict_rows(X, nodes, roots, values, binary, out):  # pragma: no cover - compiled
    """``out[r] = float32(sum over trees of the leaf weights reached by float32(X[r]))``;
    ``binary``: ``out[r] = float32(1 - p), float32(p)`` with p that sum (one column)."""
    width = values.shape[1]
    n_features = X.shape[1]
    x = np.empty(n_features, dtype=np.float64)
    acc = np.empty(width, dtype=np.float64)
    for r in range(X.shape[0]):
        for j in range(n_features):
            x[j] = np.float64(np.float32(X[r, j]))
        for c in range(width):
            acc[c] = 0.0
        for t in range(roots.size):
            i = roots[t]
            while nodes[i].leaf < 0:
                node = nodes[i]
                if x[node.feature] <= node.threshold:
                    i = node.true_child
                else:
                    i = node.false_child
            row = nodes[i].leaf
            for c in range(width):
                acc[c] += values[row, c]
        if binary:
            out[r, 0] = np.float64(np.float32(1.0 - acc[0]))
            out[r, 1] = np.float64(np.float32(acc[0]))
        else:
            for c in range(width):
                out[r, c] = np.float64(np.float32(acc[c]))
