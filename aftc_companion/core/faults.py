"""Pitch-sensor fault specifications (paper Sec. 2.3, Eq. 13-14, Table 8).

A :class:`FaultSpec` holds one fault in SI units: the bias, stuck value and
impulse in radians, the slow-varying gain as a plain factor. Degrees appear
only at the edges (:meth:`FaultSpec.from_display`, :meth:`FaultSpec.display_size`),
where the ``KIND:SIZE@T`` strings of the CLI are parsed.
"""

from __future__ import annotations

import math
import re

from pydantic import BaseModel, ConfigDict, Field, model_validator

from aftc_companion.core.fault_kind import FaultKind

__all__ = ["FaultSpec", "parse_fault", "finite", "SIZE_UNITS"]

#: Display unit of the size of each fault kind (the CLI and JSON contract).
SIZE_UNITS: dict[FaultKind, str] = {
    FaultKind.HARD_OVER: "deg",
    FaultKind.STUCK: "deg",
    FaultKind.SLOW_VARYING: "gain",
    FaultKind.OUTLIER: "deg",
}

_MAX_ANGLE_RAD = math.radians(180.0)


class FaultSpec(BaseModel):
    """One pitch-sensor fault from onset time ``t_s`` on (Eq. 14)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: FaultKind = Field(description="Fault class (hard_over, stuck, slow_varying, outlier).")
    t_s: float = Field(ge=0, le=1e6, description="Onset time t_f (s).")
    value: float | None = Field(
        description=(
            "Size in SI: hard_over bias Delta (rad), stuck value theta_s (rad, None = hold "
            "theta(t_f), Remark 3), slow_varying gain K_g (factor), outlier impulse delta_o (rad)."
        ),
    )

    @model_validator(mode="after")
    def _check_value(self) -> FaultSpec:
        if self.kind is FaultKind.NORMAL:
            raise ValueError("kind: 'normal' is not a fault")
        if self.value is None:
            if self.kind is not FaultKind.STUCK:
                raise ValueError(f"value: {self.kind.label} needs a size")
            return self
        if not math.isfinite(self.value):
            raise ValueError("value: must be finite")
        if self.kind is FaultKind.SLOW_VARYING:
            if not 0.0 < self.value <= 10.0:
                raise ValueError("value: slow_varying gain must be in (0, 10]")
        elif abs(self.value) > _MAX_ANGLE_RAD:
            raise ValueError("value: angle must be within +-180 deg")
        return self

    @classmethod
    def from_display(cls, kind: FaultKind | str, size: float | None, t_s: float) -> FaultSpec:
        """Build from display units: degrees for angles, a plain gain for slow_varying."""
        kind = kind if isinstance(kind, FaultKind) else FaultKind.from_label(kind)
        if size is None or kind is FaultKind.SLOW_VARYING:
            value = size
        else:
            value = math.radians(size)
        return cls(kind=kind, t_s=t_s, value=value)

    def display_size(self) -> float | None:
        """Size in display units (deg, or the gain); None for a stuck hold."""
        if self.value is None or self.kind is FaultKind.SLOW_VARYING:
            return self.value
        return math.degrees(self.value)

    def to_json(self) -> dict:
        """The ``{kind, size, t_s}`` record of the ``aftc simulate`` JSON."""
        return {"kind": self.kind.label, "size": self.display_size(), "t_s": self.t_s}


def finite(text: str, what: str) -> float:
    """``text`` as a finite float, or ValueError naming ``what``."""
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {text!r}")
    return v


_FAULT_RE = re.compile(r"^\s*([a-z_]+)\s*:\s*([^@\s]+)\s*@\s*([^\s]+)\s*$")


def parse_fault(text: str) -> FaultSpec:
    """Parse ``KIND:SIZE@T`` (SIZE in deg, or the gain; ``stuck:hold@T`` holds theta(t_f))."""
    m = _FAULT_RE.match(text)
    if not m:
        raise ValueError(f"expected KIND:SIZE@T (e.g. hard_over:2@1.5), got {text!r}")
    kind_s, size_s, t_text = m.groups()
    kind = FaultKind.from_label(kind_s)
    if kind is FaultKind.NORMAL:
        raise ValueError("'normal' is not a fault kind; use hard_over, stuck, slow_varying or outlier")
    if size_s.lower() == "hold":
        if kind is not FaultKind.STUCK:
            raise ValueError(f"'hold' is a size only for stuck, not {kind.label}")
        size: float | None = None
    else:
        size = finite(size_s, "SIZE")
    t_s = finite(t_text, "T")
    try:
        return FaultSpec.from_display(kind, size, t_s)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise ValueError(f"{text!r}: {_first_error(exc)}") from None


def _first_error(exc: ValueError) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        err = errors()[0]
        loc = ".".join(str(p) for p in err.get("loc", ())) or "value"
        msg = str(err.get("msg", exc)).removeprefix("Value error, ")
        return msg if msg.startswith(loc) else f"{loc}: {msg}"
    return str(exc)
