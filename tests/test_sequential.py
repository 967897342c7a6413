"""Tests of the auto sequential RF decision and the sliding-window contrast."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pydantic
import pytest

from aftc_companion.core.fault_kind import CLASSES, FAULT_KINDS, IMU_FAULT_KINDS, FaultKind
from aftc_companion.core.decision import (
    N_CLASSES,
    N_FAULTS,
    Decider,
    DecisionMode,
    DecisionStatus,
    SequentialConfig,
    SequentialDecider,
    SlidingRule,
    SlidingWindowConfig,
    SlidingWindowDecider,
    smooth_probabilities,
    validate_probabilities,
)

SEED = 20220613
HOP_S = 0.02
N_TREES = 500  # paper Table 2
DIRICHLET_CONCENTRATION = 50.0  # spread of the forest's vote shares hop to hop
NORMAL_SHARE = 0.9  # "normal-looking": ~90 % of the trees vote normal
CLEAR_FAULT_SHARE = 0.9
LONG_NORMAL_STEPS = 5000  # 100 s of normal flight
LONG_FAULT_STEPS = 2000  # 40 s of a lasting fault
MAX_DETECTION_STEPS = 2  # paper Tables 5-7: 0.02-0.04 s
# Hops back to normal after a clear end of evidence: A - B = 9.2 at ~3.5 per hop.
MAX_LASTING_STEPS = 4
WINDOW_HOPS = 5  # 0.1 s / 0.02 s
LN99 = math.log(99.0)

SUSTAINED_FAULTS = (FaultKind.HARD_OVER, FaultKind.STUCK, FaultKind.SLOW_VARYING)
MODES = tuple(DecisionMode)


# -- helpers ----------------------------------------------------------------


def mean_shares(kind: FaultKind, share: float) -> np.ndarray:
    """Mean vote shares with ``share`` on ``kind`` and the rest spread evenly."""
    mean = np.full(N_CLASSES, (1.0 - share) / (N_CLASSES - 1))
    mean[int(kind)] = share
    return mean


def forest_votes(rng: np.random.Generator, mean: np.ndarray) -> np.ndarray:
    """One hop of vote shares h (Eq. 22) of a 500-tree forest around ``mean``."""
    p = rng.dirichlet(DIRICHLET_CONCENTRATION * np.asarray(mean, dtype=float))
    return rng.multinomial(N_TREES, p) / N_TREES


def stream(rng: np.random.Generator, mean: np.ndarray, steps: int) -> list[np.ndarray]:
    return [forest_votes(rng, mean) for _ in range(steps)]


class Clock:
    """Hop time stamps; no real clock involved."""

    def __init__(self) -> None:
        self.i = 0

    def __call__(self) -> float:
        t = self.i * HOP_S
        self.i += 1
        return t


def run(decider: Decider, hs: list[np.ndarray], clock: Clock) -> list[DecisionStatus]:
    return [decider.update(h, clock(), n_trees=N_TREES) for h in hs]


def first_index(statuses: list[DecisionStatus], kind: FaultKind) -> int | None:
    for i, st in enumerate(statuses):
        if st.kind is kind:
            return i
    return None


def change_sequence(statuses: list[DecisionStatus]) -> list[FaultKind]:
    return [st.kind for st in statuses if st.changed]


def log_ratios(h: np.ndarray, k: int, ref: int = 0) -> float:
    p = smooth_probabilities(validate_probabilities(h), N_TREES, 1.0)
    return float(np.log(p[k] / p[ref]))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


# -- FaultKind ----------------------------------------------------------------


def test_fault_kind_values_and_labels() -> None:
    assert [int(k) for k in FaultKind] == [0, 1, 2, 3, 4, 5, 6, 7]
    assert [k.label for k in FaultKind] == [
        "normal",
        "hard_over",
        "stuck",
        "slow_varying",
        "outlier",
        "unknown",
        "noise",  # an IMU's own kinds, no forest's classes
        "drift",
    ]
    assert [int(k) for k in CLASSES] == [0, 1, 2, 3, 4]  # the forest's columns, the paper's labels
    for k in FaultKind:
        assert FaultKind.from_label(k.label) is k
    assert FaultKind.from_label(" Hard_Over ") is FaultKind.HARD_OVER
    assert FAULT_KINDS == (1, 2, 3, 4)
    assert IMU_FAULT_KINDS == (1, 2, 3, 4, 6, 7)
    assert not FaultKind.NORMAL.is_fault and not FaultKind.UNKNOWN.is_fault


@pytest.mark.parametrize("bad", ["hard-over", "", "bias", 1])
def test_fault_kind_from_label_rejects(bad: object) -> None:
    with pytest.raises(ValueError, match="label"):
        FaultKind.from_label(bad)  # type: ignore[arg-type]


# -- config -------------------------------------------------------------------


def test_thresholds_are_ln99_for_one_percent_rates() -> None:
    cfg = SequentialConfig()
    assert cfg.p_fnr == 0.01 and cfg.p_fpr == 0.01
    assert math.isclose(cfg.upper_threshold, LN99, rel_tol=1e-12)
    assert math.isclose(cfg.lower_threshold, -LN99, rel_tol=1e-12)


def test_thresholds_follow_the_rates() -> None:
    cfg = SequentialConfig(p_fnr=0.05, p_fpr=0.001)
    assert math.isclose(cfg.upper_threshold, math.log(0.95 / 0.001))
    assert math.isclose(cfg.lower_threshold, math.log(0.05 / 0.999))


def test_config_is_frozen_strict_and_bounded() -> None:
    cfg = SequentialConfig()
    with pytest.raises(pydantic.ValidationError):
        cfg.p_fnr = 0.2  # type: ignore[misc]
    with pytest.raises(pydantic.ValidationError):
        SequentialConfig(threshold=3.0)  # type: ignore[call-arg]
    for bad in ({"p_fnr": 0.0}, {"p_fpr": 0.5}, {"smoothing_alpha": 0.0}, {"n_trees": 0}):
        with pytest.raises(pydantic.ValidationError):
            SequentialConfig(**bad)
    assert SequentialConfig(mode="paper").mode is DecisionMode.PAPER
    # The derived thresholds are not serialised, so a dump round-trips.
    assert SequentialConfig.model_validate(cfg.model_dump()) == cfg


def test_smoothing_makes_every_ratio_finite_and_one_hop_detection_possible() -> None:
    one_hot = np.eye(N_CLASSES)[int(FaultKind.STUCK)]
    p = smooth_probabilities(validate_probabilities(one_hot), N_TREES, 1.0)
    assert np.all(p > 0) and math.isclose(p.sum(), 1.0)
    assert math.isclose(np.log(p[2] / p[0]), math.log(N_TREES + 1))
    assert math.log(N_TREES + 1) > LN99


# -- sequential: normal stream, detection delay --------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_normal_stream_never_confirms_a_fault(rng: np.random.Generator, mode: DecisionMode) -> None:
    decider = SequentialDecider(SequentialConfig(mode=mode))
    normal = stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), LONG_NORMAL_STEPS)
    statuses = run(decider, normal, Clock())
    assert all(st.kind is FaultKind.NORMAL for st in statuses)
    assert not any(st.changed or st.candidates for st in statuses)
    llr = np.stack([st.llr for st in statuses])
    assert np.all(llr >= 0.0)  # Eq. 24 rows 1-2
    assert llr.max() < decider.config.upper_threshold


def plain_sprt_llr(hs: list[np.ndarray], k: int) -> np.ndarray:
    """Eq. 23 without the Eq. 24 reset: the un-modified cumulative statistic."""
    return np.cumsum([log_ratios(h, k) for h in hs])


@pytest.mark.parametrize("fault", FAULT_KINDS)
def test_reset_rule_removes_detection_delay_after_long_normal(
    rng: np.random.Generator, fault: FaultKind
) -> None:
    normal = stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), LONG_NORMAL_STEPS)
    faulty = stream(rng, mean_shares(fault, CLEAR_FAULT_SHARE), 200)
    decider = SequentialDecider()
    clock = Clock()
    run(decider, normal, clock)
    statuses = run(decider, faulty, clock)
    detected = first_index(statuses, fault)
    assert detected is not None and detected < MAX_DETECTION_STEPS
    assert change_sequence(statuses)[0] is fault
    # Without the reset the statistic is buried far below zero by the normal
    # stretch and is still below the upper threshold after 200 fault hops.
    plain = plain_sprt_llr(normal + faulty, int(fault))
    assert plain[LONG_NORMAL_STEPS - 1] < -1000.0
    assert np.all(plain[LONG_NORMAL_STEPS:] < LN99)


# -- sequential: lasting faults, hold rule -------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("fault", SUSTAINED_FAULTS)
def test_sustained_fault_is_held_then_ends_quickly(
    rng: np.random.Generator, fault: FaultKind, mode: DecisionMode
) -> None:
    decider = SequentialDecider(SequentialConfig(mode=mode))
    clock = Clock()
    run(decider, stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 500), clock)
    faulty = stream(rng, mean_shares(fault, CLEAR_FAULT_SHARE), LONG_FAULT_STEPS)
    during = run(decider, faulty, clock)
    assert first_index(during, fault) < MAX_DETECTION_STEPS  # type: ignore[operator]
    assert all(st.kind is fault for st in during[MAX_DETECTION_STEPS:])
    # Hold rule: the statistic never grows above the upper threshold.
    upper = decider.config.upper_threshold
    assert max(st.llr[int(fault) - 1] for st in during[MAX_DETECTION_STEPS:]) <= upper
    after = run(decider, stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 100), clock)
    back = first_index(after, FaultKind.NORMAL)
    assert back is not None and back < MAX_LASTING_STEPS
    assert all(st.kind is FaultKind.NORMAL for st in after[back:])
    # Without the hold the statistic would have climbed ~ +3 per hop for
    # 2000 hops and need over a thousand normal hops to come back down.
    unheld = plain_sprt_llr(faulty, int(fault))[-1]
    normal_step = log_ratios(mean_shares(FaultKind.NORMAL, NORMAL_SHARE), int(fault))
    assert (unheld - decider.config.lower_threshold) / -normal_step > 1000


def test_noisy_fault_evidence_does_not_ratchet_the_statistic_down(rng: np.random.Generator) -> None:
    """The cap reading of Eq. 24 keeps a weakly supported fault confirmed.

    Evidence: slow-varying gets ~45 % of the votes, normal ~35 %, so
    ln(P_sv/P_0) is positive on average but often negative. The literal
    "hold on any positive increment" keeps only the negative steps and ends
    the fault although its evidence persists; the cap does not.
    """
    mean = np.array([0.35, 0.1, 0.05, 0.45, 0.05])
    decider = SequentialDecider()
    clock = Clock()
    hs = stream(rng, mean, LONG_FAULT_STEPS)
    statuses = run(decider, hs, clock)
    first = first_index(statuses, FaultKind.SLOW_VARYING)
    assert first is not None and first < 50  # mean increment ~0.27 per hop
    assert all(st.kind is FaultKind.SLOW_VARYING for st in statuses[first:])
    # Literal row 3 reference, started at the upper threshold like ours.
    lr = LN99
    ended = False
    for h in hs[first + 1 :]:
        inc = log_ratios(h, int(FaultKind.SLOW_VARYING))
        lr = lr if inc >= 0 else lr + inc
        ended = ended or lr <= -LN99
    assert ended


# -- sequential: Algorithm 1 multi-candidate rule -------------------------------


def test_several_candidates_confirm_the_largest_llr_not_the_largest_probability() -> None:
    decider = SequentialDecider()
    # Step 1: slow-varying gains a head start (LR_sv = ln(376/101) = 1.31).
    st = decider.update([0.2, 0.05, 0.0, 0.75, 0.0], 0.0, n_trees=N_TREES)
    assert st.kind is FaultKind.NORMAL and st.llr[2] > 1.0
    # Step 2: hard-over has the larger probability, but both cross ln(99)
    # and slow-varying has the larger accumulated statistic.
    st = decider.update([0.0, 0.55, 0.0, 0.45, 0.0], HOP_S, n_trees=N_TREES)
    assert set(st.candidates) == {FaultKind.HARD_OVER, FaultKind.SLOW_VARYING}
    assert st.candidates[0] is FaultKind.SLOW_VARYING
    assert st.llr[2] > st.llr[0] >= LN99
    assert st.kind is FaultKind.SLOW_VARYING and st.changed


@pytest.mark.parametrize(
    ("h", "expected"),
    [
        ([0.0, 0.6, 0.0, 0.4, 0.0], FaultKind.HARD_OVER),
        ([0.0, 0.4, 0.0, 0.6, 0.0], FaultKind.SLOW_VARYING),
        ([0.0, 0.0, 0.3, 0.0, 0.7], FaultKind.OUTLIER),
    ],
)
def test_two_candidates_in_one_step(h: list[float], expected: FaultKind) -> None:
    st = SequentialDecider().update(h, 0.0, n_trees=N_TREES)
    assert len(st.candidates) == 2
    assert st.kind is expected and st.candidates[0] is expected


def test_single_candidate_and_between_thresholds() -> None:
    decider = SequentialDecider()
    # ln(P_stuck/P_0) = ln(101/151) < 0 -> reset to 0; outlier
    # ln(251/151) = 0.51 is between the thresholds: still normal.
    st = decider.update([0.3, 0.0, 0.2, 0.0, 0.5], 0.0, n_trees=N_TREES)
    assert st.kind is FaultKind.NORMAL and st.candidates == ()
    assert st.llr[1] == 0.0
    assert 0.0 < st.llr[3] < LN99
    st = decider.update([0.0, 0.0, 1.0, 0.0, 0.0], HOP_S, n_trees=N_TREES)
    assert st.candidates == (FaultKind.STUCK,) and st.kind is FaultKind.STUCK


# -- sequential: outliers are transient ------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_outlier_burst_is_confirmed_then_returns_to_normal(
    rng: np.random.Generator, mode: DecisionMode
) -> None:
    burst_steps = 3
    decider = SequentialDecider(SequentialConfig(mode=mode))
    clock = Clock()
    run(decider, stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 500), clock)
    burst = run(decider, stream(rng, mean_shares(FaultKind.OUTLIER, 0.95), burst_steps), clock)
    assert any(st.kind is FaultKind.OUTLIER for st in burst)
    after = run(decider, stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 200), clock)
    back = first_index(after, FaultKind.NORMAL)
    assert back is not None and back < MAX_LASTING_STEPS
    assert all(st.kind is FaultKind.NORMAL for st in after[back:])
    assert change_sequence(burst + after) == [FaultKind.OUTLIER, FaultKind.NORMAL]


# -- sequential: second fault (Table 8) ------------------------------------------

SEQUENTIAL_PAIRS = [
    (FaultKind.SLOW_VARYING, FaultKind.HARD_OVER),  # S1, S2
    (FaultKind.HARD_OVER, FaultKind.STUCK),  # S5
    (FaultKind.SLOW_VARYING, FaultKind.STUCK),  # S6
]


def second_fault_mean(first: FaultKind, second: FaultKind) -> np.ndarray:
    """Second fault dominant, the first one still taking a share of the votes
    (the forest confuses them, Table 5), normal barely voted."""
    mean = np.full(N_CLASSES, 0.05 / 3)
    mean[int(second)] = 0.85
    mean[int(first)] = 0.10
    return mean


def sequential_scenario(
    rng: np.random.Generator, mode: DecisionMode, first: FaultKind, second: FaultKind
) -> list[DecisionStatus]:
    decider = SequentialDecider(SequentialConfig(mode=mode))
    clock = Clock()
    hs = (
        stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 75)  # 0 - 1.5 s
        + stream(rng, mean_shares(first, CLEAR_FAULT_SHARE), 25)  # 1.5 - 2 s
        + stream(rng, second_fault_mean(first, second), 50)  # 2 - 3 s
    )
    return run(decider, hs, clock)


@pytest.mark.parametrize(("first", "second"), SEQUENTIAL_PAIRS)
def test_switching_mode_confirms_both_faults_in_order(
    rng: np.random.Generator, first: FaultKind, second: FaultKind
) -> None:
    statuses = sequential_scenario(rng, DecisionMode.SWITCHING, first, second)
    assert change_sequence(statuses) == [first, second]
    assert statuses[75 + MAX_DETECTION_STEPS].kind is first
    switched = first_index(statuses[100:], second)
    assert switched is not None and switched <= 4  # ln(0.85/0.10) ~ 2.1 per hop
    assert statuses[-1].kind is second


@pytest.mark.parametrize(("first", "second"), SEQUENTIAL_PAIRS)
def test_paper_mode_keeps_the_first_fault(
    rng: np.random.Generator, first: FaultKind, second: FaultKind
) -> None:
    """Documented behaviour of Algorithm 1 as printed: once a fault is
    confirmed only its own statistic is tested, so a second fault whose
    evidence still favours the first fault over normal is not reported."""
    statuses = sequential_scenario(rng, DecisionMode.PAPER, first, second)
    assert change_sequence(statuses) == [first]
    assert statuses[-1].kind is first
    assert np.all(statuses[-1].llr[[int(k) - 1 for k in FAULT_KINDS if k is not first]] == 0.0)


def test_switching_mode_goes_to_normal_when_the_fault_ends(rng: np.random.Generator) -> None:
    decider = SequentialDecider()
    clock = Clock()
    run(decider, stream(rng, mean_shares(FaultKind.HARD_OVER, CLEAR_FAULT_SHARE), 50), clock)
    after = run(decider, stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 1000), clock)
    assert change_sequence(after) == [FaultKind.NORMAL]


# -- sequential: statuses and validation ---------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_status_invariants_on_random_streams(rng: np.random.Generator, mode: DecisionMode) -> None:
    decider = SequentialDecider(SequentialConfig(mode=mode))
    previous = FaultKind.NORMAL
    for i in range(3000):
        h = forest_votes(rng, rng.dirichlet(np.ones(N_CLASSES)))
        st = decider.update(h, i * HOP_S, n_trees=N_TREES)
        assert st.t_s == i * HOP_S
        assert st.changed == (st.kind is not previous)
        assert st.llr.shape == (N_FAULTS,) and np.all(np.isfinite(st.llr))
        assert math.isclose(st.probabilities.sum(), 1.0) and np.all(st.probabilities > 0)
        assert 0.0 <= st.confidence <= 1.0
        assert st.confidence == st.probabilities[int(st.kind)]
        assert all(c.is_fault for c in st.candidates)
        assert decider.kind is st.kind
        previous = st.kind


def test_status_is_immutable_and_owns_its_arrays() -> None:
    decider = SequentialDecider()
    st = decider.update([0.0, 1.0, 0.0, 0.0, 0.0], 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.kind = FaultKind.NORMAL  # type: ignore[misc]
    with pytest.raises(ValueError):
        st.llr[0] = 0.0
    before = st.llr.copy()
    decider.update([1.0, 0.0, 0.0, 0.0, 0.0], HOP_S)
    np.testing.assert_array_equal(st.llr, before)


def test_default_n_trees_is_used_when_not_given() -> None:
    h = [0.0, 1.0, 0.0, 0.0, 0.0]
    a = SequentialDecider().update(h, 0.0)
    b = SequentialDecider().update(h, 0.0, n_trees=N_TREES)
    np.testing.assert_array_equal(a.llr, b.llr)
    # A small forest cannot reach ln(99) in one hop: ln(11) < ln(99).
    c = SequentialDecider().update(h, 0.0, n_trees=10)
    assert c.kind is FaultKind.NORMAL and math.isclose(c.llr[0], math.log(11))


def test_reset_restores_initial_state() -> None:
    decider = SequentialDecider()
    decider.update([0.0, 1.0, 0.0, 0.0, 0.0], 1.0)
    assert decider.kind is FaultKind.HARD_OVER
    decider.reset()
    assert decider.kind is FaultKind.NORMAL
    np.testing.assert_array_equal(decider.llr, np.zeros(N_FAULTS))
    decider.update([1.0, 0.0, 0.0, 0.0, 0.0], 0.0)  # time may start again


BAD_PROBABILITIES = [
    pytest.param([0.9, 0.1, 0.0, 0.0], "vector of 5", id="too-short"),
    pytest.param([0.9, 0.1, 0.0, 0.0, 0.0, 0.0], "vector of 5", id="too-long"),
    pytest.param([[0.9, 0.1, 0.0, 0.0, 0.0]], "vector of 5", id="2-d"),
    pytest.param([0.9, float("nan"), 0.1, 0.0, 0.0], "NaN", id="nan"),
    pytest.param([0.9, float("inf"), 0.1, 0.0, 0.0], "NaN or infinity", id="inf"),
    pytest.param([1.1, -0.1, 0.0, 0.0, 0.0], "non-negative", id="negative"),
    pytest.param([0.5, 0.1, 0.0, 0.0, 0.0], "sum to 1", id="sum-low"),
    pytest.param([0.9, 0.9, 0.0, 0.0, 0.0], "sum to 1", id="sum-high"),
    pytest.param(["a", 0, 0, 0, 0], "numeric", id="text"),
]


def twin_deciders(
    factory: Callable[[], Decider], rng: np.random.Generator
) -> tuple[Decider, Decider, float]:
    """Two deciders driven into the same mid-fault state."""
    hs = stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 20) + stream(
        rng, mean_shares(FaultKind.SLOW_VARYING, 0.7), 3
    )
    a, b = factory(), factory()
    for i, h in enumerate(hs):
        a.update(h, i * HOP_S, n_trees=N_TREES)
        b.update(h, i * HOP_S, n_trees=N_TREES)
    return a, b, len(hs) * HOP_S


FACTORIES = [
    pytest.param(SequentialDecider, id="sequential"),
    pytest.param(lambda: SequentialDecider(SequentialConfig(mode="paper")), id="sequential-paper"),
    pytest.param(SlidingWindowDecider, id="sliding"),
]


def assert_same_future(a: Decider, b: Decider, t0: float, rng: np.random.Generator) -> None:
    for i, h in enumerate(stream(rng, mean_shares(FaultKind.HARD_OVER, 0.8), 10)):
        sa = a.update(h, t0 + i * HOP_S, n_trees=N_TREES)
        sb = b.update(h, t0 + i * HOP_S, n_trees=N_TREES)
        assert sa.kind is sb.kind and sa.changed == sb.changed
        np.testing.assert_array_equal(sa.llr, sb.llr)
        np.testing.assert_array_equal(sa.probabilities, sb.probabilities)


@pytest.mark.parametrize("factory", FACTORIES)
@pytest.mark.parametrize(("bad", "message"), BAD_PROBABILITIES)
def test_invalid_probabilities_raise_and_leave_state_unchanged(
    rng: np.random.Generator, factory: Callable[[], Decider], bad: object, message: str
) -> None:
    a, b, t = twin_deciders(factory, rng)
    kind_before = a.kind
    with pytest.raises(ValueError, match=message):
        a.update(bad, t)
    assert a.kind is kind_before
    assert_same_future(a, b, t, rng)


@pytest.mark.parametrize("factory", FACTORIES)
@pytest.mark.parametrize(
    ("t_offset", "n_trees", "message"),
    [
        pytest.param(-2 * HOP_S, None, "increase", id="time-backwards"),
        pytest.param(-HOP_S, None, "increase", id="time-repeated"),
        pytest.param(float("nan"), None, "finite", id="time-nan"),
        pytest.param(0.0, 0, "n_trees", id="zero-trees"),
        pytest.param(0.0, True, "n_trees", id="bool-trees"),
        pytest.param(0.0, 2.5, "n_trees", id="float-trees"),
    ],
)
def test_invalid_time_or_tree_count_raise_and_leave_state_unchanged(
    rng: np.random.Generator,
    factory: Callable[[], Decider],
    t_offset: float,
    n_trees: object,
    message: str,
) -> None:
    a, b, t = twin_deciders(factory, rng)
    good = mean_shares(FaultKind.HARD_OVER, 0.8)
    with pytest.raises(ValueError, match=message):
        a.update(good, t + t_offset, n_trees=n_trees)  # type: ignore[arg-type]
    assert_same_future(a, b, t, rng)


def test_probabilities_within_tolerance_are_renormalised() -> None:
    h = np.array([0.9, 0.1, 0.0, 0.0, 0.0], dtype=np.float32) * np.float32(1.0004)
    out = validate_probabilities(h)
    assert math.isclose(out.sum(), 1.0)
    with pytest.raises(ValueError, match="sum to 1"):
        validate_probabilities(h, sum_tolerance=1e-5)


# -- sliding window contrast ---------------------------------------------------


def test_sliding_window_config() -> None:
    cfg = SlidingWindowConfig()
    assert cfg.window_s == 0.1 and cfg.hop_s == 0.02 and cfg.window_hops == WINDOW_HOPS
    with pytest.raises(pydantic.ValidationError, match="whole number"):
        SlidingWindowConfig(window_s=0.05, hop_s=0.02)
    with pytest.raises(pydantic.ValidationError):
        SlidingWindowConfig(window_s=0.01, hop_s=0.02)
    with pytest.raises(pydantic.ValidationError):
        SlidingWindowConfig(extra=1)  # type: ignore[call-arg]


@pytest.mark.parametrize("fault", FAULT_KINDS)
def test_sliding_window_delay_is_the_window_for_a_clean_step(
    rng: np.random.Generator, fault: FaultKind
) -> None:
    decider = SlidingWindowDecider()
    clock = Clock()
    run(decider, stream(rng, mean_shares(FaultKind.NORMAL, 0.97), 100), clock)
    during = run(decider, stream(rng, mean_shares(fault, 0.97), 50), clock)
    # Confirmed on the 5th fault hop: 5 x 0.02 s = 0.1 s (Tables 5-7).
    assert first_index(during, fault) == WINDOW_HOPS - 1
    assert during[WINDOW_HOPS - 1].changed and during[WINDOW_HOPS - 1].candidates == (fault,)
    assert during[WINDOW_HOPS - 1].llr.size == 0
    after = run(decider, stream(rng, mean_shares(FaultKind.NORMAL, 0.97), 50), clock)
    assert first_index(after, FaultKind.NORMAL) == WINDOW_HOPS - 1


def test_sliding_window_ignores_isolated_glitches(rng: np.random.Generator) -> None:
    glitch_every = 4  # at most one glitch per window of 5
    for rule in SlidingRule:
        decider = SlidingWindowDecider(SlidingWindowConfig(rule=rule))
        clock = Clock()
        statuses = []
        for i in range(2000):
            if i % glitch_every == 0:
                h = np.eye(N_CLASSES)[int(FAULT_KINDS[(i // glitch_every) % N_FAULTS])]
            else:
                h = forest_votes(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE))
            statuses.append(decider.update(h, clock()))
        assert all(st.kind is FaultKind.NORMAL for st in statuses), rule


def test_sliding_window_waits_for_a_full_window() -> None:
    decider = SlidingWindowDecider()
    one_hot = np.eye(N_CLASSES)[int(FaultKind.STUCK)]
    kinds = [decider.update(one_hot, i * HOP_S).kind for i in range(WINDOW_HOPS)]
    assert kinds == [FaultKind.NORMAL] * (WINDOW_HOPS - 1) + [FaultKind.STUCK]


def test_sliding_window_mean_argmax_rule_confirms_at_majority(rng: np.random.Generator) -> None:
    decider = SlidingWindowDecider(SlidingWindowConfig(rule=SlidingRule.MEAN_ARGMAX))
    clock = Clock()
    run(decider, stream(rng, mean_shares(FaultKind.NORMAL, 0.97), 100), clock)
    during = run(decider, stream(rng, mean_shares(FaultKind.HARD_OVER, 0.97), 20), clock)
    assert first_index(during, FaultKind.HARD_OVER) == WINDOW_HOPS // 2
    st = during[-1]
    assert math.isclose(st.probabilities.sum(), 1.0) and st.confidence == st.probabilities[1]


def test_sliding_window_unanimity_holds_state_under_mixed_votes() -> None:
    decider = SlidingWindowDecider()
    hard = np.eye(N_CLASSES)[1]
    slow = np.eye(N_CLASSES)[3]
    for i in range(WINDOW_HOPS):
        decider.update(hard, i * HOP_S)
    assert decider.kind is FaultKind.HARD_OVER
    for i in range(WINDOW_HOPS, 100):
        st = decider.update(slow if i % 2 else hard, i * HOP_S)
        assert st.kind is FaultKind.HARD_OVER


# -- both deciders -------------------------------------------------------------


def test_deciders_are_interchangeable_and_sequential_is_faster(rng: np.random.Generator) -> None:
    hs = stream(rng, mean_shares(FaultKind.NORMAL, NORMAL_SHARE), 100) + stream(
        rng, mean_shares(FaultKind.HARD_OVER, CLEAR_FAULT_SHARE), 50
    )
    delays = {}
    for decider in (SequentialDecider(), SlidingWindowDecider()):
        assert isinstance(decider, Decider)
        statuses = run(decider, hs, Clock())
        assert change_sequence(statuses) == [FaultKind.HARD_OVER]
        detected = first_index(statuses, FaultKind.HARD_OVER)
        assert detected is not None
        delays[type(decider).__name__] = detected - 100
    assert delays["SequentialDecider"] < MAX_DETECTION_STEPS
    assert delays["SlidingWindowDecider"] == WINDOW_HOPS - 1


def test_any_fault_test_confirms_split_evidence_in_one_hop():
    """The forest is sure of a fault but splits between hard-over and slow-varying."""
    split = [0.007, 0.537, 0.04, 0.413, 0.003]
    plain = SequentialDecider(SequentialConfig(any_fault_test=False))
    assert plain.update(split, 0.02).kind is FaultKind.NORMAL
    both = SequentialDecider(SequentialConfig(any_fault_test=True))
    st = both.update(split, 0.02)
    assert st.changed and st.kind is FaultKind.HARD_OVER
    # and clean normal evidence never trips it
    quiet = SequentialDecider(SequentialConfig(any_fault_test=True))
    for i in range(2000):
        assert quiet.update([0.96, 0.01, 0.01, 0.01, 0.01], 0.02 * (i + 1)).kind is FaultKind.NORMAL


def test_change_statistic_detects_and_the_forest_isolates():
    """Ours: a change statistic at its threshold confirms the forest's top fault, and only
    when the forest's majority is a fault."""
    cfg = SequentialConfig(any_fault_test=True, change_threshold=5.4)
    leaning = [0.3, 0.15, 0.05, 0.45, 0.05]  # no SPRT crosses on this alone
    assert SequentialDecider(cfg).update(leaning, 0.01, change_statistic=5.3).kind is FaultKind.NORMAL
    st = SequentialDecider(cfg).update(leaning, 0.01, change_statistic=5.4)
    assert st.changed and st.kind is FaultKind.SLOW_VARYING and st.candidates == (FaultKind.SLOW_VARYING,)
    unsure = [0.55, 0.2, 0.05, 0.15, 0.05]
    assert SequentialDecider(cfg).update(unsure, 0.01, change_statistic=50.0).kind is FaultKind.NORMAL
    for no_evidence in (None, math.nan, math.inf):
        assert SequentialDecider(cfg).update(leaning, 0.01, change_statistic=no_evidence).kind is FaultKind.NORMAL
    off = SequentialDecider(SequentialConfig(any_fault_test=True))
    assert off.update(leaning, 0.01, change_statistic=50.0).kind is FaultKind.NORMAL


@pytest.mark.parametrize("bad", [True, "5", object()])
def test_change_statistic_must_be_a_number(bad):
    dec = SequentialDecider(SequentialConfig(change_threshold=5.0))
    with pytest.raises(ValueError, match="change_statistic"):
        dec.update([0.3, 0.15, 0.05, 0.45, 0.05], 0.01, change_statistic=bad)
    assert dec.kind is FaultKind.NORMAL
    assert dec.update([0.3, 0.15, 0.05, 0.45, 0.05], 0.01, change_statistic=6.0).kind is FaultKind.SLOW_VARYING


def test_a_look_between_hops_runs_the_change_test_only():
    cfg = SequentialConfig(any_fault_test=True, change_threshold=5.4, change_kinds=(FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.OUTLIER))
    dec = SequentialDecider(cfg)
    dec.update([0.6, 0.3, 0.02, 0.06, 0.02], 0.01)
    before = dec.llr
    st = dec.update([0.0, 0.0, 0.99, 0.0, 0.01], 0.011, change_statistic=2.0, sprt=False)
    assert st.kind is FaultKind.NORMAL  # a unanimous stuck vote would confirm through the SPRT
    np.testing.assert_array_equal(dec.llr, before)
    stuck_top = [0.0, 0.01, 0.506, 0.0, 0.484]  # the first sample of a 12 deg outlier
    assert dec.update(stuck_top, 0.012, change_statistic=48.0, sprt=False).kind is FaultKind.NORMAL
    st = dec.update([0.1, 0.5, 0.0, 0.3, 0.1], 0.013, change_statistic=6.0, sprt=False)
    assert st.changed and st.kind is FaultKind.HARD_OVER
