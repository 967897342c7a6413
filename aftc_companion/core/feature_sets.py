"""The diagnoser's feature vectors: the paper's set and ours.

``paper``
    Eq. 16: 72 wavelet-packet statistics of the LESO residual e_l over the
    0.2 s window.
``witness``
    The same 72, followed by the gyro-witness features of
    :mod:`aftc_companion.core.witness` (innovation steps against a 0.8 s
    baseline, repeated-sample and spike statistics, gain ratios), which keep
    a bias, a gain or a stuck sensor visible after the LESO has absorbed it.

One function computes either set for a batch of windows, offline (training)
and online (one window per decision) alike.
"""

from __future__ import annotations

import numpy as np

from aftc_companion.core.method import FeatureSet
from aftc_companion.core.features import DEFAULT_CONFIG, FEATURE_NAMES, FeatureConfig, all_finite, wavelet_packet_features, wavelet_packet_features_one
from aftc_companion.core.witness import HISTORY_SAMPLES, WITNESS_FEATURE_NAMES, witness_features, witness_features_checked, witness_features_one

__all__ = ["FeatureSet", "feature_names", "compute_features", "compute_features_one", "HISTORY_SAMPLES"]


def feature_names(feature_set: FeatureSet) -> tuple[str, ...]:
    names = tuple(FEATURE_NAMES)
    if FeatureSet(feature_set) is FeatureSet.WITNESS:
        names += WITNESS_FEATURE_NAMES
    return names


def compute_features(
    feature_set: FeatureSet,
    el_windows: np.ndarray,
    y_history: np.ndarray | None = None,
    nu_history: np.ndarray | None = None,
    config: FeatureConfig = DEFAULT_CONFIG,
) -> np.ndarray:
    """Feature rows for windows (n, window) of e_l and, for ``witness``, histories (n, 1000) of y and nu."""
    wpt = wavelet_packet_features(el_windows, config)
    if FeatureSet(feature_set) is FeatureSet.PAPER:
        return wpt
    if y_history is None or nu_history is None:
        raise ValueError("the witness feature set needs the y and nu histories")
    wit = witness_features(y_history, nu_history)
    return np.concatenate([wpt, wit], axis=-1)


def compute_features_one(feature_set: FeatureSet, el_window: np.ndarray, y_history=None, nu_history=None, config: FeatureConfig = DEFAULT_CONFIG) -> np.ndarray:
    """One feature row (1, n): the online path (:func:`wavelet_packet_features_one` and the
    compiled witness features), written in place into the row."""
    try:
        fs = FeatureSet(feature_set)
    except ValueError:
        wavelet_packet_features_one(el_window, config)  # a bad window is told first, as always
        raise
    if fs is FeatureSet.PAPER:
        return wavelet_packet_features_one(el_window, config)[None, :]
    n = config.n_features
    row = np.empty((1, n + len(WITNESS_FEATURE_NAMES)))
    wavelet_packet_features_one(el_window, config, out=row[0, :n])
    if y_history is None or nu_history is None:
        raise ValueError("the witness feature set needs the y and nu histories")
    y, nu = y_history, nu_history
    if type(y) is np.ndarray and type(nu) is np.ndarray and y.dtype == np.float64 == nu.dtype and y.ndim == 1 == nu.ndim and y.shape == nu.shape:
        if not witness_features_checked(y, nu, row[0, n:]):
            raise ValueError("witness history contains NaN or inf")
        return row
    if not (all_finite(y_history) and all_finite(nu_history)):
        raise ValueError("witness history contains NaN or inf")
    witness_features_one(np.ascontiguousarray(y_history, dtype=np.float64), np.ascontiguousarray(nu_history, dtype=np.float64), row[0, n:])
    return row
