"""Configuration of the streaming diagnoser (the methods' names: :mod:`aftc_companion.core.method`)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from aftc_companion.core.decision import SequentialConfig, SlidingWindowConfig
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.feature_sets import HISTORY_SAMPLES, FeatureSet
from aftc_companion.core.method import METHODS, Method
from aftc_companion.core.tracker import TrackerConfig

__all__ = ["Method", "METHODS", "DiagnoserConfig", "ModelFreeConfig", "ReportMinimum"]

_DEG = 0.017453292519943295


class ModelFreeConfig(BaseModel):
    """The model-free, rate-independent diagnosis (:mod:`.model_free`); windows in seconds,
    thresholds in the innovation's own scale or in physical units. Values measured on the
    real logs of ``../shared/data/real-flight/`` say so; the rest are assumed."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cf_gain_rad_s: float = Field(0.5, ge=0, le=50, description="Witness crossover (rad/s), as the nominal path's.")
    cf_bias_gain: float = Field(0.05, ge=0, le=10, description="Witness gyro-bias learning gain (1/s^2), as the nominal path's.")
    gyro_integration: Literal["newest", "trapezoid"] = Field(
        "newest",
        description="newest: a gyro sample is the mean rate over the period ending at it (PX4's delta angles; measured: the witness then follows vehicle_attitude to 0.0001 deg per sample in hover, five times closer than the trapezoid); trapezoid: instantaneous samples.",
    )
    baseline_s: float = Field(1.0, gt=0, le=10, description="Window of the innovation step's robust scale (s); diagnosis starts when it is full.")
    step_z: float = Field(60.0, gt=0, le=1e4, description="A step of the innovation beyond this many robust scales is a candidate (measured: healthy hover reaches 28 at most).")
    scale_floor_rad: float = Field(5e-7, gt=0, le=1e-2, description="Least robust scale (rad): well above the float32 resolution of ATTITUDE (4e-9 rad at 2 deg), below the 8e-7 rad measured on the CubeOrange log.")
    motion_factor: float = Field(1.0, ge=0, le=10, description="Times |rate change| x period added to the threshold: the witness's own error over a long period while the rate changes.")
    step_hold: float = Field(0.25, gt=0, lt=1, description="The sample after a candidate: a step when the innovation moves by less than this share of it.")
    outlier_return: float = Field(0.5, gt=0, lt=1, description="The sample after a candidate: an outlier when the innovation comes back to within this share of the candidate.")
    stuck_repeats: int = Field(2, ge=1, le=100, description="Exact repeats of the estimate in a row that make it stuck (an estimator's output never repeats: 0 repeats on the real logs).")
    recovery_agreement_rad: float = Field(0.025, gt=0, le=1, description="A stuck sensor is back when it varies again and agrees with the witness to this (rad).")
    anomaly_window_s: float = Field(0.05, gt=0, le=1, description="Window before a candidate in which the IMU is checked for leaving its recent range (s).")
    anomaly_rate_factor: float = Field(5.0, gt=1, le=1000, description="A pitch rate beyond this times its recent peak is the vehicle moving, not the sensor.")
    anomaly_rate_floor_rad_s: float = Field(0.5, ge=0, le=50, description="... and beyond this (rad/s); measured: hover peaks at 0.03, the RflyMAD motor failure reaches 1.9 within 0.4 s.")
    anomaly_accel_m_s2: float = Field(3.0, gt=0, le=100, description="A specific force this far from its recent median (m/s^2) is the vehicle, not the sensor.")
    manoeuvre_s: float = Field(0.6, ge=0, le=5, description="A pitch setpoint step (ATTITUDE_TARGET) this long before a candidate explains the IMU's leaving its range (s): PX4's attitude loop rises in about 0.25 s and settles within 0.6.")
    manoeuvre_step_rad: float = Field(0.5 * _DEG, gt=0, le=1, description="A change of the pitch setpoint from one sample to the next this large is a commanded step (rad); a position controller's setpoint moves less per sample.")
    manoeuvre_rate_gain: float = Field(1.5 * 6.5, gt=0, le=100, description="A commanded step of S rad explains a pitch rate up to this times S (1/s): PX4's MC_PITCH_P = 6.5 turns an error into a rate, with a margin of 1.5.")
    holdoff_s: float = Field(0.2, ge=0, le=10, description="No new decision this long after a confirmation (s).")
    unknown_holdoff_s: float = Field(1.0, ge=0, le=60, description="No new decision this long after an unknown (s): one report per episode.")
    refine_s: float = Field(0.3, ge=0, le=5, description="Identification refines the size this long after the onset (s), as ours at 1 kHz.")
    base_samples: int = Field(5, ge=1, le=100, description="Samples before the onset whose median is the innovation's level (it wanders slowly: the last values predict it best).")
    observable_span_rad: float = Field(1.0 * _DEG, gt=0, le=1, description="Once the pitch has moved this much since the onset (rad), bias and gain are told apart by regression, not by size ranges.")
    hole_step_periods: float = Field(4.0, gt=1, le=1000, description="A sample more than this many median periods after the one before it is no evidence of a step fault (counted in hole_steps): across a hole in the stream the witness integrates the newest gyro sample, the mean over its own period only, so its error there is the stream's, not the sensor's. Measured: RflyMAD doubles 10-12 % of its periods (one sample missing: no gap here); a held-back HIL hover has a 44 ms hole (11 periods) after which the attitude moved 0.024 deg more than the gyro, and that was read as a hard-over.")
    gap_s: float = Field(0.25, gt=0, le=10, description="A period longer than this (s) is a gap the witness does not bridge: it re-anchors and the baseline starts again.")


class ReportMinimum(BaseModel):
    """The least fault worth a report (ours and the model-free diagnosis). A confirmed change
    whose size lies confidently below its kind's minimum (the size plus ``z`` standard errors
    still below it) is an :class:`~.status.Observation`: logged and counted, neither reported
    nor compensated. A gain where the attitude is level is not observable (it makes no error
    there, and reads 1): such a step is read as the only thing it can be there, a bias. Stuck
    sensors and unknown anomalies are always reported. The defaults are physical, not tuned on
    any campaign: half the paper's smallest bias (1.275 deg) and gain (0.97: |K - 1| = 0.03);
    an outlier of four samples' noise (the attitude measurement's own is 0.26 deg a sample; the
    paper's outliers are 10-50 deg). Half a degree of pitch is within what PX4's attitude
    estimate itself holds in flight and flies as a trim."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    bias_deg: float = Field(0.6, ge=0, le=10, description="A hard-over (a bias) smaller than this (deg) is not reported: half the smallest the paper diagnoses (1.275). 0: every one is.")
    gain: float = Field(0.015, ge=0, le=0.5, description="A slow-varying fault whose |gain - 1| is smaller than this is not reported: half the paper's smallest (0.97). 0: every observable one is.")
    outlier_deg: float = Field(1.0, ge=0, le=90, description="An outlier smaller than this (deg), four samples' noise, is not reported. 0: every one is.")
    z: float = Field(2.0, ge=0, le=10, description="Standard errors of the size estimate added to it before it is held against the minimum.")

    def minimum(self, kind: FaultKind) -> float:
        """The minimum of ``kind`` in the units of :attr:`~.status.Observation.deviation` (0: none)."""
        return {FaultKind.HARD_OVER: self.bias_deg, FaultKind.SLOW_VARYING: self.gain, FaultKind.OUTLIER: self.outlier_deg}.get(kind, 0.0)

    def below(self, kind: FaultKind, deviation: float, se: float) -> bool:
        """True when a change of ``kind`` whose size is ``deviation`` (standard error ``se``)
        lies confidently below the kind's minimum."""
        return abs(deviation) + self.z * se < self.minimum(kind)


class ImuVoteConfig(BaseModel):
    """The IMU vote's settings (:mod:`aftc_companion.core.diagnosis.imu_vote`); sizes in SI units."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    block_s: float = Field(0.04, gt=0, le=1, description="Block of samples the baseline and the CUSUM read (s).")
    baseline_tau_s: float = Field(10.0, gt=0, le=600, description="Time constant of the residuals' learnt baseline and scales (s).")
    warmup_s: float = Field(2.0, gt=0, le=60, description="Samples that only learn the baseline, after the start (s).")
    update_z: float = Field(3.0, gt=0, le=100, description="A block beyond this many of its scale leaves the baseline as it was.")
    cusum_k: float = Field(2.0, gt=0, le=20, description="The CUSUM's allowance (block scales).")
    cusum_h: float = Field(16.0, gt=0, le=1000, description="The CUSUM's threshold (block scales).")
    identify_s: float = Field(0.2, gt=0, le=5, description="Samples after a mean shift's alarm before its shape is read (s).")
    lookback_s: float = Field(3.0, gt=0, le=3.5, description="How far before a mean shift's alarm its change point is looked for (s; the history holds 4096 samples).")
    gain_motion: float = Field(6.0, gt=0, le=1000, description="A gain is read only where the motion over the window spans this many of the residual's sample scales per unit of the gain's size.")
    outlier_z: float = Field(12.0, gt=0, le=1000, description="An outlier's sample: beyond this many sample scales.")
    outlier_back_z: float = Field(4.0, gt=0, le=1000, description="... and the next one back within this many.")
    stuck_repeats: int = Field(20, ge=2, le=10000, description="Equal values in a row that make a channel stuck (SCALED_IMU's 1 mrad/s steps repeat a healthy hovering gyro's value one sample in eight: 20 in a row, about once in 10^17).")
    noise_ratio: float = Field(2.0, gt=1, le=1000, description="Noise: the residual's short sample scale (standard deviation) above this many times the baseline's.")
    noise_hold_s: float = Field(0.3, gt=0, le=60, description="... for this long (s).")
    noise_tau_s: float = Field(0.25, gt=0, le=60, description="Time constant of the short sample variance (s).")
    one_imu_noise_ratio: float = Field(4.0, gt=1, le=1000, description="One IMU: noise when a channel's own second-difference spread rises this many times over its baseline (the motion is in it too).")
    one_imu_other_ratio: float = Field(2.0, gt=1, le=1000, description="One IMU: ... and unknown (the vehicle shakes) when the other sensor's (gyro against accelerometer) rose this many times too. Measured on the real logs: a sensor's noise x5 leaves the other's at 0.9-1.1; a motor failure lifts the accelerometer's 2.6-4.7 times with the gyro's 17.")
    recover_z: float = Field(0.5, gt=0, le=100, description="Recovery: a failed channel is back when its residual's blocks average within this many block scales of the baseline learnt before the fault ...")
    recover_block_z: float = Field(4.0, gt=0, le=100, description="... each block within this many, its sample scale below twice the baseline's and its value not repeating ...")
    recover_s: float = Field(3.0, gt=0, le=600, description="... for this long (s); then it is watched again on every IMU. Not for a gain (in steady flight a gain leaves no trace to judge by) nor with one IMU.")
    one_imu_noise_hold_s: float = Field(1.5, gt=0, le=60, description="One IMU: ... held this long (s): a motor failure shakes the gyro first and the accelerometer within about a second (the RflyMAD logs).")
    gyro_ridge: float = Field(0.25, gt=0, le=1e3, description="Ridge of the gyro's learnt scale mismatch ((rad/s)^2 of motion variance).")
    accel_ridge: float = Field(4.0, gt=0, le=1e4, description="Ridge of the accelerometer's learnt scale mismatch ((m/s^2)^2).")
    gyro_floor_rad_s: float = Field(2e-4, gt=0, le=1, description="Least sample scale of a gyro residual (rad/s).")
    accel_floor_m_s2: float = Field(2e-3, gt=0, le=10, description="Least sample scale of an accelerometer residual (m/s^2).")
    min_gyro_bias_rad_s: float = Field(math.radians(0.3), ge=0, le=1, description="Least gyro bias, stuck error or outlier reported (rad/s): 0.3 deg/s, which EKF2's bias estimate absorbs within a minute.")
    min_accel_bias_m_s2: float = Field(0.2, ge=0, le=100, description="Least accelerometer bias, stuck error or outlier reported (m/s^2): about 1.2 deg of tilt.")
    min_gain: float = Field(0.05, ge=0, le=10, description="Least |gain - 1| reported: real IMUs' scales differ by up to about 1 %.")
    min_gyro_drift_rad_s2: float = Field(math.radians(0.05), ge=0, le=1, description="Least gyro drift reported (rad/s per s).")
    min_accel_drift_m_s3: float = Field(0.03, ge=0, le=10, description="Least accelerometer drift reported (m/s^2 per s).")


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

    min_report: ReportMinimum = Field(default_factory=ReportMinimum, description="Ours and the model-free diagnosis: the least bias, gain and outlier reported and compensated.")

    model: Literal["auto", "nominal", "free"] = Field(
        "auto",
        description=(
            "nominal: the nominal-model residual of Eq. 15 and the forests, at the models' rate, with the applied control; "
            "free: the model-free witness diagnosis at any rate from min_rate_hz (ours only); "
            "auto: nominal when the stream carries the control at the models' rate, else free."
        ),
    )
    model_free: ModelFreeConfig = Field(default_factory=ModelFreeConfig, description="The model-free diagnosis.")
    imu_vote: ImuVoteConfig = Field(default_factory=ImuVoteConfig, description="The IMUs against each other (Diagnoser.update_imus): which IMU channel failed.")
    models_rate_hz: float = Field(1000.0, gt=0, le=10_000, description="Sample rate the nominal model and the shipped forests were built for (Hz): the shim's 1 kHz.")
    rate_tolerance: float = Field(0.02, gt=0, lt=0.5, description="A stream whose median period is within this share of 1/models_rate_hz counts as at the models' rate.")
    min_rate_hz: float = Field(50.0, gt=0, le=1000, description="Lowest stream rate diagnosed (Hz); below it the diagnoser says so and stands aside.")
    max_gyro_step_rad_s: float = Field(10.0, gt=0, le=1000, description="A gyro axis may differ from the last accepted sample's by this (rad/s) plus max_angular_accel_rad_s2 times the time since; beyond it the sample is no measurement and is refused (a forged or glitched 35 rad/s gyro once left a lasting 20 deg error through the witness).")
    max_angular_accel_rad_s2: float = Field(1000.0, gt=0, le=1e6, description="The fastest angular acceleration taken as real (rad/s^2). Measured: the RflyMAD motor failure, 3.8 rad/s in one 4 ms sample (950 rad/s^2).")
    warmup_s: float = Field(1.0, ge=0, le=60, description="No decision in the first this many seconds of samples (s): the tracker's observers and the witness settle on the live stream and the witness features' 1 s baseline fills (a daemon started or restarted in flight).")
    settle_s: float = Field(0.5, ge=0, le=60, description="With a flight phase given: diagnosis starts this long after the vehicle is armed and airborne (s).")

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

    def serves_rate(self, rate_hz: float) -> bool:
        """Whether a stream at ``rate_hz`` is diagnosed: at least ``min_rate_hz``, less 10 %
        for the jitter of its periods."""
        return rate_hz >= 0.9 * self.min_rate_hz

    @property
    def decision(self) -> Literal["sequential", "sliding"]:
        """sequential: auto sequential RF (Eq. 23-24); sliding: the contrast method."""
        return "sliding" if self.method is Method.CONTRAST else "sequential"
