"""Fixed-capacity sample history addressed by absolute sample index."""

from __future__ import annotations

import copy

import numpy as np

__all__ = ["History"]


class History:
    """The last ``capacity`` samples of a signal, readable and rewritable by absolute index.

    Sample ``k`` (0-based count of pushes) lives at ``k % capacity`` and again
    ``capacity`` further on, so the newest ``n`` samples are always one
    contiguous slice (:meth:`view_last`, no copy). Reading before the first
    sample gives the fill value, as a buffer pre-filled at start would.
    """

    def __init__(self, capacity: int, fill: float = 0.0, buffer: np.ndarray | None = None) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.fill = fill
        if buffer is None:
            self._buf = np.full(2 * capacity, fill)
        else:
            # a row of a bank of histories, written by a compiled kernel that pushes them all
            # at once (the caller keeps ``count`` equal to the pushes)
            if buffer.shape != (2 * capacity,) or buffer.dtype != np.float64:
                raise ValueError(f"buffer must be float64 of shape ({2 * capacity},)")
            self._buf = buffer
            self._buf[:] = fill
        self.count = 0  # samples pushed so far; the newest has index count - 1

    def __deepcopy__(self, memo: dict) -> History:
        """A copy whose buffer is still a row of its bank's copy (the bank copied once, through
        ``memo``): numpy copies a view as a detached array, and a kernel writing the copied
        bank would then write past the copied histories (a forked run, research/montecarlo.py)."""
        new = History.__new__(History)
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            if key == "_buf" and value.base is not None:
                base = value.base
                row = (value.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // base.strides[0]
                value = copy.deepcopy(base, memo)[row]
            else:
                value = copy.deepcopy(value, memo)
            setattr(new, key, value)
        return new

    def reset(self, fill: float | None = None) -> None:
        if fill is not None:
            self.fill = fill
        self._buf[:] = self.fill
        self.count = 0

    def push(self, value: float) -> None:
        i = self.count % self.capacity
        self._buf[i] = value
        self._buf[i + self.capacity] = value
        self.count += 1

    def _check(self, k0: int, k1: int) -> None:
        if k1 > self.count or k0 > k1:
            raise IndexError(f"range [{k0}, {k1}) outside the pushed samples [0, {self.count})")
        if k1 - k0 > self.capacity or k0 < self.count - self.capacity:
            raise IndexError(f"range [{k0}, {k1}) is older than the history's {self.capacity} samples")

    def range(self, k0: int, k1: int) -> np.ndarray:
        """Samples k0..k1-1 in time order (a copy); indices below 0 read as the fill value."""
        lo = max(k0, 0)
        self._check(lo, k1)
        idx = np.arange(lo, k1) % self.capacity
        vals = self._buf[idx]
        if k0 < 0:
            vals = np.concatenate([np.full(min(-k0, k1 - k0), self.fill), vals])
        return vals

    def last(self, n: int) -> np.ndarray:
        """The newest ``n`` samples in time order (fill-padded at the start of the run)."""
        return self.view_last(n).copy()

    def view_last(self, n: int) -> np.ndarray:
        """The newest ``n`` samples as a read-only view into the buffer (valid until the next write)."""
        if not 0 <= n <= self.capacity:
            raise IndexError(f"cannot view {n} samples of a {self.capacity}-sample history")
        end = (self.count - 1) % self.capacity + self.capacity + 1 if self.count else self.capacity
        v = self._buf[end - n : end]
        v.flags.writeable = False
        return v

    def assign(self, k0: int, values: np.ndarray) -> None:
        """Overwrite samples k0..k0+len-1 (all must still be held)."""
        values = np.asarray(values, dtype=np.float64)
        self._check(k0, k0 + values.size)
        idx = np.arange(k0, k0 + values.size) % self.capacity
        self._buf[idx] = values
        self._buf[idx + self.capacity] = values

    def __getitem__(self, k: int) -> float:
        if k < 0:
            return self.fill
        self._check(k, k + 1)
        return float(self._buf[k % self.capacity])
