"""Configuration of the streaming diagnoser (the methods' names: :mod:`aftc_companion.core.method`)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from aftc_companion.core.decision import SequentialConfig, SlidingWindowConfig
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.feature_sets import HISTORY_SAMPLES, FeatureSet
from aftc_companion.core.method import METHODS, Method
from aftc_companion.core.tracker import TrackerConfig

__all__ = ["Method", "METHODS", "DiagnoserConfig"]


class DiagnoserConfig(BaseModel):
    """Configuration of the streaming diagnoser; the defaults are our method."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Method = Field(Method.OURS, description="ours (witness features and identification), paper (Sec. 3 as printed) or contrast (the paper's features through the sliding-window decider of Tables 4-7).")
    hop_samples: int = Field(10, ge=1, le=200, description="Decision period in samples. Paper: 20 (0.02 s at 1 kHz); ours decides every 10 ms.")
    tracker: TrackerConfig = Field(default_factory=lambda: TrackerConfig(innovation_gate_rad=0.025), description="Residual tracker and witness; ours gates innovations beyond 0.025 rad (~6 sigma).")
    sequential: SequentialConfig = Field(
        default_factory=lambda: SequentialConfig(any_fault_test=True, change_threshold=5.4, change_kinds=(FaultKind.HARD_OVER, FaultKind.SLOW_VARYING, FaultKind.OUTLIER)),
        description="Auto sequential RF decider; ours adds the any-fault test and the witness GLR change test (z >= 5.4).",
    )
    sliding: SlidingWindowConfig = Field(default_factory=SlidingWindowConfig, description="Sliding-window contrast decider.")
    refine_s: float = Field(0.3, ge=0, le=5, description="Witness method: identification keeps refining the size this long after the onset (s).")
    onset_search_samples: int = Field(40, ge=1, le=400, description="Witness method: how far back from the decision the onset is looked for (samples).")
    baseline_samples: int = Field(800, ge=50, le=HISTORY_SAMPLES - 100, description="Witness method: pre-onset samples that set the normal innovation level.")
    gain_low_range: tuple[float, float] = Field((0.89, 0.975), description="Witness method: gains below 1 that count as slow_varying (paper Sec. 4: 0.90-0.97, widened by the identification noise).")
    gain_high_range: tuple[float, float] = Field((1.035, 1.11), description="Witness method: gains above 1 that count as slow_varying (paper Sec. 4: 1.04-1.10, widened).")
    min_bias_deg: float = Field(1.2, ge=0, le=90, description="Witness method: smallest bias that counts as hard_over when the same step also reads as an in-range gain (paper: 1.275 deg).")
    identify_min_samples: int = Field(
        10,
        ge=1,
        le=200,
        description=(
            "Witness method: a bias or gain confirmed fewer samples than this after its onset is not yet applied; "
            "the firmware gets the gyro witness until the identification holds this many samples (a one-sample "
            "estimate errs by the 0.26 deg noise)."
        ),
    )
    withdraw_below_z: float = Field(
        4.0,
        ge=0,
        le=20,
        description=(
            "Witness method: when identification ends (refine_s after the onset), a bias or gain whose step over the "
            "whole refinement is below this many standard errors (sigma / sqrt(n)) is withdrawn: it was a noise "
            "excursion, not a fault. The smallest fault of interest (a 0.97 gain at 4 deg) is about 8. 0: never."
        ),
    )

    @classmethod
    def for_method(cls, method: Method | str) -> DiagnoserConfig:
        """The configuration of a method: ours is the default; paper and contrast take the
        paper's 20 ms hop, no innovation gate and the paper-mode SPRT (Algorithm 1 as printed)."""
        method = Method(method)
        if method is Method.OURS:
            return cls()
        return cls(method=method, hop_samples=20, tracker=TrackerConfig(), sequential=SequentialConfig(mode="paper"))

    @property
    def feature_set(self) -> FeatureSet:
        return self.method.feature_set

    @property
    def decision(self) -> Literal["sequential", "sliding"]:
        """sequential: auto sequential RF (Eq. 23-24); sliding: the contrast method."""
        return "sliding" if self.method is Method.CONTRAST else "sequential"
