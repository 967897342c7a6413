"""The naive path: the paper's features as a plain script would compute them (pywt and scipy).

:func:`reference_features` computes the Eq. 16 features of one window straight from
``pywt.WaveletPacket`` and ``scipy.stats`` (paper Sec. 3.2), one node at a time. It is the
oracle the fast paths of :mod:`aftc_companion.core.features` are held to (``tests/``), and the
baseline ``aftc bench`` measures them against. It shares only the public settings
(:class:`FeatureConfig`, :data:`NODE_ZERO_RTOL`, node order) with the code it checks, and
re-states the degenerate-value rules of that module's docstring itself. It needs scipy (the
``test`` or ``bench`` extra), imported when called.
"""

from __future__ import annotations

import numpy as np
import pywt

from aftc_companion.core.features import DEFAULT_CONFIG, NODE_ZERO_RTOL, FeatureConfig, node_paths

__all__ = ["reference_features"]

_EPS = float(np.finfo(np.float64).eps)


def reference_features(window: np.ndarray, config: FeatureConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Plain, obviously-correct Eq. 16 features of ONE window.

    For every level-``L`` node in natural order, a fresh packet of the window is
    fully decomposed, the data of every *other* level-``L`` node is set to zeros,
    and the packet is reconstructed with ``reconstruct(update=False)``. The 9
    statistics are then computed one node at a time with numpy and
    ``scipy.stats.skew/kurtosis`` (biased, Fisher).

    Why zero the other nodes rather than build an empty packet holding only the
    one node? The decomposed packet keeps every intermediate node's length, and
    pywt trims each level's idwt output to it; an empty ``WaveletPacket(data=None)``
    can only trim the final output. For ``symmetric`` mode the two agree bit for
    bit (tests/test_features.py checks this); for ``periodization`` with a window
    length not divisible by ``2**level`` the untrimmed surplus wraps around.

    Raises ValueError on a wrong shape, on non-finite input, and on overflow.
    """
    n = config.window_samples
    x = np.asarray(window, dtype=np.float64)
    if x.shape != (n,):
        raise ValueError(f"window must have shape ({n},), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("window contains non-finite values")
    features: list[float] = []
    for keep in node_paths(config.level):
        wp = pywt.WaveletPacket(data=x, wavelet=config.wavelet, mode=config.mode, maxlevel=config.level)
        for node in wp.get_level(config.level, order="natural"):
            if node.path != keep:
                node.data = np.zeros_like(node.data)
        rec = np.asarray(wp.reconstruct(update=False))[:n]
        if np.max(np.abs(rec)) <= NODE_ZERO_RTOL * np.max(np.abs(x)):
            rec = np.zeros_like(rec)  # round-off flush
        with np.errstate(over="ignore", invalid="ignore"):  # caught below
            features.extend(_reference_stats(rec))
    out = np.asarray(features, dtype=np.float64)
    if not np.isfinite(out).all():
        raise ValueError("features overflowed (non-finite result)")
    return out


def _reference_stats(x: np.ndarray) -> list[float]:
    """The 9 statistics of one node signal, one at a time (Eq. 16)."""
    import scipy.stats

    def ratio(num: float, den: float) -> float:
        return num / den if den > 0 else 0.0

    abs_mean = float(np.mean(np.abs(x)))
    rms = float(np.sqrt(np.mean(x**2)))
    peak = float(np.max(np.abs(x)))
    mean_sqrt_abs = float(np.mean(np.sqrt(np.abs(x))))
    mean = float(np.mean(x))
    m2 = float(np.mean((x - mean) ** 2))
    # Constant to floating-point resolution: scipy's NaN rule or its cancellation warning.
    constant = m2 <= (_EPS * abs(mean)) ** 2 or float(np.max(np.abs(x - mean))) < 10.0 * _EPS * abs(mean)
    if constant:
        skew, kurt = 0.0, 0.0
    else:
        skew = float(scipy.stats.skew(x))
        kurt = float(scipy.stats.kurtosis(x, fisher=True, bias=True))
    return [
        ratio(rms, abs_mean),
        ratio(peak, mean_sqrt_abs**2),
        ratio(peak, abs_mean),
        ratio(peak, rms),
        abs_mean,
        float(np.std(x)),
        skew,
        kurt,
        float(np.mean(x**2)),
    ]
