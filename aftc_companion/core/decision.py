"""Streaming fault decision from random-forest class probabilities.

(One idea, hence one module of about 750 lines, a fifth of them this docstring: the rule that
turns Eq. 22's vote shares into a confirmed state, in the paper's reading and its contrast,
sharing one interface, one input validation and one status type.)

Two interchangeable deciders (both satisfy :class:`Decider`) turn the
classifier's per-hop class-probability vector into a confirmed sensor state:

* :class:`SequentialDecider` -- the paper's *auto sequential RF*
  (Sec. 3.2.3, Eq. 22-24, Algorithm 1).
* :class:`SlidingWindowDecider` -- the paper's contrast method ("RF classifier
  combined with the sliding window method", Sec. 4.3, Tables 4-7).

Input at every decision step (one hop, ``t_s`` = 0.02 s in the paper): the
vector ``h`` of Eq. 22, ``h[k]`` = share of the ``n`` trees voting for class
``k``, indexed by :class:`~aftc_companion.core.fault_kind.FaultKind` (length
K + 1 = 5), and optionally ``n``. One step in, one :class:`DecisionStatus`
out. Time is an argument (``t_s``, seconds, strictly increasing); nothing in
this module reads a clock.

Auto sequential RF, as implemented
----------------------------------
Eq. 22 gives ``P_k = h[k]``. A class that got no vote would make
``ln(P_k / P_0)`` infinite, so the shares are smoothed first (Laplace /
additive smoothing, :func:`smooth_probabilities`)::

    P_k = (n * h[k] + alpha) / (n + alpha * (K + 1))          alpha = 1 vote

With the paper's 500 trees a unanimous vote gives ``ln(501) = 6.2`` per step,
above the Wald threshold ``ln(99) = 4.6``: a clear fault is still confirmed in
one hop, as in Tables 5-7 (0.02 s).

Eq. 23: ``LR_k(t) = LR_k(t - t_s) + ln(P_k / P_0)`` for each fault k = 1..K.
Wald's SPRT with ``A = ln((1 - P_FNR) / P_FPR)`` (upper) and
``B = ln(P_FNR / (1 - P_FPR))`` (lower): ``LR_k >= A`` -> fault k;
``LR_k <= B`` -> normal; otherwise the state is kept. (The text prints the
"between" case with the bounds swapped and lost the minus signs; the SPRT
reading is unambiguous.)

Eq. 24 (garbled in the text) -- our reading. The text says its purpose is to
remove the *detection delay* caused by negative accumulation below the lower
threshold and the *lasting delay* caused by positive accumulation above the
upper one. Its four cases, with ``X_t`` the current state and ``dLR`` the
increment of Eq. 23:

1. ``X_t = 0`` (normal), ``LR < 0``  -> ``LR = 0``;
2. ``X_t = 0``, ``LR >= 0``          -> ``LR`` (Eq. 23 as is);
3. ``X_t != 0`` (fault), ``dLR >= 0`` -> ``LR(t-1)`` (hold);
4. ``X_t != 0``, ``dLR < 0``          -> ``LR`` (Eq. 23 as is).

Rows 1-2 are implemented literally: in the normal state
``LR_k = max(0, LR_k + dLR_k)`` (a CUSUM-like reflection), so a long normal
stretch cannot bury the statistic and a fault is confirmed as soon as its own
evidence reaches ``A``. Rows 3-4 are implemented as a *cap at the upper
threshold*: on confirmation the statistic is set to ``A`` and afterwards
``LR_c = min(A, LR_c + dLR_c)``. While the statistic sits at the cap this is
exactly row 3 (a positive increment leaves it at its previous value); row 4
lets it fall as soon as the evidence falls. The literal row 3 ("always keep
the previous value on a positive increment") would, with noisy votes, keep
every negative step and drop every positive one, so the statistic would
ratchet down and end a fault that is still present; the cap removes that
ratchet and is identical to the literal rule in the clean case. The lasting
delay is bounded by the distance ``A - B = 9.2`` regardless of how long the
fault lasted (2-4 hops, mostly 3, when ~90 % of the trees vote normal
again; 2 with a unanimous vote).

Algorithm 1 -- our reading. Lines 7-19 (normal state): update all K
statistics, test each with the SPRT; none above ``A`` -> normal; exactly one
-> that fault; several -> the one with the largest ``LR`` (line 18). Lines
20-23 (fault state, garbled): only the confirmed class's statistic is updated
and tested; when it reaches ``B`` the state returns to normal. Every time the
state changes, the terminated tests restart (Algorithm 1's initialisation
``LR = 0``) and the newly confirmed fault's statistic starts at the cap ``A``.

Sequential second faults (:class:`DecisionMode`). In the paper's literal
variant (``mode="paper"``) a second fault cannot be confirmed while the first
is: with hard-over evidence after slow-varying, ``ln(P_sv / P_0)`` is
usually around zero or positive, so the slow-varying state is held. Because
the product must handle Table 8 (S1/S2: slow-varying then hard-over,
S5: hard-over then stuck, ...), the default ``mode="switching"`` also runs, in
a fault state c, one challenger test per other fault j with the normal-state
rule *relative to the current class*: ``S_j = max(0, S_j + ln(P_j / P_c))``.
The exits from state c are then

* fault j, if ``S_j >= A`` (largest ``S_j`` if several);
* normal, if ``LR_c <= B``.

Note that ``A - LR_c = max(0, (A - LR_c) + ln(P_0 / P_c))`` is itself the
same reflected statistic for "normal against c" (the cap makes it so), with
the stricter threshold ``A - B``. When both kinds of exit fire at the same
step, the largest accumulated evidence against c wins (``A - LR_c`` for
normal, ``S_j`` for fault j), the analogue of Algorithm 1 line 18.
Limitation: when the forest splits its votes evenly between two faults (e.g.
a 1.275 deg hard-over, Table 5: 62.6 % / 37.4 % slow-varying) the challenger
increments have a small mean and the state may eventually flip between those
two faults; the paper judges that confusion tolerable (Sec. 4.3), and
``mode="paper"`` never flips.

Outliers are transient: after an outlier is confirmed its evidence vanishes,
``ln(P_outlier / P_0)`` becomes strongly negative and the state returns to
normal by the rules above, with no special case.

Change-statistic confirmation (ours, ``SequentialConfig.change_threshold``)
--------------------------------------------------------------------------
Summing ``ln(P_k / P_0)`` over decisions whose windows overlap by 95 %
counts the same samples many times, so Wald's thresholds do not give the
error rates they promise, and a forest sharp enough to confirm a fault of
about one noise sigma per sample in two hops is also sharp enough to raise
false alarms. A change statistic with a known null distribution can do the
detection instead: ours passes the witness GLR z-score (the largest
``|sum(nu - base)| / (sigma sqrt(n))`` over onsets in the last 40 samples).
In the normal state, when it reaches ``change_threshold``, no SPRT has
crossed and the forest's majority is a fault (``P_0 < 1/2``), the fault with
the largest probability is confirmed, if it is one of ``change_kinds``. The
statistic detects, the forest isolates, and both must agree. ``update(...,
sprt=False)`` is a look between hops (the diagnoser takes one on the sample
where the statistic crosses): the change test runs, the SPRT statistics are
left alone, so Eq. 23-24 still see one update per hop.

Contrast method -- our reading
------------------------------
The paper only says "sliding window" and reports a constant 0.1 s delay for
every fault type and size (Tables 5-7), i.e. the delay is the window itself:
5 decisions of 0.02 s. Default rule (``SlidingRule.UNANIMOUS``): each hop's
RF decision is ``argmax h``; the state changes to class k when all decisions
in the last full window (``window_s / hop_s`` = 5 hops) are k and k differs
from the current state. A clean step change is therefore confirmed on its 5th
hop and an isolated one-hop glitch never is. ``SlidingRule.MEAN_ARGMAX`` is
the other common reading: the window decision is the argmax of the mean
probability over the last full window (a clean step is then confirmed on its
3rd hop). The window counts decisions, assuming one update per hop; time
stamps are only checked to increase.
"""

from __future__ import annotations

import enum
import math
import numbers
import operator
from collections import deque
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from aftc_companion.core.fault_kind import CLASSES, FAULT_KINDS, FaultKind

__all__ = [
    "N_CLASSES",
    "N_FAULTS",
    "Decider",
    "DecisionMode",
    "DecisionStatus",
    "SequentialConfig",
    "SequentialDecider",
    "SlidingRule",
    "SlidingWindowConfig",
    "SlidingWindowDecider",
    "smooth_probabilities",
    "validate_probabilities",
]

#: K + 1: number of classes in the probability vector (normal + K faults).
N_CLASSES: int = len(CLASSES)
#: K: number of fault classes, i.e. of sequential statistics LR_k.
N_FAULTS: int = len(FAULT_KINDS)

_DEFAULT_SUM_TOLERANCE = 1e-3


class DecisionMode(enum.StrEnum):
    """How :class:`SequentialDecider` behaves while a fault is confirmed."""

    #: Algorithm 1 as printed: only the confirmed class's statistic is updated;
    #: the state can only return to normal, never switch to another fault.
    PAPER = "paper"
    #: Also run challenger tests ln(P_j / P_current) so that a sequential second
    #: fault (Table 8) is confirmed without passing through normal.
    SWITCHING = "switching"


class SlidingRule(enum.StrEnum):
    """Window decision rule of :class:`SlidingWindowDecider`."""

    #: All per-hop RF decisions (argmax h) in the full window agree.
    UNANIMOUS = "unanimous"
    #: Argmax of the mean probability over the full window.
    MEAN_ARGMAX = "mean_argmax"


class SequentialConfig(BaseModel):
    """Parameters of the auto sequential RF decision (Sec. 3.2.3)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    p_fnr: float = Field(
        default=0.01,
        gt=0.0,
        lt=0.5,
        description=(
            "Wald false-negative rate P_FNR (dimensionless probability). "
            "Source: paper Sec. 4.3, P_FNR = 0.01."
        ),
    )
    p_fpr: float = Field(
        default=0.01,
        gt=0.0,
        lt=0.5,
        description=(
            "Wald false-positive rate P_FPR (dimensionless probability). "
            "Source: paper Sec. 4.3, P_FPR = 0.01."
        ),
    )
    smoothing_alpha: float = Field(
        default=1.0,
        gt=0.0,
        le=100.0,
        description=(
            "Additive (Laplace) smoothing, in votes added to every class before "
            "ln(P_k/P_0) is taken, so a class with zero votes gives a finite "
            "ratio: P_k = (n*h_k + alpha) / (n + alpha*(K+1)). Assumed: 1 vote "
            "(Laplace); with 500 trees a unanimous vote still gives "
            "ln(501) = 6.2 > ln(99), i.e. one-hop detection."
        ),
    )
    n_trees: int = Field(
        default=500,
        ge=1,
        description=(
            "Number of trees n (count) used to turn vote shares back into vote "
            "counts for the smoothing when update() is called without n_trees. "
            "Source: paper Table 2, 500 trees."
        ),
    )
    mode: DecisionMode = Field(
        default=DecisionMode.SWITCHING,
        description=(
            "'switching' (default, assumed): challenger tests let a sequential "
            "second fault be confirmed while in a fault state (Table 8). "
            "'paper': Algorithm 1 literally, a fault state only ends in normal."
        ),
    )
    sum_tolerance: float = Field(
        default=_DEFAULT_SUM_TOLERANCE,
        gt=0.0,
        le=0.1,
        description=(
            "Accepted |sum(h) - 1| (dimensionless) before the input is rejected; "
            "inputs within it are renormalised. Assumed: 1e-3 (float32 ONNX "
            "outputs)."
        ),
    )
    any_fault_test: bool = Field(
        default=False,
        description=(
            "Not in the paper. Also run, in the normal state, an SPRT of 'some fault' "
            "against normal, ln((1 - P_0) / P_0), with the same reset and threshold; when "
            "it crosses while no single class has, confirm the class with the largest "
            "statistic. Helps when the forest is sure something is wrong but splits its "
            "votes between two classes (a 1.3 deg bias against a 1.13 gain at 10 deg)."
        ),
    )

    change_threshold: float | None = Field(
        default=None,
        gt=0.0,
        description=(
            "Not in the paper. Threshold on a change statistic computed outside the forest "
            "and passed to update() (ours: the witness GLR z-score w_glr40, a mean shift of the "
            "gyro-witness innovation in units of its noise). In the normal state, when it is "
            "reached, no test has crossed yet and the forest's majority is a fault "
            "(P_0 < 1/2), the fault with the largest probability is confirmed: the statistic "
            "detects, the forest isolates. None: not used."
        ),
    )

    change_kinds: tuple[FaultKind, ...] = Field(
        default=FAULT_KINDS,
        description=(
            "Faults the change statistic may confirm: when the forest's most probable fault is "
            "not among them, the change test waits for the SPRT. Ours leaves out stuck: one "
            "sample of a sensor stuck at a value is a jump, the same as an outlier's first sample; "
            "only the repeats that follow tell them apart."
        ),
    )

    @property
    def upper_threshold(self) -> float:
        """Wald upper threshold A = ln((1 - P_FNR) / P_FPR); ln(99) by default."""
        return math.log((1.0 - self.p_fnr) / self.p_fpr)

    @property
    def lower_threshold(self) -> float:
        """Wald lower threshold B = ln(P_FNR / (1 - P_FPR)); -ln(99) by default."""
        return math.log(self.p_fnr / (1.0 - self.p_fpr))


class SlidingWindowConfig(BaseModel):
    """Parameters of the sliding-window contrast method (Tables 4-7)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_s: float = Field(
        default=0.1,
        gt=0.0,
        le=10.0,
        description=(
            "Decision window length in seconds. Source: paper Tables 5-7, the "
            "contrast method's delay is 0.1 s."
        ),
    )
    hop_s: float = Field(
        default=0.02,
        gt=0.0,
        le=1.0,
        description=(
            "Time between two decisions (feature hop t_s) in seconds. Source: "
            "paper Sec. 3.2, t_s = 0.02 s."
        ),
    )
    rule: SlidingRule = Field(
        default=SlidingRule.UNANIMOUS,
        description=(
            "Window decision rule. 'unanimous' (default, assumed: reproduces "
            "the paper's constant 0.1 s delay) or 'mean_argmax'."
        ),
    )
    sum_tolerance: float = Field(
        default=_DEFAULT_SUM_TOLERANCE,
        gt=0.0,
        le=0.1,
        description="Accepted |sum(h) - 1| (dimensionless); see SequentialConfig.",
    )

    @model_validator(mode="after")
    def _window_is_whole_hops(self) -> SlidingWindowConfig:
        ratio = self.window_s / self.hop_s
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                f"window_s ({self.window_s} s) must be a whole number (>= 1) of "
                f"hops hop_s ({self.hop_s} s)"
            )
        return self

    @property
    def window_hops(self) -> int:
        """Number of decisions in one window (5 for 0.1 s / 0.02 s)."""
        return int(round(self.window_s / self.hop_s))


@dataclass(frozen=True, eq=False)
class DecisionStatus:
    """Outcome of one decision step. Arrays are read-only copies.

    Attributes:
        t_s: time of the step in seconds (as given to ``update``).
        kind: confirmed sensor state after this step.
        changed: ``kind`` differs from the state before this step.
        llr: the K per-fault statistics as tested at this step, index
            ``k - 1`` for fault k (before the restart that follows a change
            of state). Normal state: ``LR_k`` of Eq. 23/24 (fault k against
            normal). Fault state c: entry ``c - 1`` is ``LR_c`` (c against
            normal); in switching mode the other entries are the challenger
            statistics ``S_j`` (j against c); in paper mode they are not
            updated and read 0. Empty for :class:`SlidingWindowDecider`.
        probabilities: the class probabilities the decision used: Laplace-
            smoothed ``P_k`` for the sequential decider, the window mean for
            the sliding-window decider. Length K + 1.
        candidates: fault kinds whose test statistic reached the upper
            threshold at this step, largest statistic first (sequential); the
            window's fault decision, if any (sliding window).
        confidence: in [0, 1], ``probabilities[kind]``: the smoothed
            probability (sequential) or window-mean probability (sliding
            window) of the confirmed class at this step.
    """

    t_s: float
    kind: FaultKind
    changed: bool
    llr: NDArray[np.float64]
    probabilities: NDArray[np.float64]
    candidates: tuple[FaultKind, ...]
    confidence: float


@runtime_checkable
class Decider(Protocol):
    """Common streaming interface of the two deciders."""

    @property
    def kind(self) -> FaultKind: ...

    def reset(self) -> None: ...

    def update(
        self,
        probabilities: ArrayLike,
        t_s: float,
        n_trees: int | None = None,
        change_statistic: float | None = None,
        sprt: bool = True,
    ) -> DecisionStatus: ...


def validate_probabilities(
    probabilities: ArrayLike, *, sum_tolerance: float = _DEFAULT_SUM_TOLERANCE
) -> NDArray[np.float64]:
    """Check an Eq. 22 probability vector and return it renormalised to sum 1.

    Raises:
        ValueError: not a 1-D vector of length K + 1 = 5, non-finite entries,
            negative entries, or ``|sum - 1| > sum_tolerance``.
    """
    try:
        arr = np.array(probabilities, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"class probabilities must be numeric: {exc}") from exc
    if arr.shape != (N_CLASSES,):
        raise ValueError(
            f"expected a vector of {N_CLASSES} class probabilities indexed by "
            f"FaultKind, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"class probabilities contain NaN or infinity: {arr.tolist()}")
    if np.any(arr < 0.0):
        raise ValueError(f"class probabilities must be non-negative: {arr.tolist()}")
    total = float(arr.sum())
    if abs(total - 1.0) > sum_tolerance:
        raise ValueError(
            f"class probabilities must sum to 1 (within {sum_tolerance:g}), "
            f"got sum {total:.6g}"
        )
    return arr / total


def smooth_probabilities(
    probabilities: NDArray[np.float64], n_trees: int, alpha: float
) -> NDArray[np.float64]:
    """Laplace smoothing of Eq. 22 vote shares: (n*h + alpha) / (n + alpha*(K+1)).

    ``probabilities`` must already be validated (see
    :func:`validate_probabilities`). The result is strictly positive and sums
    to 1, so every ``ln(P_k / P_0)`` of Eq. 23 is finite.
    """
    n = float(n_trees)
    return (probabilities * n + alpha) / (n + alpha * probabilities.shape[-1])


def _validate_time(t_s: float, last_t_s: float | None) -> float:
    try:
        t = float(t_s)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"t_s must be a number of seconds, got {t_s!r}") from exc
    if not math.isfinite(t):
        raise ValueError(f"t_s must be finite, got {t}")
    if last_t_s is not None and t <= last_t_s:
        raise ValueError(
            f"t_s must increase strictly between updates: got {t} after {last_t_s}"
        )
    return t


def _validate_n_trees(n_trees: int | None, default: int) -> int:
    if n_trees is None:
        return default
    if isinstance(n_trees, bool):
        raise ValueError("n_trees must be a positive integer, got a bool")
    try:
        n = operator.index(n_trees)
    except TypeError as exc:
        raise ValueError(f"n_trees must be a positive integer, got {n_trees!r}") from exc
    if n < 1:
        raise ValueError(f"n_trees must be a positive integer, got {n}")
    return n


def _validate_statistic(value: float | None) -> float | None:
    """A change statistic as a float; None, NaN and inf mean no evidence."""
    if value is None:
        return None
    if type(value) is float:  # the common case, without the ABC check
        return value if math.isfinite(value) else None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"change_statistic must be a real number or None, got {value!r}")
    v = float(value)
    return v if math.isfinite(v) else None


def _validated(probabilities: ArrayLike, sum_tolerance: float) -> list[float]:
    """:func:`validate_probabilities` with its checks on Python floats (five values: the
    NumPy calls cost more than the arithmetic); the same values, as a list, and the same
    errors."""
    if type(probabilities) is np.ndarray and probabilities.dtype == np.float64:
        arr = probabilities  # only read: no copy needed
    else:
        try:
            arr = np.array(probabilities, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"class probabilities must be numeric: {exc}") from exc
    if arr.shape != (N_CLASSES,):
        return validate_probabilities(arr, sum_tolerance=sum_tolerance)  # raises
    vals = arr.tolist()
    for v in vals:
        if not (v - v == 0.0 and v >= 0.0):  # not finite, or negative
            return validate_probabilities(arr, sum_tolerance=sum_tolerance)  # raises
    total = float(_ADD_REDUCE(arr))  # arr.sum() without its wrapper: NumPy's order of summation
    if abs(total - 1.0) > sum_tolerance:
        return validate_probabilities(arr, sum_tolerance=sum_tolerance)  # raises
    return [v / total for v in vals]


_ADD_REDUCE = np.add.reduce


def _frozen_list(values: list[float]) -> NDArray[np.float64]:
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out


def _frozen(arr: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.array(arr, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


class SequentialDecider:
    """Auto sequential RF decision (Sec. 3.2.3, Eq. 22-24, Algorithm 1).

    See the module docstring for the reading of the garbled Eq. 24 and
    Algorithm 1 lines 17-23.
    """

    def __init__(self, config: SequentialConfig | None = None) -> None:
        self.config: SequentialConfig = config if config is not None else SequentialConfig()
        self.reset()

    def reset(self) -> None:
        """Algorithm 1 initialisation: LR = 0, Y_fin = 0 (normal)."""
        self._kind: FaultKind = FaultKind.NORMAL
        # Index k - 1 holds the statistic of fault k (see DecisionStatus.llr); Python floats:
        # five-element arrays cost more in calls than in arithmetic
        self._llr: list[float] = [0.0] * N_FAULTS
        self._llr_any = 0.0
        self._last_t_s: float | None = None

    @property
    def kind(self) -> FaultKind:
        """Currently confirmed state."""
        return self._kind

    @property
    def llr(self) -> NDArray[np.float64]:
        """Copy of the internal statistics (after any restart)."""
        return np.array(self._llr, dtype=np.float64)

    def update(
        self,
        probabilities: ArrayLike,
        t_s: float,
        n_trees: int | None = None,
        change_statistic: float | None = None,
        sprt: bool = True,
    ) -> DecisionStatus:
        """Process one hop's class probabilities ``h`` (Eq. 22) at time ``t_s``.

        ``n_trees`` defaults to ``config.n_trees``. ``change_statistic`` is
        tested against ``config.change_threshold`` (ignored when either is
        None; a non-finite value counts as no evidence). ``sprt=False`` is a
        look between hops: only the change test runs, the SPRT statistics
        (Eq. 23-24, which assume one update per hop) are left as they are.
        Invalid input raises :class:`ValueError` and leaves the state unchanged.
        """
        cfg = self.config
        t = _validate_time(t_s, self._last_t_s)
        h = _validated(probabilities, cfg.sum_tolerance)
        n = _validate_n_trees(n_trees, cfg.n_trees)
        change = _validate_statistic(change_statistic)
        # Eq. 22, smoothed: smooth_probabilities' arithmetic element by element on Python
        # floats (IEEE, as NumPy's); the logarithms stay NumPy's (its vector log need not
        # round as libm's does)
        nf = float(n)
        alpha = cfg.smoothing_alpha
        den = nf + alpha * N_CLASSES
        p = [(v * nf + alpha) / den for v in h]
        p_arr = np.array(p)
        log_p = np.log(p_arr).tolist()

        previous = self._kind
        llr_any = self._llr_any
        if not sprt:
            # an extra look between hops: the change test only, the SPRT statistics untouched
            kind, tested, candidates = previous, list(self._llr), ()
            fired = self._change_kind(p, change) if previous is FaultKind.NORMAL else None
            if fired is not None:
                kind, candidates = fired, (fired,)
        elif previous is FaultKind.NORMAL:
            kind, tested, candidates = self._step_normal(log_p)
            if cfg.any_fault_test:
                # ln((1 - P_0) / P_0) with the Eq. 24 normal-state reset
                llr_any = max(0.0, llr_any + float(np.log1p(-p[0]) - log_p[0]))
                if kind is FaultKind.NORMAL and llr_any >= cfg.upper_threshold:
                    order = sorted(FAULT_KINDS, key=lambda k: (-tested[int(k) - 1], int(k)))
                    kind, candidates = order[0], tuple(order)
            fired = self._change_kind(p, change) if kind is FaultKind.NORMAL else None
            if fired is not None:
                kind, candidates = fired, (fired,)
        else:
            kind, tested, candidates = self._step_fault(previous, log_p)

        # Commit (nothing above mutates self).
        self._last_t_s = t
        self._kind = kind
        self._llr_any = llr_any if kind is previous else 0.0
        if kind is previous:
            self._llr = list(tested)
        else:
            self._llr = self._restart(kind)
        p_arr.setflags(write=False)  # a fresh array, held by the status alone
        return DecisionStatus(
            t_s=t,
            kind=kind,
            changed=kind is not previous,
            llr=_frozen_list(tested),
            probabilities=p_arr,
            candidates=candidates,
            confidence=float(p[int(kind)]),
        )

    # -- internals ---------------------------------------------------------

    def _change_kind(self, p: list[float], change: float | None) -> FaultKind | None:
        """The change test: the fault it confirms, or None. It fires when the statistic is at
        its threshold and the forest's majority is a fault, and confirms the forest's most
        probable fault if the test may confirm that one."""
        cfg = self.config
        if cfg.change_threshold is None or change is None or change < cfg.change_threshold or p[0] >= 0.5:
            return None
        top = min(FAULT_KINDS, key=lambda k: (-p[int(k)], int(k)))
        return top if top in cfg.change_kinds else None

    def _restart(self, kind: FaultKind) -> list[float]:
        """Statistics after a change of state.

        The terminated tests restart from 0 (Algorithm 1 initialisation); the
        newly confirmed fault's statistic starts at the cap A (Eq. 24 row 3,
        held at the upper threshold), so its lasting delay is bounded.
        """
        llr = [0.0] * N_FAULTS
        if kind.is_fault:
            llr[int(kind) - 1] = self.config.upper_threshold
        return llr

    def _step_normal(
        self, log_p: list[float]
    ) -> tuple[FaultKind, list[float], tuple[FaultKind, ...]]:
        upper = self.config.upper_threshold
        l0 = log_p[0]
        llr = []
        for prev, lk in zip(self._llr, log_p[1:]):
            # Eq. 23: LR_k(t) = LR_k(t - t_s) + ln(P_k/P_0), k = 1..K
            v = prev + (lk - l0)
            # Eq. 24 rows 1-2 (normal state): reset negative accumulation,
            # LR_k = max(0, LR_k), so a long normal stretch cannot delay detection.
            # (The SPRT "<= B -> normal" outcome is then never reached here: the
            # state is already normal.) As np.maximum(v, 0.0): NaN and -0.0 kept.
            llr.append(v if (v >= 0.0 or v != v) else 0.0)
        # SPRT upper test for every fault (Algorithm 1 lines 8-11).
        above = [k for k in FAULT_KINDS if llr[int(k) - 1] >= upper]
        candidates = tuple(sorted(above, key=lambda k: -llr[int(k) - 1]))
        if not candidates:  # Algorithm 1 lines 12-13: Y_fin = 0
            return FaultKind.NORMAL, llr, ()
        # Lines 15-16 (exactly one) and 17-18 (several: largest LR). sorted()
        # is stable, so an exact tie goes to the lower label.
        return candidates[0], llr, candidates

    def _step_fault(
        self, current: FaultKind, log_p: list[float]
    ) -> tuple[FaultKind, list[float], tuple[FaultKind, ...]]:
        cfg = self.config
        upper, lower = cfg.upper_threshold, cfg.lower_threshold
        c = int(current)
        llr = list(self._llr)
        # Eq. 23 for the confirmed class, then Eq. 24 rows 3-4 read as a cap:
        # a positive increment cannot lift LR_c above A (at the cap this is
        # "LR_t = LR_{t-1}"), a negative one is applied, so the statistic can
        # fall as soon as the evidence falls (removes the lasting delay).
        lr_c = min(upper, llr[c - 1] + (log_p[c] - log_p[0]))
        llr[c - 1] = lr_c

        # (statistic against the current class, kind) of every exit that fired.
        exits: list[tuple[float, FaultKind]] = []
        # SPRT lower test (Algorithm 1 lines 20-23): LR_c <= B ends the fault.
        # A - LR_c is the reflected evidence for normal against c.
        if lr_c <= lower:
            exits.append((upper - lr_c, FaultKind.NORMAL))

        candidates_stats: list[tuple[float, FaultKind]] = []
        if lr_c >= upper:
            candidates_stats.append((lr_c, current))

        if cfg.mode is DecisionMode.SWITCHING:
            for j in FAULT_KINDS:
                if j is current:
                    continue
                # Eq. 23 relative to the current class, with the Eq. 24
                # normal-state reset: S_j = max(0, S_j + ln(P_j / P_c)).
                s_j = max(0.0, llr[int(j) - 1] + (log_p[int(j)] - log_p[c]))
                llr[int(j) - 1] = s_j
                if s_j >= upper:  # SPRT upper test: j confirmed over c
                    exits.append((s_j, j))
                    candidates_stats.append((s_j, j))
        # (paper mode: the other statistics are not updated, Algorithm 1 l. 20-23)

        candidates = tuple(k for _, k in sorted(candidates_stats, key=lambda e: -e[0]))
        if not exits:
            return current, llr, candidates
        # Several exits: the largest accumulated evidence against the current
        # class wins (analogue of Algorithm 1 line 18); exact ties -> lower label.
        _, winner = min(exits, key=lambda e: (-e[0], int(e[1])))
        return winner, llr, candidates


class SlidingWindowDecider:
    """Sliding-window RF decision, the paper's contrast method (Tables 4-7).

    See the module docstring for the reading of the window rule.
    """

    def __init__(self, config: SlidingWindowConfig | None = None) -> None:
        self.config: SlidingWindowConfig = (
            config if config is not None else SlidingWindowConfig()
        )
        self.reset()

    def reset(self) -> None:
        """Empty window, state normal."""
        self._kind: FaultKind = FaultKind.NORMAL
        self._window: deque[NDArray[np.float64]] = deque(maxlen=self.config.window_hops)
        self._last_t_s: float | None = None

    @property
    def kind(self) -> FaultKind:
        """Currently confirmed state."""
        return self._kind

    def update(
        self,
        probabilities: ArrayLike,
        t_s: float,
        n_trees: int | None = None,
        change_statistic: float | None = None,
        sprt: bool = True,
    ) -> DecisionStatus:
        """Process one hop's class probabilities at time ``t_s``.

        ``n_trees`` is validated and otherwise unused; so are ``change_statistic``
        and ``sprt`` (the contrast method has no change test). Invalid input raises
        :class:`ValueError` and leaves the state unchanged.
        """
        cfg = self.config
        t = _validate_time(t_s, self._last_t_s)
        h = validate_probabilities(probabilities, sum_tolerance=cfg.sum_tolerance)
        _validate_n_trees(n_trees, 1)
        _validate_statistic(change_statistic)

        window = [*self._window, h][-cfg.window_hops :]
        stacked = np.stack(window)
        mean = stacked.mean(axis=0)
        decision: FaultKind | None = None
        if len(window) == cfg.window_hops:  # decide on full windows only
            if cfg.rule is SlidingRule.UNANIMOUS:
                labels = np.argmax(stacked, axis=1)
                if np.all(labels == labels[0]):
                    decision = FaultKind(int(labels[0]))
            else:
                decision = FaultKind(int(np.argmax(mean)))

        previous = self._kind
        kind = decision if decision is not None else previous

        self._window.append(h)
        self._last_t_s = t
        self._kind = kind
        return DecisionStatus(
            t_s=t,
            kind=kind,
            changed=kind is not previous,
            llr=_frozen(np.empty(0)),
            probabilities=_frozen(mean),
            candidates=(decision,) if decision is not None and decision.is_fault else (),
            confidence=float(mean[int(kind)]),
        )
