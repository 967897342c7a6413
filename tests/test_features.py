"""Tests for aftc_companion.core.features (paper Sec. 3.2, Eq. 16), held to the plain
pywt + scipy oracle in tests/oracles.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import pywt
from pydantic import ValidationError

from aftc_companion.core.features import (
    DEFAULT_CONFIG,
    FEATURE_NAMES,
    NODE_PATHS,
    NODE_ZERO_RTOL,
    STAT_NAMES,
    FeatureConfig,
    feature_names,
    node_paths,
    reconstruction_operator,
    wavelet_packet_features,
    wavelet_packet_features_one,
)
from aftc_companion.core.features import _node_signals  # white-box check of reconstruction

from .oracles import reference_features

SEED = 20240613
RTOL = 1e-9
ATOL = 1e-9
WINDOW = DEFAULT_CONFIG.window_samples  # 200
HOP = DEFAULT_CONFIG.hop_samples  # 20
N_FEATURES = 72
N_NODES = 8
N_RANDOM_WINDOWS = 25
BATCH_SIZE = 40
STEP_INDEX = 83
IMPULSE_INDEX = 117
IMPULSE_HEIGHT = 4.0
RAMP_SLOPE = 0.013
CONSTANT_LEVELS = (3.7, -0.25, 1e6)
HUGE_SCALE = 1e100  # x**4 overflows float64


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


def _reference_batch(windows: np.ndarray, config: FeatureConfig = DEFAULT_CONFIG) -> np.ndarray:
    return np.stack([reference_features(w, config) for w in windows])


def _fresh_packet_single_node(window: np.ndarray, path: str, config: FeatureConfig) -> np.ndarray:
    """The brief's literal construction: an empty packet holding only one node."""
    wp = pywt.WaveletPacket(data=window, wavelet=config.wavelet, mode=config.mode, maxlevel=config.level)
    solo = pywt.WaveletPacket(data=None, wavelet=config.wavelet, mode=config.mode, maxlevel=config.level)
    solo[path] = wp[path].data
    return solo.reconstruct(update=False)[: window.shape[-1]]


def _shaped_windows() -> dict[str, np.ndarray]:
    n = np.arange(WINDOW, dtype=np.float64)
    impulse = np.zeros(WINDOW)
    impulse[IMPULSE_INDEX] = IMPULSE_HEIGHT
    return {
        "step": np.where(n >= STEP_INDEX, 1.0, 0.0),
        "impulse": impulse,
        "ramp": RAMP_SLOPE * n - 0.7,
        "sine_5hz": np.sin(2 * np.pi * 5.0 * n / DEFAULT_CONFIG.sample_rate_hz),
    }


# --------------------------------------------------------------------------- fast == reference


def test_fast_matches_reference_random_windows(rng: np.random.Generator) -> None:
    windows = rng.standard_normal((N_RANDOM_WINDOWS, WINDOW)) * rng.uniform(0.01, 10.0, (N_RANDOM_WINDOWS, 1))
    np.testing.assert_allclose(
        wavelet_packet_features(windows), _reference_batch(windows), rtol=RTOL, atol=ATOL
    )


@pytest.mark.parametrize("kind", sorted(_shaped_windows()))
def test_fast_matches_reference_shaped_window(kind: str) -> None:
    window = _shaped_windows()[kind]
    np.testing.assert_allclose(
        wavelet_packet_features(window), reference_features(window), rtol=RTOL, atol=ATOL
    )


def test_fast_matches_reference_mixed_batch(rng: np.random.Generator) -> None:
    shaped = np.stack(list(_shaped_windows().values()))
    noisy = shaped + 0.05 * rng.standard_normal(shaped.shape)
    batch = np.concatenate(
        [shaped, noisy, rng.standard_normal((BATCH_SIZE, WINDOW)), np.zeros((1, WINDOW)), np.full((1, WINDOW), 2.5)]
    )
    fast = wavelet_packet_features(batch)
    assert fast.shape == (batch.shape[0], N_FEATURES)
    np.testing.assert_allclose(fast, _reference_batch(batch), rtol=RTOL, atol=ATOL)
    # Each row is independent of the others in the batch.
    np.testing.assert_array_equal(fast[3], wavelet_packet_features(batch[3]))


@pytest.mark.parametrize(
    ("wavelet", "mode", "level", "window_s"),
    [
        ("db2", "symmetric", 2, 0.2),
        ("db4", "periodization", 4, 0.201),  # odd length: trimming at every level matters
        ("sym5", "zero", 3, 0.157),
        ("haar", "smooth", 5, 0.256),
    ],
)
def test_fast_matches_reference_other_configs(
    rng: np.random.Generator, wavelet: str, mode: str, level: int, window_s: float
) -> None:
    cfg = FeatureConfig(window_s=window_s, wavelet=wavelet, mode=mode, level=level)
    windows = rng.standard_normal((5, cfg.window_samples))
    fast = wavelet_packet_features(windows, cfg)
    assert fast.shape == (5, cfg.n_features) == (5, 9 * 2**level)
    np.testing.assert_allclose(fast, _reference_batch(windows, cfg), rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize(
    ("wavelet", "mode", "level", "window_s"),
    [("db2", "symmetric", 3, 0.2), ("db4", "periodization", 4, 0.201), ("sym5", "zero", 3, 0.157)],
)
def test_the_online_path_matches_the_reference(rng: np.random.Generator, wavelet: str, mode: str, level: int, window_s: float) -> None:
    """One window through the banded reconstruction operator and the compiled statistics."""
    cfg = FeatureConfig(window_s=window_s, wavelet=wavelet, mode=mode, level=level)
    windows = [rng.standard_normal(cfg.window_samples) * rng.uniform(1e-4, 10.0) for _ in range(8)]
    windows += [np.zeros(cfg.window_samples), np.full(cfg.window_samples, 2.5), np.where(np.arange(cfg.window_samples) > 50, 1.0, 0.0)]
    for i, w in enumerate(windows):
        one = wavelet_packet_features_one(w, cfg)
        # noisy windows to the oracle's tolerance; where a window has stretches of exact zeros the
        # margin (peak over the squared mean square root) is ill-conditioned: the round-off left
        # where the filters cancel enters its square roots, up to 1.5e-6 relative here
        rtol = RTOL if i < 8 else 1e-5
        np.testing.assert_allclose(one, reference_features(w, cfg), rtol=rtol, atol=ATOL)
        np.testing.assert_allclose(one, wavelet_packet_features(w, cfg), rtol=rtol, atol=ATOL)
    with pytest.raises(ValueError, match="non-finite"):
        wavelet_packet_features_one(np.full(cfg.window_samples, np.nan), cfg)
    with pytest.raises(ValueError, match="overflowed"):
        wavelet_packet_features_one(np.full(cfg.window_samples, 1e200), cfg)


def test_the_reconstruction_operator_is_the_node_signals(rng: np.random.Generator) -> None:
    x = rng.standard_normal(WINDOW)
    op = reconstruction_operator()
    np.testing.assert_allclose((op @ x).reshape(8, WINDOW), _node_signals(x[np.newaxis], DEFAULT_CONFIG)[:, 0, :], rtol=0, atol=1e-13)
    assert not op.flags.writeable


def test_node_signals_match_single_node_wavelet_packet(rng: np.random.Generator) -> None:
    """For the default (symmetric) config, the vectorised per-node signals equal
    pywt's "fresh packet holding only that node" reconstruction, and they add
    back up to the window (perfect reconstruction)."""
    windows = np.vstack([rng.standard_normal((3, WINDOW)), np.stack(list(_shaped_windows().values()))])
    nodes = _node_signals(windows, DEFAULT_CONFIG)  # (nodes, n_windows, N)
    assert nodes.shape == (N_NODES, windows.shape[0], WINDOW)
    for i, window in enumerate(windows):
        for j, path in enumerate(NODE_PATHS):
            np.testing.assert_allclose(
                nodes[j, i], _fresh_packet_single_node(window, path, DEFAULT_CONFIG), rtol=0, atol=1e-12
            )
    np.testing.assert_allclose(nodes.sum(axis=0), windows, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- statistics definitions


def test_statistics_of_aaa_node_by_hand(rng: np.random.Generator) -> None:
    """Recompute the 9 statistics of node 0 from pywt + textbook formulas."""
    window = rng.standard_normal(WINDOW)
    x = _fresh_packet_single_node(window, NODE_PATHS[0], DEFAULT_CONFIG)
    ax = np.abs(x)
    rms = math.sqrt(np.mean(x**2))
    mu = x.mean()
    m2 = np.mean((x - mu) ** 2)
    expected = [
        rms / ax.mean(),
        ax.max() / np.mean(np.sqrt(ax)) ** 2,
        ax.max() / ax.mean(),
        ax.max() / rms,
        ax.mean(),
        x.std(),
        np.mean((x - mu) ** 3) / m2**1.5,
        np.mean((x - mu) ** 4) / m2**2 - 3.0,  # Fisher (excess) kurtosis
        np.mean(x**2),
    ]
    np.testing.assert_allclose(wavelet_packet_features(window)[:9], expected, rtol=RTOL, atol=ATOL)


# --------------------------------------------------------------------------- names and order


def test_feature_names_and_node_order() -> None:
    assert len(FEATURE_NAMES) == N_FEATURES == DEFAULT_CONFIG.n_features
    assert len(set(FEATURE_NAMES)) == N_FEATURES
    assert FEATURE_NAMES[0] == "n3_0_shape"
    assert FEATURE_NAMES[9] == "n3_1_shape"
    assert FEATURE_NAMES[-1] == "n3_7_mean_square"
    assert FEATURE_NAMES == feature_names(DEFAULT_CONFIG)
    assert [FEATURE_NAMES[9 * j + s] for j in range(N_NODES) for s in range(len(STAT_NAMES))] == [
        f"n3_{j}_{stat}" for j in range(N_NODES) for stat in STAT_NAMES
    ]
    wp = pywt.WaveletPacket(data=np.zeros(WINDOW), wavelet="db2", maxlevel=3)
    assert NODE_PATHS == tuple(n.path for n in wp.get_level(3, order="natural"))
    assert NODE_PATHS == ("aaa", "aad", "ada", "add", "daa", "dad", "dda", "ddd")
    # Documented band table: frequency rank of natural node j is the inverse Gray code of j.
    freq_paths = [n.path for n in wp.get_level(3, order="freq")]
    assert freq_paths == [NODE_PATHS[k ^ (k >> 1)] for k in range(N_NODES)]
    assert node_paths(2) == ("aa", "ad", "da", "dd")


# --------------------------------------------------------------------------- shapes


def test_shapes_1d_and_2d(rng: np.random.Generator) -> None:
    one = rng.standard_normal(WINDOW)
    assert wavelet_packet_features(one).shape == (N_FEATURES,)
    assert wavelet_packet_features(one[np.newaxis]).shape == (1, N_FEATURES)
    assert wavelet_packet_features(rng.standard_normal((7, WINDOW))).shape == (7, N_FEATURES)
    assert wavelet_packet_features(np.empty((0, WINDOW))).shape == (0, N_FEATURES)
    assert reference_features(one).shape == (N_FEATURES,)
    assert wavelet_packet_features(one).dtype == np.float64
    # list input and float32 input are accepted
    np.testing.assert_allclose(wavelet_packet_features(one.tolist()), wavelet_packet_features(one))
    assert wavelet_packet_features(one.astype(np.float32)).dtype == np.float64


@pytest.mark.parametrize(
    "bad_shape", [(WINDOW - 1,), (3, WINDOW + 1), (2, 3, WINDOW), ()]
)
def test_wrong_shape_raises(bad_shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="shape"):
        wavelet_packet_features(np.zeros(bad_shape))


def test_complex_input_raises() -> None:
    with pytest.raises(ValueError, match="real"):
        wavelet_packet_features(np.zeros(WINDOW, dtype=complex))


# --------------------------------------------------------------------------- degenerate input


def test_all_zero_window_gives_zero_features() -> None:
    for f in (wavelet_packet_features(np.zeros(WINDOW)), reference_features(np.zeros(WINDOW))):
        assert np.isfinite(f).all()
        np.testing.assert_array_equal(f, np.zeros(N_FEATURES))


@pytest.mark.parametrize("level", CONSTANT_LEVELS)
def test_constant_window_gives_finite_documented_features(level: float) -> None:
    window = np.full(WINDOW, level)
    fast = wavelet_packet_features(window)
    assert np.isfinite(fast).all()
    np.testing.assert_allclose(fast, reference_features(window), rtol=RTOL, atol=ATOL)
    by_node = fast.reshape(N_NODES, len(STAT_NAMES))
    stat = {name: i for i, name in enumerate(STAT_NAMES)}
    # All detail nodes are round-off only -> flushed to zero -> all features 0.
    np.testing.assert_array_equal(by_node[1:], 0.0)
    aaa = by_node[0]
    for ratio in ("shape", "margin", "pulse", "crest"):
        assert aaa[stat[ratio]] == pytest.approx(1.0, rel=1e-12)
    assert aaa[stat["abs_mean"]] == pytest.approx(abs(level), rel=1e-12)
    assert aaa[stat["mean_square"]] == pytest.approx(level**2, rel=1e-12)
    assert aaa[stat["std"]] <= 1e-12 * abs(level)
    assert aaa[stat["skew"]] == 0.0
    assert aaa[stat["kurtosis"]] == 0.0


def test_batch_of_constants_and_zero_rows_is_finite(rng: np.random.Generator) -> None:
    batch = np.repeat(rng.uniform(-5, 5, (10, 1)), WINDOW, axis=1)
    batch[::3] = 0.0
    assert np.isfinite(wavelet_packet_features(batch)).all()


def test_small_real_node_content_is_not_flushed() -> None:
    """A tiny but real component well above the flush threshold is kept."""
    window = np.full(WINDOW, 1.0)
    window[IMPULSE_INDEX] += 1e3 * NODE_ZERO_RTOL
    by_node = wavelet_packet_features(window).reshape(N_NODES, len(STAT_NAMES))
    assert (by_node[1:, STAT_NAMES.index("abs_mean")] > 0).all()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_raises(rng: np.random.Generator, bad: float) -> None:
    window = rng.standard_normal(WINDOW)
    window[STEP_INDEX] = bad
    with pytest.raises(ValueError, match="non-finite"):
        wavelet_packet_features(window)
    batch = rng.standard_normal((4, WINDOW))
    batch[2, 5] = bad
    with pytest.raises(ValueError, match="non-finite"):
        wavelet_packet_features(batch)
    with pytest.raises(ValueError, match="non-finite"):
        reference_features(window)


def test_overflowing_input_raises_instead_of_inf(rng: np.random.Generator) -> None:
    huge = HUGE_SCALE * rng.standard_normal(WINDOW)
    with pytest.raises(ValueError, match="overflow"):
        wavelet_packet_features(huge)
    with pytest.raises(ValueError, match="overflow"):
        reference_features(huge)


# --------------------------------------------------------------------------- config


def test_config_defaults() -> None:
    cfg = FeatureConfig()
    assert (cfg.window_samples, cfg.hop_samples, cfg.n_features) == (WINDOW, HOP, N_FEATURES)
    assert (cfg.wavelet, cfg.mode, cfg.level) == ("db2", "symmetric", 3)
    for name in ("sample_rate_hz", "window_s", "hop_s", "wavelet", "mode", "level"):
        assert FeatureConfig.model_fields[name].description


def _error_fields(exc: ValidationError) -> set[str]:
    return {str(e["loc"][0]) for e in exc.errors()}


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"window_s": 0.2005}, "window_s"),  # 200.5 samples
        ({"hop_s": 0.0205}, "hop_s"),  # 20.5 samples
        ({"hop_s": 0.0004}, "hop_s"),  # 0.4 samples
        ({"window_s": 0.05, "sample_rate_hz": 333.0}, "window_s"),  # 16.65 samples
        ({"window_s": 0.0}, "window_s"),
        ({"window_s": -0.2}, "window_s"),
        ({"hop_s": 0.0}, "hop_s"),
        ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
        ({"sample_rate_hz": -1000.0}, "sample_rate_hz"),
        ({"sample_rate_hz": math.nan}, "sample_rate_hz"),
        ({"window_s": math.inf}, "window_s"),
        ({"level": 0}, "level"),
        ({"level": 7}, "level"),  # too deep for 200 samples with db2
        ({"wavelet": "not-a-wavelet"}, "wavelet"),
        ({"wavelet": "morl"}, "wavelet"),  # continuous wavelet
        ({"mode": "mirror"}, "mode"),
        ({"bogus": 1}, "bogus"),  # extra="forbid"
    ],
)
def test_config_rejects_bad_values_naming_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValidationError) as exc_info:
        FeatureConfig(**kwargs)
    assert field in _error_fields(exc_info.value)
    assert field in str(exc_info.value)


def test_config_whole_samples_message_names_field() -> None:
    with pytest.raises(ValidationError, match=r"window_s must be a whole number"):
        FeatureConfig(window_s=0.2005)


def test_config_is_frozen() -> None:
    cfg = FeatureConfig()
    with pytest.raises(ValidationError):
        cfg.window_s = 0.3  # type: ignore[misc]
    assert hash(cfg) == hash(FeatureConfig())
