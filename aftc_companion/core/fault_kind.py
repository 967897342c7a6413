"""Sensor-fault classes of the pitch-angle measurement.

The integer values are the paper's labels (Sec. 2.3 / Sec. 3.2: 0 normal,
1 hard-over, 2 stuck, 3 slow-varying, 4 outlier) and are the column index of
the random forest's class-probability vector (Eq. 22). The lowercase labels
("normal", "hard_over", "stuck", "slow_varying", "outlier") are a CLI/JSON
contract: do not rename them.
"""

from __future__ import annotations

import enum

__all__ = ["FAULT_KINDS", "FaultKind"]


class FaultKind(enum.IntEnum):
    """Pitch-sensor state; the value is the paper's class label."""

    NORMAL = 0
    HARD_OVER = 1
    STUCK = 2
    SLOW_VARYING = 3
    OUTLIER = 4

    @property
    def label(self) -> str:
        """Lowercase name used on the CLI and in JSON, e.g. ``"hard_over"``."""
        return self.name.lower()

    @property
    def is_fault(self) -> bool:
        """True for every class except :attr:`NORMAL`."""
        return self is not FaultKind.NORMAL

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


#: The K fault classes (everything but NORMAL), in label order.
FAULT_KINDS: tuple[FaultKind, ...] = tuple(k for k in FaultKind if k.is_fault)
