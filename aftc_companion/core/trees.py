"""A compiled forest's trees as flat arrays, walked by numba: the diagnoser's forest engine.

onnxruntime held 126 MB for the 500-tree witness classifier (10.7 MB of ONNX, 146 594
nodes), more than half the daemon's memory, for a graph that is one tree ensemble behind
two casts. This module reads that one node into one array of 8-byte node records (4.1 MB
with the leaf weights for the same forest) and walks them in compiled code, with the semantics of the graph
:mod:`aftc_companion.research.forest_compiler` emits (``ai.onnx.ml`` TreeEnsemble, opset 3):

* the input is rounded to float32 and back (the graph's ``Cast`` pair), then every branch
  compares ``x[feature] <= threshold`` in float64 (``BRANCH_LEQ``, the only branch mode
  taken); the walk compares the float32 input with the largest float32 not above the
  threshold, which is the same comparison (:data:`NODE`);
* each tree adds its leaf's float64 weights to the scores, trees in order, as onnxruntime
  does on one thread; the result is rounded to float32, the schema's output type, and
  returned as float64. The outputs equal onnxruntime's bit for bit (``tests/test_forest.py``
  compares them on random rows and on rows placed on the split thresholds).

A model cannot hang or crash the walk: every child must come after its parent within its
own tree, the true child right after it (sklearn numbers nodes depth first), so each walk
ends; every index is checked
when the arrays are built, and anything else is a :class:`ValueError` for the loader to
turn into ``ModelArtifactError``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aftc_companion.core.kernels import kernel

__all__ = ["TreeArrays", "predict_rows"]


#: One node, 8 bytes: the threshold as float32 and a link word (the split feature in the top 8
#: bits, 255 for a leaf; below it, a branch's false child as an offset from the node, a leaf's
#: row of ``values``). A branch's true child is the next node: sklearn numbers a tree's nodes
#: depth first, left (``x <= threshold``) first, so the walk's usual step is to the next record,
#: often in the same cache line. The input is float32, so ``x <= t`` in float64 is exactly
#: ``x <= t32`` with ``t32`` the largest float32 not above ``t``. Against 24-byte records of
#: float64 thresholds and explicit children: a third of the memory, and from a cold cache a row
#: 162 -> 128 us median (witness classifier; before that, five separate arrays: 162 -> 119 us
#: for the 24-byte records, another run), outputs identical.
NODE = np.dtype([("threshold", np.float32), ("link", np.uint32)])
LEAF_FEATURE = 255
_LOW24 = (1 << 24) - 1


@dataclass(frozen=True)
class TreeArrays:
    """One tree ensemble as flat arrays: :data:`NODE` records, each tree's root, the leaves'
    weights."""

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
        ordered = np.sort(flat)  # not np.unique: numpy 2.4 hashes, 0.3 s on the classifier's 10^5 leaves
        if np.any(ordered[1:] == ordered[:-1]):
            raise ValueError("a leaf has two weights for one column")
        values.reshape(-1)[flat] = wv
        rel = fc - n_sorted  # the false child's offset from its parent, within the tree
        if np.any(tc[branch] != n_sorted[branch] + 1):
            raise ValueError("a branch's true child is not the next node (not sklearn's depth-first numbering)")
        if n_features > LEAF_FEATURE or np.any(rel[branch] > _LOW24) or leaf_row.max() > _LOW24:
            raise ValueError("the forest is too large for 8-byte nodes (over 255 features or 2**24 leaves)")
        t32 = thr.astype(np.float32)
        above = t32.astype(np.float64) > thr  # rounded up: take the float32 below
        t32[above] = np.nextafter(t32[above], np.float32(-np.inf))
        nodes = np.zeros(n, dtype=NODE)
        nodes["threshold"] = np.where(branch, t32, np.float32(0.0))
        nodes["link"] = np.where(
            branch,
            (np.where(branch, feat, 0).astype(np.uint32) << 24) | np.where(branch, rel, 0).astype(np.uint32),
            (np.uint32(LEAF_FEATURE) << 24) | np.maximum(leaf_row, 0).astype(np.uint32),
        ).astype(np.uint32)
        return cls(nodes=nodes, roots=starts.astype(np.int32), values=values, binary=binary)

    @classmethod
    def from_arrays(cls, nodes: np.ndarray, roots: np.ndarray, values: np.ndarray, binary: bool, n_features: int) -> TreeArrays:
        """Arrays that :meth:`from_attributes` built once and were stored (the forests' array
        cache), checked again as the walk needs them, so that no stored file can send the walk
        out of its arrays: ValueError when a record could. Every branch's true child is the
        next node and its false child a later one, both within the branch's own tree; every
        leaf's row is a row of ``values``; every split feature is an input; no threshold NaN."""
        if not (isinstance(nodes, np.ndarray) and nodes.dtype == NODE and nodes.ndim == 1 and nodes.size > 0):
            raise ValueError("nodes must be a non-empty 1-D array of NODE records")
        if not (isinstance(roots, np.ndarray) and roots.dtype == np.int32 and roots.ndim == 1 and roots.size > 0):
            raise ValueError("roots must be a non-empty 1-D int32 array")
        if not (isinstance(values, np.ndarray) and values.dtype == np.float64 and values.ndim == 2 and values.shape[0] > 0):
            raise ValueError("values must be a non-empty 2-D float64 array")
        if (binary and values.shape[1] != 1) or not np.all(np.isfinite(values)):
            raise ValueError("leaf weights: a binary forest has one column, every weight finite")
        n = nodes.size
        r = roots.astype(np.int64)
        if r[0] != 0 or np.any(np.diff(r) <= 0) or r[-1] >= n:
            raise ValueError("roots must start at 0 and increase within the nodes")
        idx = np.arange(n, dtype=np.int64)
        end = np.append(r[1:], n)[np.searchsorted(r, idx, side="right") - 1]  # each node's tree end
        link = nodes["link"].astype(np.int64)
        feature, low = link >> 24, link & _LOW24
        leaf = feature == LEAF_FEATURE
        branch = ~leaf
        if np.any(low[leaf] >= values.shape[0]):
            raise ValueError("a leaf's row is outside the leaf weights")
        if np.any(feature[branch] >= n_features) or np.any(np.isnan(nodes["threshold"][branch])):
            raise ValueError("a split feature is outside the inputs, or a threshold is NaN")
        if np.any(low[branch] < 1) or np.any(idx[branch] + 1 >= end[branch]) or np.any(idx[branch] + low[branch] >= end[branch]):
            raise ValueError("a branch's child lies outside its own tree")
        return cls(nodes=nodes, roots=roots, values=values, binary=bool(binary))

    def predict(self, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Scores of the float64 rows ``X`` (n, n_features), float32-rounded, as float64
        (n, width). ``X`` must be C-contiguous float64 and already checked (finite)."""
        if out is None:
            out = np.empty((X.shape[0], self.width), dtype=np.float64)
        predict_rows(X, self.nodes, self.roots, self.values, self.binary, out)
        return out


@kernel("(f8[:, ::1], node[::1], i4[::1], f8[:, ::1], b1, f8[:, ::1]) -> void", records={"node": NODE})
def predict_rows(X, nodes, roots, values, binary, out):  # pragma: no cover - compiled
    """``out[r] = float32(sum over trees of the leaf weights reached by float32(X[r]))``;
    ``binary``: ``out[r] = float32(1 - p), float32(p)`` with p that sum (one column)."""
    width = values.shape[1]
    n_features = X.shape[1]
    x = np.empty(n_features, dtype=np.float32)
    acc = np.empty(width, dtype=np.float64)
    for r in range(X.shape[0]):
        for j in range(n_features):
            x[j] = np.float32(X[r, j])
        for c in range(width):
            acc[c] = 0.0
        for t in range(roots.size):
            i = roots[t]
            while True:
                node = nodes[i]
                feature = node.link >> 24
                if feature == 255:
                    break
                if x[feature] <= node.threshold:
                    i += 1
                else:
                    i += node.link & 0xFFFFFF
            row = nodes[i].link & 0xFFFFFF
            for c in range(width):
                acc[c] += values[row, c]
        if binary:
            out[r, 0] = np.float64(np.float32(1.0 - acc[0]))
            out[r, 1] = np.float64(np.float32(acc[0]))
        else:
            for c in range(width):
                out[r, c] = np.float64(np.float32(acc[c]))
