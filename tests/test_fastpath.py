"""The diagnoser's fast paths give the very numbers of the plain paths they replace (issue 10).

Each fast path (one compiled call per sample for the tracker, the histories and the change
statistic; the node signals by groups of eight rows; the sample's refusal in one pass; the
status copied instead of rebuilt; the model-free scale compiled) is held here bit for bit
against the plain computation it stands for, on inputs chosen to reach its edges. The closed
loop's golden digests (tests/test_closed_loop_golden.py) hold the whole.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aftc_companion.core import features as F
from aftc_companion.core.diagnosis.model_free import _median_abs
from aftc_companion.core.diagnosis.nominal import _sample_step
from aftc_companion.core.diagnosis.state import Signals
from aftc_companion.core.diagnosis.status import FaultStatus, evolve_status
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.history import History
from aftc_companion.core.samples import _FIELD_KINDS, ImuSample
from aftc_companion.core.tracker import ResidualTracker, TrackerConfig, TrackerOutput
from aftc_companion.core.witness import HISTORY_SAMPLES, witness_glr


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


@pytest.mark.parametrize(
    ("wavelet", "mode", "level", "window_s"),
    [("db2", "symmetric", 3, 0.2), ("db4", "periodization", 4, 0.2), ("sym5", "zero", 3, 0.16)],
)
def test_grouped_node_signals_are_the_banded_ones_bit_for_bit(wavelet: str, mode: str, level: int, window_s: float) -> None:
    cfg = F.FeatureConfig(window_s=window_s, wavelet=wavelet, mode=mode, level=level)
    first, index, coef = F._banded_operator(cfg)
    grouped = F._grouped_operator(cfg)
    if (wavelet, level) == ("db2", 3):
        assert grouped is not None  # the shipped configuration takes the fast path
    if grouped is None:
        pytest.skip("this configuration's rows do not group by eight")
    rng = np.random.default_rng(5)
    a, b = np.empty(first.size), np.empty(first.size)
    n = cfg.window_samples
    windows = [rng.standard_normal(n) * 10.0 ** rng.uniform(-12, 12) for _ in range(50)]
    windows += [np.zeros(n), -np.zeros(n), np.where(np.arange(n) % 7 == 0, -1.0, 0.0)]
    for x in windows:
        F._banded_apply(first, index, coef, x, a)
        F._grouped_apply(*grouped, x, b)
        assert np.array_equal(_bits(a), _bits(b))
    # and the whole row, through the one public entry
    x = windows[0]
    row = F.wavelet_packet_features_one(x, cfg)
    plain = np.empty(cfg.n_features)
    assert F._features_one(first, index, coef, x, cfg.n_nodes, F.NODE_ZERO_RTOL, F._EPS, plain)
    assert np.array_equal(_bits(row), _bits(plain))


def test_one_sample_kernel_is_the_tracker_the_pushes_and_the_statistic() -> None:
    """The nominal engine's per-sample call against the calls it fuses, over a stream long
    enough to wrap the histories, with the stuck substitution switched on midway."""
    rng = np.random.default_rng(11)
    cfg = TrackerConfig(innovation_gate_rad=0.025)
    fused, plain = ResidualTracker(cfg), ResidualTracker(cfg)
    cap = 1500
    sig = Signals(cap)
    ref = {name: History(cap) for name in ("el", "y", "nu", "cf", "rate", "raw")}
    n = 4000
    for k in range(n):
        y = 0.1 * math.sin(k * 1e-3) + rng.normal(0, 3e-3) + (0.05 if k > 2500 else 0.0)
        u, r = rng.normal(0, 0.05), 0.1 * math.sin(k * 1e-3)
        roll, gy, gz = rng.normal(0, 0.3), rng.normal(0, 0.5), rng.normal(0, 0.5)
        stuck = k >= 3000
        if k == 3000:
            for tr in (fused, plain):
                tr.freeze()
                tr.substitute(True)
        glr_n = HISTORY_SAMPLES if k + 1 >= HISTORY_SAMPLES and k % 3 else 0
        p = fused.next_params(y, roll, gy, gz)
        y_used, z = _sample_step(fused.state, p, y, u, r, roll, gy, gz, y + 1e-3, stuck, sig.bank, k, glr_n, fused.out)
        sig.pushed()
        out = plain.update(y, u, r, roll, gy, gz)
        y_ref = float(out[TrackerOutput.USED]) if stuck else y
        rate = gy * math.cos(roll) - gz * math.sin(roll)
        for name, v in zip(ref, (out[TrackerOutput.EL], y_ref, out[TrackerOutput.NU], out[TrackerOutput.CF], rate, y + 1e-3)):
            ref[name].push(v)
        assert y_used == y_ref
        assert np.array_equal(_bits(fused.state), _bits(plain.state)) and np.array_equal(_bits(fused.out), _bits(out))
        if glr_n:
            assert z == float(witness_glr(ref["nu"].view_last(HISTORY_SAMPLES)))
        else:
            assert math.isnan(z)
    for name, h in ref.items():
        mine = getattr(sig, name)
        assert mine.count == h.count == n
        assert np.array_equal(_bits(mine.range(n - cap, n)), _bits(h.range(n - cap, n))), name
        assert np.array_equal(_bits(mine._buf), _bits(h._buf)), name


def _refusal_loop(s: ImuSample) -> str | None:
    """ImuSample.refusal as it was, one field at a time."""
    for name, required, limit in _FIELD_KINDS:
        v = getattr(s, name)
        if v - v == 0.0:
            if abs(v) > limit:
                return f"{name} beyond its physical bound"
        elif required or v == v:
            return "not finite"
    return None


def test_refusal_fast_path_says_what_the_field_loop_says() -> None:
    rng = np.random.default_rng(3)
    names = [f.name for f in dataclasses.fields(ImuSample)]
    specials = [math.nan, math.inf, -math.inf, 1e300, -0.0, 0.0, 36.0, 1e9 + 1.0]
    seen = set()
    for i in range(3000):
        vals = list(rng.normal(0, 0.3, len(names)))
        vals[0] = abs(vals[0]) + 1.0
        for _ in range(rng.integers(0, 3)):
            vals[rng.integers(len(names))] = specials[rng.integers(len(specials))]
        s = ImuSample(*vals)
        got = s.refusal()
        assert got == _refusal_loop(s), vals
        seen.add(got)
    # every kind of answer came up
    assert None in seen and "not finite" in seen and any(w and w.endswith("physical bound") for w in seen)


def test_evolved_status_equals_dataclasses_replace() -> None:
    st = FaultStatus(1.0, FaultKind.HARD_OVER, 2.0, 0.9, np.arange(5.0), True, True, mode="model-free", diagnosing=False, reason="x")
    for changes in ({"t_s": 2.0}, {"mode": "nominal", "diagnosing": True, "reason": None}, {}):
        a, b = evolve_status(st, **changes), dataclasses.replace(st, **changes)
        assert type(a) is FaultStatus and a is not st
        for f in dataclasses.fields(FaultStatus):
            assert getattr(a, f.name) is getattr(b, f.name) or getattr(a, f.name) == getattr(b, f.name)
        assert repr(a) == repr(b)
    with pytest.raises(dataclasses.FrozenInstanceError):
        evolve_status(st, t_s=3.0).t_s = 4.0
    with pytest.raises(TypeError, match="no field"):
        evolve_status(st, time=1.0)


def test_compiled_median_of_abs_is_numpys() -> None:
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 8, 249, 250):
        for _ in range(20):
            d = rng.standard_normal(n) * 10.0 ** rng.uniform(-9, 3)
            d[rng.random(n) < 0.2] = 0.0  # ties
            assert _median_abs(d) == float(np.median(np.abs(d)))
    d = rng.standard_normal(9)
    d[4] = math.nan
    assert math.isnan(_median_abs(d)) and math.isnan(float(np.median(np.abs(d))))


def test_history_item_reads_as_its_range() -> None:
    h = History(8, fill=-1.0)
    for k in range(20):
        h.push(float(k))
    assert h[-3] == -1.0
    for k in range(12, 20):
        assert h[k] == float(h.range(k, k + 1)[0]) == float(k)
    for bad in (11, 20):
        with pytest.raises(IndexError):
            h[bad]


def test_model_free_scale_is_the_median_of_its_window() -> None:
    """The compiled window and median of the model-free engine against the NumPy reading of
    the same histories, sample by sample, across a gap that restarts the window."""
    from aftc_companion.core.diagnosis.config import DiagnoserConfig
    from aftc_companion.core.diagnosis.model_free import _STANDARD_MAD, ModelFreeDiagnosis

    eng = ModelFreeDiagnosis(DiagnoserConfig())
    rng = np.random.default_rng(9)
    t = 0.0
    checked = 0
    for k in range(700):
        t += 0.004 + rng.uniform(0, 0.002) + (0.5 if k == 400 else 0.0)
        s = ImuSample(t, 0.05 + rng.normal(0, 1e-3), 0.01, 0.0, 0.0, rng.normal(0, 0.02), 0.0, math.nan, math.nan, math.nan, math.nan, math.nan)
        eng.update(s, decide=False)
        n = eng._window(eng.cfg.baseline_s)
        plain = math.inf if n < 8 else max(_STANDARD_MAD * float(np.median(np.abs(eng.d.view_last(n)))), eng.cfg.scale_floor_rad)
        assert eng.scale_rad() == plain
        checked += n >= 8
    assert eng.gaps == 1 and checked > 500


def test_feature_row_in_one_pass_is_the_two_parts() -> None:
    """compute_features_one's in-place row (finiteness checked inside the kernels) against its
    two parts computed apart, and its errors for a history with NaN, from arrays and lists."""
    from aftc_companion.core.feature_sets import FeatureSet, compute_features_one
    from aftc_companion.core.witness import WITNESS_FEATURE_NAMES, witness_features_one

    rng = np.random.default_rng(4)
    el = rng.standard_normal(200) * 1e-3
    y = np.cumsum(rng.standard_normal(HISTORY_SAMPLES)) * 1e-4
    nu = rng.standard_normal(HISTORY_SAMPLES) * 1e-3
    row = compute_features_one(FeatureSet.WITNESS, el, y, nu)
    wit = np.empty(len(WITNESS_FEATURE_NAMES))
    witness_features_one(y, nu, wit)
    assert np.array_equal(_bits(row[0]), _bits(np.concatenate([F.wavelet_packet_features_one(el), wit])))
    assert np.array_equal(_bits(compute_features_one(FeatureSet.WITNESS, el, list(y), list(nu))), _bits(row))
    y_bad, nu_bad = y.copy(), nu.copy()
    y_bad[500] = nu_bad[999] = math.nan
    for args in ((y_bad, nu), (y, nu_bad)):
        with pytest.raises(ValueError, match="NaN or inf"):
            compute_features_one(FeatureSet.WITNESS, el, *args)
        with pytest.raises(ValueError, match="NaN or inf"):
            compute_features_one(FeatureSet.WITNESS, el, *(list(a) for a in args))
    with pytest.raises(ValueError, match="overflowed"):
        compute_features_one(FeatureSet.WITNESS, np.full(200, 1e200), y, nu)


def test_model_free_repeat_count_is_the_stuck_window() -> None:
    """The counted repeats of the raw pitch against reading the newest samples back."""
    from aftc_companion.core.diagnosis.config import DiagnoserConfig
    from aftc_companion.core.diagnosis.model_free import ModelFreeDiagnosis

    eng = ModelFreeDiagnosis(DiagnoserConfig())
    n = eng.cfg.stuck_repeats + 1
    rng = np.random.default_rng(8)
    pitch, hits = 0.0, 0
    for k in range(600):
        if rng.random() > 0.4:  # else the same value again: runs of every length
            pitch = float(rng.choice([0.0, -0.0, 0.02, 0.02 + rng.normal(0, 1e-3)]))
        s = ImuSample(0.004 * (k + 1), pitch, 0.0, 0.0, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan, math.nan)
        eng.update(s, decide=False)
        if eng.k >= n:
            raw = eng.raw.view_last(n)
            same = bool(np.all(raw == raw[0]))
            assert (eng._raw_repeats >= n - 1) is same
            hits += same
    assert 20 < hits < 500


def test_a_deep_copy_keeps_the_histories_rows_of_the_copied_bank():
    """A forked diagnosis (copy.deepcopy, the Monte Carlo's shared prefix) must push into its own
    bank and read it back through its own histories, and leave the original alone."""
    import copy

    from aftc_companion.core.diagnosis.state import Signals

    sig = Signals(capacity=8)
    for k in range(5):
        sig.bank[:, k % 8] = sig.bank[:, k % 8 + 8] = float(k)
        sig.pushed()
    twin = copy.deepcopy(sig)
    assert twin.bank is not sig.bank and twin.el._buf.base is twin.bank and twin.raw._buf.base is twin.bank
    twin.bank[:, 5] = twin.bank[:, 13] = 99.0
    twin.pushed()
    assert twin.el.last(2).tolist() == [4.0, 99.0] and twin.raw.last(1).tolist() == [99.0]
    assert sig.el.count == 5 and sig.el.last(1).tolist() == [4.0]
