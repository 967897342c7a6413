"""Wavelet-packet features of the residual signal (paper Sec. 3.2, Eq. 16).

The diagnoser describes each window of a residual signal with statistics of
its level-3 wavelet-packet components:

* The residual is sampled at ``sample_rate_hz`` (1 kHz). A window holds
  ``window_s`` = 0.2 s (200 samples) and a new window starts every
  ``hop_s`` = 0.02 s (20 samples). See :class:`FeatureConfig`.
* Each window gets a three-level wavelet packet transform with the ``db2``
  wavelet. Each of the 8 level-3 nodes is then **reconstructed on its own**
  back to the signal domain, with every other level-3 node set to zero. This
  is what ``pywt.WaveletPacket(...).reconstruct(update=False)`` returns when
  only that node's coefficients are kept, trimmed to the window length.
  Because the transform is linear, the 8 node signals add back up to the
  window.
* Eq. 16 computes 9 statistics of each node signal ``x`` (length ``N``):

  ====  ===============  =====================================================
  idx   name             definition
  ====  ===============  =====================================================
  0     ``shape``        rms / abs_mean                      (shape factor)
  1     ``margin``       max|x| / mean(sqrt|x|)**2           (clearance factor)
  2     ``pulse``        max|x| / abs_mean                   (impulse factor)
  3     ``crest``        max|x| / rms                        (crest factor)
  4     ``abs_mean``     mean|x|
  5     ``std``          sqrt(mean((x - mean x)**2)), ddof=0 (the paper's
                         "mean square error")
  6     ``skew``         m3 / m2**1.5, biased (``scipy.stats.skew`` default)
  7     ``kurtosis``     m4 / m2**2 - 3: **Fisher (excess)** kurtosis, biased
                         (``scipy.stats.kurtosis`` default)
  8     ``mean_square``  mean(x**2)
  ====  ===============  =====================================================

  Here ``rms = sqrt(mean(x**2))`` and ``m_k`` is the k-th central moment with
  a divisor of N.

Feature order
    Node-major: ``features[9*j + s]`` is statistic ``s`` (table above) of node
    ``j``. The names are ``f"n3_{j}_{stat}"`` (see :data:`FEATURE_NAMES`),
    which gives 8 x 9 = 72 features for the default config.

Node order
    pywt's **'natural'** order (left to right in the tree, as in
    ``WaveletPacket.get_level(3, order="natural")``). It is also the
    ``(3, j)`` node numbering of MATLAB's ``wpdec``. The paths are in
    :data:`NODE_PATHS`: ``aaa aad ada add daa dad dda ddd``. Natural order is
    *not* frequency order. At 1 kHz each node covers a nominal 62.5 Hz band
    (the db2 filters are short, so neighbouring bands overlap a lot):

    ====  ====  ===============
    j     path  band (Hz)
    ====  ====  ===============
    0     aaa     0.0 -  62.5
    1     aad    62.5 - 125.0
    2     ada   187.5 - 250.0
    3     add   125.0 - 187.5
    4     daa   437.5 - 500.0
    5     dad   375.0 - 437.5
    6     dda   250.0 - 312.5
    7     ddd   312.5 - 375.0
    ====  ====  ===============

    (Frequency rank = inverse Gray code of ``j``.)

Extension mode
    pywt's default, ``"symmetric"`` (half-sample symmetric padding). A sensor
    bias fault puts a DC offset in the residual. Padding with ``"zero"``
    would then add an artificial step at both window edges and leak energy
    into the high-frequency detail nodes. ``"periodization"`` would add a
    jump wherever the two ends of the window differ. Symmetric padding keeps
    the window edges continuous. The mode is the :attr:`FeatureConfig.mode`
    field; the test oracle (``tests/oracles.py``) uses the same value.

Degenerate values (never NaN or inf)
    * A ratio whose denominator is exactly zero (shape, margin, pulse, crest
      of an all-zero node) is **0**.
    * skew and kurtosis are **0** when the node signal is constant to
      floating-point resolution. These are exactly the cases where
      ``scipy.stats.skew`` or ``scipy.stats.kurtosis`` would return NaN
      (``m2 <= (eps * mean)**2``) or warn about catastrophic cancellation
      (``max|x - mean| < 10 * eps * |mean|``).
    * Round-off flush. In floating point, the detail nodes of a constant
      window are not exactly zero: they hold noise of about ``1e-16 * |c|``,
      which would give large, meaningless ratio features (for example a
      margin factor near 1e3). So a node signal whose peak is at most
      :data:`NODE_ZERO_RTOL` (``1e-12``) times the window's peak ``max|x|``
      is set to exactly zero before its statistics are computed. A constant
      window therefore gives 0 for all 63 detail-node features. Its ``aaa``
      node gives shape = margin = pulse = crest = 1, abs_mean = ``|c|`` and
      skew = kurtosis = 0. Any physically meaningful component is many orders
      of magnitude above this threshold (float32 sensor resolution is about
      1e-7 relative), so the flush only removes floating-point noise.
    * With finite input, every feature is finite. Any NaN or inf in the
      input raises :class:`ValueError`. So does input large enough to
      overflow ``x**4`` (about ``|x| > 1e76``). Below about ``|x| < 1e-150``
      the squares underflow and the rms-based features lose accuracy
      (they stay finite).

Entry points
    :func:`wavelet_packet_features` handles a whole batch of windows in one
    vectorised pass (``pywt.dwt`` and ``pywt.idwt`` with ``axis=-1`` on the
    full array, looping only over the levels). The callers cut the windows:
    training takes a strided view of a whole run and passes every window it
    labels at once; the diagnoser passes the last window of its residual
    history, one per decision (:mod:`aftc_companion.core.feature_sets`).
    The plain per-window version the fast path is held to
    (``pywt.WaveletPacket`` and ``scipy.stats``) is a test oracle and lives
    in ``tests/oracles.py``, so scipy is not a run-time dependency.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pywt
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from aftc_companion.core.kernels import kernel

__all__ = [
    "DEFAULT_CONFIG",
    "FEATURE_NAMES",
    "NODE_PATHS",
    "NODE_ZERO_RTOL",
    "STAT_NAMES",
    "FeatureConfig",
    "feature_names",
    "node_paths",
    "reconstruction_operator",
    "wavelet_packet_features",
    "wavelet_packet_features_one",
]

#: The 9 statistics of Eq. 16, in feature order.
STAT_NAMES: tuple[str, ...] = (
    "shape",
    "margin",
    "pulse",
    "crest",
    "abs_mean",
    "std",
    "skew",
    "kurtosis",
    "mean_square",
)

#: A node signal with ``max|node| <= NODE_ZERO_RTOL * max|window|`` is treated
#: as exactly zero (round-off flush; see the module docstring).
NODE_ZERO_RTOL: float = 1e-12

_N_STATS = len(STAT_NAMES)
_EPS = float(np.finfo(np.float64).eps)
# Relative tolerance used to decide that a duration is a whole number of samples.
_WHOLE_SAMPLES_RTOL = 1e-9


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------


def _whole_samples(field: str, seconds: float, info: ValidationInfo) -> float:
    """Check that ``seconds * sample_rate_hz`` is a positive whole number."""
    rate = info.data.get("sample_rate_hz")
    if rate is None:  # sample_rate_hz failed its own validation; already reported
        return seconds
    samples = seconds * rate
    nearest = round(samples)
    if nearest < 1 or abs(samples - nearest) > _WHOLE_SAMPLES_RTOL * max(1.0, nearest):
        raise ValueError(
            f"{field}={seconds!r} s at sample_rate_hz={rate!r} Hz is {samples!r} "
            f"samples; {field} must be a whole number (>= 1) of samples"
        )
    return seconds


class FeatureConfig(BaseModel):
    """Window timing and wavelet-packet settings (paper Sec. 3.2)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sample_rate_hz: float = Field(
        1000.0,
        gt=0,
        allow_inf_nan=False,
        description="Sampling rate of the residual signal, Hz.",
    )
    window_s: float = Field(
        0.2,
        gt=0,
        allow_inf_nan=False,
        description="Window length t_w, s. Must be a whole number of samples.",
    )
    hop_s: float = Field(
        0.02,
        gt=0,
        allow_inf_nan=False,
        description="Hop t_s between window starts, s. Must be a whole number of samples.",
    )
    wavelet: str = Field(
        "db2",
        min_length=1,
        description="Discrete wavelet name understood by PyWavelets.",
    )
    mode: str = Field(
        "symmetric",
        min_length=1,
        description="PyWavelets signal extension mode (pywt default 'symmetric').",
    )
    level: int = Field(
        3,
        ge=1,
        le=10,
        description="Wavelet-packet decomposition level; 2**level nodes are used.",
    )

    @field_validator("window_s")
    @classmethod
    def _window_whole(cls, v: float, info: ValidationInfo) -> float:
        return _whole_samples("window_s", v, info)

    @field_validator("hop_s")
    @classmethod
    def _hop_whole(cls, v: float, info: ValidationInfo) -> float:
        return _whole_samples("hop_s", v, info)

    @field_validator("wavelet")
    @classmethod
    def _known_wavelet(cls, v: str) -> str:
        if v not in pywt.wavelist(kind="discrete"):
            raise ValueError(f"wavelet={v!r} is not a discrete PyWavelets wavelet")
        return v

    @field_validator("mode")
    @classmethod
    def _known_mode(cls, v: str) -> str:
        if v not in pywt.Modes.modes:
            raise ValueError(f"mode={v!r} is not one of {pywt.Modes.modes}")
        return v

    @field_validator("level")
    @classmethod
    def _level_fits_window(cls, v: int, info: ValidationInfo) -> int:
        d = info.data
        if not {"sample_rate_hz", "window_s", "wavelet"} <= d.keys():
            return v  # an earlier field failed; it is already reported
        n = round(d["window_s"] * d["sample_rate_hz"])
        max_level = pywt.dwt_max_level(n, _wavelet(d["wavelet"]).dec_len)
        if v > max_level:
            raise ValueError(
                f"level={v} too deep for a {n}-sample window with {d['wavelet']!r} "
                f"(max useful level {max_level})"
            )
        return v

    @property
    def window_samples(self) -> int:
        """Window length in samples (200 by default)."""
        return round(self.window_s * self.sample_rate_hz)

    @property
    def hop_samples(self) -> int:
        """Hop in samples (20 by default)."""
        return round(self.hop_s * self.sample_rate_hz)

    @property
    def n_nodes(self) -> int:
        """Number of wavelet-packet nodes at ``level`` (8 by default)."""
        return 2**self.level

    @property
    def n_features(self) -> int:
        """Features per window: 9 statistics x 2**level nodes (72 by default)."""
        return _N_STATS * self.n_nodes


DEFAULT_CONFIG = FeatureConfig()


def node_paths(level: int = 3) -> tuple[str, ...]:
    """Wavelet-packet node paths at ``level`` in pywt 'natural' order."""
    return tuple(
        "".join("ad"[(j >> (level - 1 - b)) & 1] for b in range(level))
        for j in range(2**level)
    )


def feature_names(config: FeatureConfig = DEFAULT_CONFIG) -> tuple[str, ...]:
    """Feature names in output order, e.g. ``"n3_0_shape"``, ..., ``"n3_7_mean_square"``."""
    lv = config.level
    return tuple(f"n{lv}_{j}_{s}" for j in range(config.n_nodes) for s in STAT_NAMES)


#: Level-3 node paths in feature order (pywt 'natural' order).
NODE_PATHS: tuple[str, ...] = node_paths(DEFAULT_CONFIG.level)
#: The 72 feature names for :data:`DEFAULT_CONFIG`, in output order.
FEATURE_NAMES: tuple[str, ...] = feature_names(DEFAULT_CONFIG)


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _wavelet(name: str) -> pywt.Wavelet:
    return pywt.Wavelet(name)


@functools.lru_cache(maxsize=None)
def _detail_masks(level: int) -> tuple[np.ndarray, ...]:
    """``masks[s][j]`` is True if node ``j``'s ancestor ``s`` levels up is a 'd' child.

    In natural order, bit ``s`` of the node index tells whether the branch
    taken at depth ``level - s`` is 'd' (1) or 'a' (0).
    """
    j = np.arange(2**level)
    masks = []
    for s in range(level):
        m = ((j >> s) & 1).astype(bool)[:, np.newaxis, np.newaxis]
        m.flags.writeable = False
        masks.append(m)
    return tuple(masks)


def _as_windows(windows: object, n: int, *, allow_2d: bool) -> np.ndarray:
    """Turn the input into a float64 array and validate it (shape, finiteness)."""
    if np.iscomplexobj(windows):
        raise ValueError("windows must be real-valued, got complex input")
    x = np.asarray(windows, dtype=np.float64)
    ndims = (1, 2) if allow_2d else (1,)
    if x.ndim not in ndims or x.shape[-1] != n:
        want = f"({n},) or (n_windows, {n})" if allow_2d else f"({n},)"
        raise ValueError(f"windows must have shape {want}, got {x.shape}")
    if not np.isfinite(x).all():
        bad = np.flatnonzero(~np.isfinite(x.reshape(-1)))
        raise ValueError(
            f"windows contain {bad.size} non-finite value(s) (NaN/inf), first at "
            f"flat index {int(bad[0])}; features of non-finite data are undefined"
        )
    return x


def _degenerate_moments(max_abs_dev: np.ndarray, m2: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """True where the signal is constant to floating-point resolution.

    This is the union of scipy.stats's two tests: its NaN rule for skew and
    kurtosis (``m2 <= (eps*mean)**2``) and its catastrophic-cancellation
    warning (``max|x-mean| < 10*eps*|mean|``). Skew and kurtosis are set to
    0 there.
    """
    abs_mean = np.abs(mean)
    return (m2 <= (_EPS * abs_mean) ** 2) | (max_abs_dev < 10.0 * _EPS * abs_mean)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den``, and 0 where ``den == 0`` (no warning, no NaN/inf)."""
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


@kernel("(f8[:]) -> b1")
def _all_finite_1d(a):  # pragma: no cover - compiled
    for v in a:
        if not math.isfinite(v):
            return False
    return True


def all_finite(a) -> bool:
    """``np.isfinite(a).all()``; one compiled pass for a 1-D float64 array (the online path's
    windows and rows: a tenth of NumPy's two calls), NumPy's otherwise."""
    if type(a) is np.ndarray and a.ndim == 1 and a.dtype == np.float64:
        return bool(_all_finite_1d(a))
    return bool(np.isfinite(a).all())


def _check_finite_output(features: np.ndarray) -> np.ndarray:
    if not all_finite(features):
        raise ValueError(
            "wavelet-packet features overflowed (non-finite result); input "
            "magnitude is too large (|x|**4 must fit in float64)"
        )
    return features


# ---------------------------------------------------------------------------
# Fast, batch-vectorised path
# ---------------------------------------------------------------------------


def _node_signals(x: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Reconstruct each level-``L`` node alone for every window at once.

    ``x``: (n_windows, N). Returns (2**L, n_windows, N), nodes in natural order.
    """
    wavelet = _wavelet(config.wavelet)
    mode = config.mode
    level = config.level

    # Analysis: every node of a level in one dwt call. Children of natural
    # node k are 2k ('a') and 2k+1 ('d').
    coeffs = x[np.newaxis]  # (1, n, N)
    lengths = [x.shape[-1]]
    for _ in range(level):
        a, d = pywt.dwt(coeffs, wavelet, mode, axis=-1)
        coeffs = np.stack((a, d), axis=1).reshape(-1, *a.shape[1:])
        lengths.append(a.shape[-1])

    # Synthesis: node j is rebuilt with every other node at zero. One idwt
    # call per level covers all nodes. Each row goes in as cA or cD,
    # depending on which branch its ancestor took, and the other input is
    # zero. Each level's output is trimmed to that level's analysis length,
    # as pywt does when reconstructing a decomposed WaveletPacket. So node
    # j's signal equals that packet's reconstruct(update=False) with every
    # other level-L node zeroed, which is exactly what the test oracle
    # (tests/oracles.py) computes.
    rec = coeffs
    for s, is_detail in enumerate(_detail_masks(level)):
        rec = pywt.idwt(
            np.where(is_detail, 0.0, rec),
            np.where(is_detail, rec, 0.0),
            wavelet,
            mode,
            axis=-1,
        )[..., : lengths[level - 1 - s]]
    return rec


def _stats(r: np.ndarray, window_peak: np.ndarray) -> np.ndarray:
    """The 9 Eq. 16 statistics along the last axis; appended as a new last axis.

    ``r``: node signals (nodes, n_windows, N). ``window_peak``: ``max|x|`` of
    each window, shape (n_windows,), used for the round-off flush.

    Skew and kurtosis come from central moments in numpy rather than from
    ``scipy.stats.skew/kurtosis``. The scipy functions cost about 0.4 ms
    *each* per call, which is over the whole per-window budget. They also
    return NaN (with a warning) for constant node signals. The formulas
    match scipy's biased defaults (Fisher kurtosis), and the test oracle
    (``tests/oracles.py``) checks them against scipy.
    """
    absr = np.abs(r)
    peak = absr.max(axis=-1)
    flush = peak <= NODE_ZERO_RTOL * window_peak  # round-off-only node signals
    if flush.any():
        r = np.where(flush[..., np.newaxis], 0.0, r)
        absr = np.abs(r)
        peak = np.where(flush, 0.0, peak)
    abs_mean = absr.mean(axis=-1)
    mean_sqrt_abs = np.sqrt(absr).mean(axis=-1)
    mean_square = np.square(r).mean(axis=-1)
    rms = np.sqrt(mean_square)

    mean = r.mean(axis=-1, keepdims=True)
    dev = r - mean
    dev2 = np.square(dev)
    m2 = dev2.mean(axis=-1)
    m3 = (dev2 * dev).mean(axis=-1)
    m4 = np.square(dev2).mean(axis=-1)
    degenerate = _degenerate_moments(np.abs(dev).max(axis=-1), m2, mean[..., 0])
    ok = ~degenerate
    skew = np.divide(m3, m2**1.5, out=np.zeros_like(m3), where=ok)
    kurt = np.divide(m4, np.square(m2), out=np.full_like(m4, 3.0), where=ok) - 3.0

    return np.stack(
        (
            _ratio(rms, abs_mean),  # shape
            _ratio(peak, np.square(mean_sqrt_abs)),  # margin
            _ratio(peak, abs_mean),  # pulse
            _ratio(peak, rms),  # crest
            abs_mean,
            np.sqrt(m2),  # std (ddof=0)
            skew,
            kurt,
            mean_square,
        ),
        axis=-1,
    )


# ---------------------------------------------------------------------------
# Online path: one window, a precomputed operator and one compiled pass
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def reconstruction_operator(config: FeatureConfig = DEFAULT_CONFIG) -> np.ndarray:
    """The node signals as one linear map: ``(operator @ x).reshape(2**L, N)`` equals
    :func:`_node_signals` of the window x (decomposition, the other nodes at zero,
    reconstruction and pywt's trimming are all linear in x, boundary extension included).

    Built once per configuration from the unit windows, shape ``(2**L * N, N)``, C order,
    read-only.
    """
    n = config.window_samples
    nodes = _node_signals(np.eye(n), config)  # (2**L, n unit windows, N)
    op = np.ascontiguousarray(nodes.transpose(0, 2, 1).reshape(-1, n))
    op.flags.writeable = False
    return op


@functools.lru_cache(maxsize=8)
def _banded_operator(config: FeatureConfig = DEFAULT_CONFIG) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`reconstruction_operator` as bands: each row's nonzero span (the filters are
    short: 38 of 200 columns for db2 at level 3) from its first column, and each band's
    coefficients stored once (a filter bank of 2**L phases repeats its rows away from the
    window's edges: 320 distinct bands of 1600 rows for db2 at level 3, bit for bit).

    Returns (first column per row, band index per row, distinct bands (k, width)); about
    100 kB, which stays in cache between decisions, against 2.6 MB dense.
    """
    op = reconstruction_operator(config)
    nz = op != 0.0
    first = np.where(nz.any(axis=1), nz.argmax(axis=1), 0)
    last = np.where(nz.any(axis=1), op.shape[1] - 1 - nz[:, ::-1].argmax(axis=1), 0)
    width = int((last - first).max()) + 1
    first = np.minimum(first, op.shape[1] - width)  # keep every band inside the window
    bands = np.stack([op[i, first[i] : first[i] + width] for i in range(op.shape[0])])
    coef, index = np.unique(bands, axis=0, return_inverse=True)
    out = (first.astype(np.int64), index.reshape(-1).astype(np.int64), np.ascontiguousarray(coef))
    for a in out:
        a.flags.writeable = False
    return out


#: Rows per group of :func:`_grouped_operator` (the lanes :func:`_grouped_apply` is written for).
_LANES = 8


@functools.lru_cache(maxsize=8)
def _grouped_operator(config: FeatureConfig = DEFAULT_CONFIG) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`_banded_operator` by groups of :data:`_LANES` consecutive rows that share their
    first column (a filter bank's phases: all 200 groups of db2 at level 3), each group's
    coefficients stored once, lane by lane (40 distinct groups, the same 97 kB as the
    distinct bands): (first column per group, group index per group, coefficients
    (k, width, lanes)). One window sample then multiplies a vector of lanes, each lane still
    summed over its band in its own order. None when the rows do not group so."""
    first, index, coef = _banded_operator(config)
    if first.size % _LANES:
        return None
    gfirst = first.reshape(-1, _LANES)
    if not np.all(gfirst == gfirst[:, :1]):
        return None
    groups, ginv = np.unique(index.reshape(-1, _LANES), axis=0, return_inverse=True)
    gcoef = np.ascontiguousarray(coef[groups].transpose(0, 2, 1))  # (k, width, lanes)
    out = (np.ascontiguousarray(gfirst[:, 0]), ginv.reshape(-1).astype(np.int64), gcoef)
    for a in out:
        a.flags.writeable = False
    return out


@kernel()
def _grouped_apply(gfirst, gindex, gcoef, x, out):  # pragma: no cover - compiled
    """:func:`_banded_apply` on :func:`_grouped_operator`'s groups of eight rows: each output
    row the same sum in the same order, s = 0, s += coef[k] * x[first + k] for k = 0, 1, ...;
    the eight lanes of a group run side by side in registers (13 us against 30 us a row at a
    time), which changes no lane's arithmetic."""
    width = gcoef.shape[1]
    for g in range(gfirst.size):
        f = gfirst[g]
        c = gcoef[gindex[g]]
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
        for k in range(width):
            xv = x[f + k]
            s0 += c[k, 0] * xv
            s1 += c[k, 1] * xv
            s2 += c[k, 2] * xv
            s3 += c[k, 3] * xv
            s4 += c[k, 4] * xv
            s5 += c[k, 5] * xv
            s6 += c[k, 6] * xv
            s7 += c[k, 7] * xv
        o = g * 8
        out[o] = s0
        out[o + 1] = s1
        out[o + 2] = s2
        out[o + 3] = s3
        out[o + 4] = s4
        out[o + 5] = s5
        out[o + 6] = s6
        out[o + 7] = s7


@kernel()
def _banded_apply(first, index, coef, x, out):  # pragma: no cover - compiled
    """out[i] = sum_k coef[index[i], k] x[first[i] + k]: the node signals of one window."""
    rows = first.size
    width = coef.shape[1]
    for i in range(rows):
        s = 0.0
        f = first[i]
        c = index[i]
        for k in range(width):
            s += coef[c, k] * x[f + k]
        out[i] = s


@kernel("(i8[::1], i8[::1], f8[:, ::1], f8[::1], i8, f8, f8, f8[::1]) -> b1")
def _features_one(first, index, coef, x, n_nodes, zero_rtol, eps, out):  # pragma: no cover - compiled
    """The whole online feature row of one window: False if the window is not finite."""
    peak = 0.0
    for v in x:
        if not math.isfinite(v):
            return False
        a = abs(v)
        if a > peak:
            peak = a
    r = np.empty(first.size)
    _banded_apply(first, index, coef, x, r)
    _stats_one(r.reshape(n_nodes, x.size), peak, zero_rtol, eps, out)
    return True


@kernel("(i8[::1], i8[::1], f8[:, :, ::1], f8[::1], i8, f8, f8, f8[::1]) -> i8")
def _features_one_grouped(gfirst, gindex, gcoef, x, n_nodes, zero_rtol, eps, out):  # pragma: no cover - compiled
    """:func:`_features_one` with the node signals by :func:`_grouped_apply` (the same
    numbers), and the row's finiteness checked in the same call: 0 if the window is not
    finite, 2 if the row is not (overflow), 1 otherwise."""
    peak = 0.0
    for v in x:
        if not math.isfinite(v):
            return 0
        a = abs(v)
        if a > peak:
            peak = a
    r = np.empty(gfirst.size * 8)
    _grouped_apply(gfirst, gindex, gcoef, x, r)
    _stats_one(r.reshape(n_nodes, x.size), peak, zero_rtol, eps, out)
    for v in out:
        if not math.isfinite(v):
            return 2
    return 1


@kernel()
def _stats_one(r, window_peak, zero_rtol, eps, out):  # pragma: no cover - compiled
    """The 9 Eq. 16 statistics of each node signal r[j] into out[j*9:(j+1)*9], one pass per
    node, with the degenerate-value rules of :func:`_stats`."""
    n_nodes, n = r.shape
    tiny = zero_rtol * window_peak
    for j in range(n_nodes):
        peak = 0.0
        for i in range(n):
            a = abs(r[j, i])
            if a <= tiny:
                # round-off where the filters cancel exactly (pywt's cascade gives 0 there;
                # the composed operator leaves ~1e-17, which a square root would magnify)
                r[j, i] = 0.0
            elif a > peak:
                peak = a
        flush = peak <= zero_rtol * window_peak
        s_abs = 0.0
        s_sqrt = 0.0
        s_sq = 0.0
        s = 0.0
        if not flush:
            for i in range(n):
                v = r[j, i]
                a = abs(v)
                s_abs += a
                s_sqrt += math.sqrt(a)
                s_sq += v * v
                s += v
        else:
            peak = 0.0
        abs_mean = s_abs / n
        mean_sqrt_abs = s_sqrt / n
        mean_square = s_sq / n
        mean = s / n
        m2 = 0.0
        m3 = 0.0
        m4 = 0.0
        max_dev = 0.0
        if not flush:
            for i in range(n):
                dv = r[j, i] - mean
                d2 = dv * dv
                m2 += d2
                m3 += d2 * dv
                m4 += d2 * d2
                if abs(dv) > max_dev:
                    max_dev = abs(dv)
        m2 /= n
        m3 /= n
        m4 /= n
        rms = math.sqrt(mean_square)
        abs_m = abs(mean)
        degenerate = (m2 <= (eps * abs_m) ** 2) or (max_dev < 10.0 * eps * abs_m)
        o = out[j * 9 : (j + 1) * 9]
        o[0] = rms / abs_mean if abs_mean > 0 else 0.0  # shape
        den = mean_sqrt_abs * mean_sqrt_abs
        o[1] = peak / den if den > 0 else 0.0  # margin
        o[2] = peak / abs_mean if abs_mean > 0 else 0.0  # pulse
        o[3] = peak / rms if rms > 0 else 0.0  # crest
        o[4] = abs_mean
        o[5] = math.sqrt(m2)  # std (ddof=0)
        o[6] = m3 / m2**1.5 if not degenerate else 0.0  # skew
        o[7] = m4 / (m2 * m2) - 3.0 if not degenerate else 0.0  # kurtosis (Fisher)
        o[8] = mean_square


def wavelet_packet_features_one(window: np.ndarray, config: FeatureConfig = DEFAULT_CONFIG, out: np.ndarray | None = None) -> np.ndarray:
    """:func:`wavelet_packet_features` of one window, the online path: the node signals by
    :func:`reconstruction_operator` (applied as its bands) and the statistics in one compiled
    call. Equal to the batch path to rounding (the sums run in another order), so the
    forest, which rounds its inputs to float32, reads the same features. About 20 us.
    """
    x = window if type(window) is np.ndarray and window.dtype == np.float64 and window.ndim == 1 and window.flags.c_contiguous else None
    if x is None or x.size != config.window_samples:
        x = _as_windows(window, config.window_samples, allow_2d=False)
    grouped = _grouped_operator(config)
    out = np.empty(config.n_features) if out is None else out
    if grouped is not None:
        code = _features_one_grouped(*grouped, x, config.n_nodes, NODE_ZERO_RTOL, _EPS, out)
        if code == 1:
            return out
        if code == 2:
            return _check_finite_output(out)  # raises
        _as_windows(x, config.window_samples, allow_2d=False)  # raises with the details
    first, index, coef = _banded_operator(config)
    if not _features_one(first, index, coef, x, config.n_nodes, NODE_ZERO_RTOL, _EPS, out):
        _as_windows(x, config.window_samples, allow_2d=False)  # raises with the details
    return _check_finite_output(out)


def wavelet_packet_features(
    windows: np.ndarray, config: FeatureConfig = DEFAULT_CONFIG
) -> np.ndarray:
    """Eq. 16 wavelet-packet features for one window or a batch of windows.

    Parameters
    ----------
    windows
        Shape ``(n_windows, config.window_samples)``, or ``(window_samples,)``
        for a single window. Must be finite and real.
    config
        Window and wavelet settings.

    Returns
    -------
    numpy.ndarray
        float64 of shape ``(n_windows, config.n_features)``, or
        ``(n_features,)`` for 1-D input. Columns follow :func:`feature_names`.

    Raises
    ------
    ValueError
        On a wrong shape, or on NaN/inf in the input (or non-finite results
        from overflow).
    """
    x = _as_windows(windows, config.window_samples, allow_2d=True)
    single = x.ndim == 1
    batch = x[np.newaxis] if single else x
    n_windows = batch.shape[0]
    if n_windows == 0:
        return np.empty((0, config.n_features))

    # Overflow (and the inf/inf it leads to) is caught by the finiteness check.
    with np.errstate(over="ignore", invalid="ignore"):
        stats = _stats(_node_signals(batch, config), np.abs(batch).max(axis=-1))
    features = stats.transpose(1, 0, 2).reshape(n_windows, config.n_features)
    _check_finite_output(features)
    return features[0] if single else features
