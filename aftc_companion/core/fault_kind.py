"""Sensor-fault classes of the pitch-angle measurement.

The integer values 0-4 are the paper's labels (Sec. 2.3 / Sec. 3.2: 0 normal,
1 hard-over, 2 stuck, 3 slow-varying, 4 outlier) and are the column index of
the random forest's class-probability vector (Eq. 22, :data:`CLASSES`). 5,
``unknown``, is ours: evidence of something wrong that fits none of the four
sensor faults (a motor failure, vibration, a noisier gyro); it is reported,
never compensated, and no forest has it as a class. 6, ``noise`` (the white noise's
standard deviation multiplied), and 7, ``drift`` (a bias growing at a constant rate), are the
two kinds an IMU has beyond the paper's four; no forest has them as classes either. The
lowercase labels ("normal", "hard_over", "stuck", "slow_varying", "outlier", "unknown",
"noise", "drift") are a CLI/JSON contract: do not rename them.
"""

from __future__ import annotations

import enum

__all__ = ["CLASSES", "FAULT_KINDS", "IMU_FAULT_KINDS", "FaultKind"]


class FaultKind(enum.IntEnum):
    """Pitch-sensor state; the value is the paper's class label."""

    NORMAL = 0
    HARD_OVER = 1
    STUCK = 2
    SLOW_VARYING = 3
    OUTLIER = 4
    UNKNOWN = 5
    NOISE = 6
    DRIFT = 7

    @property
    def label(self) -> str:
        """Lowercase name used on the CLI and in JSON, e.g. ``"hard_over"``."""
        return self.name.lower()

    @property
    def is_fault(self) -> bool:
        """True for the sensor faults (not :attr:`NORMAL`, not :attr:`UNKNOWN`)."""
        return self not in (FaultKind.NORMAL, FaultKind.UNKNOWN)

    @classmethod
    def from_label(cls, label: str) -> FaultKind:
        """Parse a label such as ``"slow_varying"``.

        Leading/trailing whitespace and letter case are ignored; anything else
        raises :class:`ValueError` naming the valid labels.
        """
        if not isinstance(label, str):
            raise ValueError(f"fault label must be a str, got {type(label).__name__}")
        key = label.strip().lower()
        for member in cls:
            if member.label == key:
                return member
        valid = ", ".join(repr(m.label) for m in cls)
        raise ValueError(f"unknown fault label {label!r}; expected one of {valid}")


#: The paper's K + 1 classes, the columns of a forest's probability vector (Eq. 22).
CLASSES: tuple[FaultKind, ...] = (FaultKind.NORMAL, FaultKind.HARD_OVER, FaultKind.STUCK, FaultKind.SLOW_VARYING, FaultKind.OUTLIER)
#: The K sensor-fault classes (the paper's, without normal), in label order.
FAULT_KINDS: tuple[FaultKind, ...] = tuple(k for k in CLASSES if k.is_fault)
#: The kinds an IMU channel can have: the paper's four and the IMU's own two.
IMU_FAULT_KINDS: tuple[FaultKind, ...] = FAULT_KINDS + (FaultKind.NOISE, FaultKind.DRIFT)
