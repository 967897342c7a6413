"""What the diagnoser tells: its events and its status snapshot, all immutable.

Events, in the order they happen:

:class:`Detection`
    A confirmed change of the diagnosis: a fault (kind, size at the decision, onset), back to
    normal (a stuck sensor recovered), or the withdrawal of a fault that identification found
    to be noise (kind normal, ``withdrawn`` = the class that was confirmed).
:class:`Revision`
    Identification of a confirmed fault has ended (``refine_s`` after its onset, ours): the
    size refined from every sample since the onset, and the class re-read with that size (at a
    constant pitch a bias and a gain are the same step). It names the detection it revises; the
    detection itself is never changed.
:class:`Observation`
    A confirmed change too small to matter (below ``DiagnoserConfig.min_report``): logged and
    counted, neither reported nor compensated.

The ``detections`` record of a run (``aftc simulate`` JSON, the daemon's summary) is the list
of detections with their revisions applied: ``{t_s, kind, size_est, size_final,
kind_at_decision, onset_t_s, withdrawn, sensor, imu}`` (``sensor`` and ``imu`` as a fault's,
``core.faults``: the diagnosis names the attitude output's ``pitch``, imu null).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from aftc_companion.core.fault_kind import FaultKind

__all__ = ["Detection", "Revision", "Observation", "DiagnosisEvent", "FaultStatus", "DiagnoserOutput", "evolve_status", "status_at"]


@dataclass(frozen=True)
class Detection:
    """A confirmed diagnosis change.

    ``size_est`` is the size identified at the decision (the paper's Delta_est(t_d)),
    ``size_final`` the size once identification has finished (ours; equal to ``size_est`` at
    the decision and for the paper's method). ``kind`` is the class; ``kind_at_decision`` the
    class confirmed at ``t_s`` (they differ only in a revised record).
    """

    t_s: float
    kind: FaultKind
    size_est: float | None  # display units: deg (hard_over, stuck, outlier) or gain
    onset_t_s: float | None = None
    size_final: float | None = None
    kind_at_decision: FaultKind | None = None
    withdrawn: FaultKind | None = None  # kind NORMAL: the confirmed class identification found to be noise
    #: the sensor diagnosed, in the fault syntax's names (core.faults.SENSORS): the attitude output's
    #: ``pitch`` today; ``imu`` its IMU for an IMU channel, None for the attitude output
    sensor: str = "pitch"
    imu: int | None = None

    def __post_init__(self) -> None:
        if self.size_final is None:
            object.__setattr__(self, "size_final", self.size_est)
        if self.kind_at_decision is None:
            object.__setattr__(self, "kind_at_decision", self.kind)

    def to_json(self) -> dict:
        return {
            "t_s": self.t_s,
            "kind": self.kind.label,
            "size_est": self.size_est,
            "size_final": self.size_final,
            "kind_at_decision": self.kind_at_decision.label,
            "onset_t_s": self.onset_t_s,
            "withdrawn": None if self.withdrawn is None else self.withdrawn.label,
            "sensor": self.sensor,
            "imu": self.imu,
        }


@dataclass(frozen=True)
class Revision:
    """The end of identification of ``previous``: ``detection`` is its revised record.

    ``reason``: ``identified`` when identification ran its course; ``withdrawn`` when it found
    the step to be noise (a withdrawal :class:`Detection` follows); ``superseded`` when a new
    fault was confirmed before it ended. The record keeps the last refined size.
    """

    t_s: float
    previous: Detection
    detection: Detection
    reason: Literal["identified", "withdrawn", "superseded"] = "identified"

    @property
    def reclassified(self) -> bool:
        """True when identification read the step as the other class."""
        return self.detection.kind is not self.previous.kind


@dataclass(frozen=True)
class Observation:
    """A change the diagnosis confirmed but will not report: its ``deviation`` (a bias or an
    outlier in deg, a gain's gain - 1; ``deviation_se`` its standard error) is below the kind's
    reportable minimum
    (:class:`~aftc_companion.core.diagnosis.config.ReportMinimum`). Nothing is compensated;
    the daemon logs it at INFO and counts it (``unreported``)."""

    t_s: float
    kind: FaultKind
    size_est: float | None  # display units, as a Detection's
    onset_t_s: float | None
    deviation: float
    deviation_se: float
    sensor: str = "pitch"
    imu: int | None = None

    def to_json(self) -> dict:
        return {
            "t_s": self.t_s,
            "kind": self.kind.label,
            "size_est": self.size_est,
            "onset_t_s": self.onset_t_s,
            "deviation": self.deviation,
            "deviation_se": self.deviation_se,
            "sensor": self.sensor,
            "imu": self.imu,
        }


DiagnosisEvent = Detection | Revision | Observation


@dataclass(frozen=True)
class FaultStatus:
    """Snapshot of the diagnoser for reporting (STATUSTEXT, NAMED_VALUE_*).

    ``mode`` is how the stream is diagnosed (nominal, model-free, off); ``diagnosing`` whether
    decisions are taken now, and ``reason`` why not, or how (e.g. the flight phase, a rate the
    diagnosis does not serve, a numerical failure).
    """

    t_s: float
    kind: FaultKind  # the fault being compensated, NORMAL when none
    size_est: float | None
    confidence: float
    probabilities: np.ndarray | None
    gated: bool
    compensating: bool
    mode: str = "nominal"
    diagnosing: bool = True
    reason: str | None = None


def evolve_status(status: FaultStatus, **changes) -> FaultStatus:
    """``dataclasses.replace(status, **changes)`` at a tenth of its cost (one dict copy, no
    ``__init__``): the per-sample status, where mostly the time alone changes. FaultStatus has
    no ``__post_init__`` and no init-only fields, so the two give equal objects."""
    new = object.__new__(FaultStatus)
    d = new.__dict__
    d.update(status.__dict__)
    if not changes.keys() <= d.keys():
        raise TypeError(f"FaultStatus has no field {sorted(changes.keys() - d.keys())[0]!r}")
    d.update(changes)
    return new


def status_at(status: FaultStatus, t_s: float) -> FaultStatus:
    """``evolve_status(status, t_s=t_s)``, the per-sample case, without its field check."""
    new = object.__new__(FaultStatus)
    d = new.__dict__
    d.update(status.__dict__)
    d["t_s"] = t_s
    return new


@dataclass(frozen=True)
class DiagnoserOutput:
    """What one sample produced. ``theta_aftc_rad`` is None when the input was unusable."""

    theta_aftc_rad: float | None
    status: FaultStatus
    events: tuple[DiagnosisEvent, ...] = field(default=())

    @property
    def detections(self) -> tuple[Detection, ...]:
        """The detections among this sample's events."""
        return tuple(e for e in self.events if isinstance(e, Detection))

    @property
    def revisions(self) -> tuple[Revision, ...]:
        """The revisions among this sample's events."""
        return tuple(e for e in self.events if isinstance(e, Revision))
