"""Sensor fault specifications (paper Sec. 2.3, Eq. 13-14, Table 8), on every sensor and axis.

A :class:`FaultSpec` holds one fault of one sensor in SI units. The sensors are the attitude
output's three angles (``pitch``, the paper's sensor and the default; ``roll``, ``yaw``) and
each IMU's six channels (``gyro_x`` .. ``accel_z``, of IMU ``imu``: ``imu1.gyro_y``). The size
is a bias, stuck value or impulse in the sensor's unit (rad, rad/s, m/s^2), a plain factor for
the slow-varying gain and the noise gain, and a rate for the drift (rad/s per s, m/s^2 per s).
Display units appear only at the edges (:meth:`FaultSpec.from_display`,
:meth:`FaultSpec.display_size`, :attr:`FaultSpec.unit`), where the ``[SENSOR=]KIND:SIZE@T``
strings of the command line are parsed: degrees for angles, deg/s for the gyro, m/s^2 for
the accelerometer.
"""

from __future__ import annotations

import math
import re

from pydantic import BaseModel, ConfigDict, Field, model_validator

from aftc_companion.core.fault_kind import FAULT_KINDS, IMU_FAULT_KINDS, FaultKind

__all__ = [
    "FaultSpec",
    "parse_fault",
    "finite",
    "SIZE_UNITS",
    "ATTITUDE_SENSORS",
    "IMU_CHANNELS",
    "SENSORS",
    "MAX_IMUS",
    "sensor_label",
    "sensor_words",
    "parse_sensor",
    "priority_parameter",
]

#: Display unit of the size of each fault kind of the attitude output (the CLI and JSON contract).
SIZE_UNITS: dict[FaultKind, str] = {
    FaultKind.HARD_OVER: "deg",
    FaultKind.STUCK: "deg",
    FaultKind.SLOW_VARYING: "gain",
    FaultKind.OUTLIER: "deg",
}

#: The attitude output's angles, by the kernel's sensor code (0, 1, 2).
ATTITUDE_SENSORS: tuple[str, ...] = ("pitch", "roll", "yaw")
#: An IMU's channels, by the kernel's sensor code less 3 (3 .. 8).
IMU_CHANNELS: tuple[str, ...] = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
#: Every sensor name, in the kernel's order: its index is the sensor code of the fault table.
SENSORS: tuple[str, ...] = ATTITUDE_SENSORS + IMU_CHANNELS
#: Pixhawk-class boards carry up to three IMUs (PX4's sensors module: up to 4; we model 3).
MAX_IMUS = 3


def priority_parameter(imu: int, sensor: str) -> str:
    """PX4's priority parameter of IMU ``imu``'s gyro or accelerometer (``sensor`` "gyro",
    "accel", or one of its channels): ``gyro_y`` of IMU 1 -> ``CAL_GYRO1_PRIO``, ``accel`` of
    IMU 0 -> ``CAL_ACC0_PRIO`` (the calibration slot taken as the IMU's instance, as PX4 numbers
    them when every IMU was calibrated together: docs/px4.md)."""
    return f"CAL_{'GYRO' if sensor.startswith('gyro') else 'ACC'}{imu}_PRIO"

_MAX_ANGLE_RAD = math.radians(180.0)
_MAX_GYRO_RAD_S = math.radians(2000.0)  # an IMU's largest full scale
_MAX_ACCEL_M_S2 = 16 * 9.80665
_MAX_GAIN = 10.0
_MAX_NOISE_GAIN = 1000.0
_MAX_GYRO_DRIFT_RAD_S2 = math.radians(100.0)
_MAX_ACCEL_DRIFT_M_S3 = 10.0


def sensor_label(sensor: str, imu: int | None) -> str:
    """The sensor as the fault syntax names it: ``pitch``, ``gyro_y`` (IMU 0), ``imu1.gyro_y``."""
    return sensor if not imu else f"imu{imu}.{sensor}"


class FaultSpec(BaseModel):
    """One fault of one sensor from onset time ``t_s`` on (Eq. 14)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: FaultKind = Field(description="Fault class (hard_over, stuck, slow_varying, outlier; noise and drift on an IMU).")
    t_s: float = Field(ge=0, le=1e6, description="Onset time t_f (s).")
    value: float | None = Field(
        description=(
            "Size in SI: hard_over bias Delta, stuck value (None = hold the value at t_f, "
            "Remark 3), outlier impulse delta_o, in the sensor's unit (rad, rad/s, m/s^2); "
            "slow_varying gain K_g and noise gain (factors); drift rate (rad/s per s, m/s^2 per s)."
        ),
    )
    sensor: str = Field("pitch", description=f"The faulty sensor: one of {', '.join(SENSORS)}. Default: the attitude output's pitch, the paper's sensor.")
    imu: int | None = Field(None, description="The IMU of an IMU channel (0 to 2; None for the attitude output's angles, 0 when not given).")

    @model_validator(mode="before")
    @classmethod
    def _imu_zero_by_default(cls, data):
        """An IMU channel without an IMU index is IMU 0's."""
        if isinstance(data, dict) and data.get("imu") is None and data.get("sensor") in IMU_CHANNELS:
            return {**data, "imu": 0}
        return data

    @model_validator(mode="after")
    def _check_value(self) -> FaultSpec:
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor: unknown sensor {self.sensor!r}; expected one of {', '.join(SENSORS)}")
        on_imu = self.sensor in IMU_CHANNELS
        if on_imu:
            if not 0 <= self.imu < MAX_IMUS:
                raise ValueError(f"imu: an IMU index is 0 to {MAX_IMUS - 1}, got {self.imu}")
        elif self.imu is not None:
            raise ValueError(f"imu: {self.sensor} is an angle of the attitude output, not of an IMU")
        if self.kind is FaultKind.NORMAL or self.kind is FaultKind.UNKNOWN:
            raise ValueError(f"kind: {self.kind.label!r} is not a fault")
        allowed = IMU_FAULT_KINDS if on_imu else FAULT_KINDS
        if self.kind not in allowed:
            raise ValueError(f"kind: {self.kind.label} is a fault of an IMU channel, not of {self.sensor}")
        if self.value is None:
            if self.kind is not FaultKind.STUCK:
                raise ValueError(f"value: {self.kind.label} needs a size")
            return self
        if not math.isfinite(self.value):
            raise ValueError("value: must be finite")
        if self.kind is FaultKind.SLOW_VARYING:
            if not 0.0 < self.value <= _MAX_GAIN:
                raise ValueError(f"value: slow_varying gain must be in (0, {_MAX_GAIN:g}]")
        elif self.kind is FaultKind.NOISE:
            if not 0.0 <= self.value <= _MAX_NOISE_GAIN:
                raise ValueError(f"value: noise gain must be in [0, {_MAX_NOISE_GAIN:g}]")
        elif self.kind is FaultKind.DRIFT:
            bound = _MAX_GYRO_DRIFT_RAD_S2 if self.sensor.startswith("gyro") else _MAX_ACCEL_DRIFT_M_S3
            if abs(self.value) > bound:
                raise ValueError(f"value: drift must be within +-{_display(self.sensor, bound):g} {self.unit}")
        else:
            bound = _MAX_GYRO_RAD_S if self.sensor.startswith("gyro") else _MAX_ACCEL_M_S2 if on_imu else _MAX_ANGLE_RAD
            if abs(self.value) > bound:
                raise ValueError(f"value: must be within +-{_display(self.sensor, bound):g} {self.unit}")
        return self

    @property
    def sensor_label(self) -> str:
        """The sensor as the fault syntax names it (``pitch``, ``gyro_y``, ``imu1.gyro_y``)."""
        return sensor_label(self.sensor, self.imu)

    @property
    def on_imu(self) -> bool:
        """True for a fault of an IMU channel, False for one of the attitude output."""
        return self.sensor in IMU_CHANNELS

    @property
    def unit(self) -> str:
        """Display unit of the size: deg, deg/s, m/s^2, gain, or the drift's deg/s/s and m/s^2/s."""
        if self.kind in (FaultKind.SLOW_VARYING, FaultKind.NOISE):
            return "gain"
        base = "deg/s" if self.sensor.startswith("gyro") else "m/s^2" if self.on_imu else "deg"
        return base + "/s" if self.kind is FaultKind.DRIFT else base

    @classmethod
    def from_display(cls, kind: FaultKind | str, size: float | None, t_s: float, sensor: str = "pitch", imu: int | None = None) -> FaultSpec:
        """Build from display units: degrees for angles and the gyro, m/s^2 for the accelerometer, plain gains."""
        kind = kind if isinstance(kind, FaultKind) else FaultKind.from_label(kind)
        if size is None or kind in (FaultKind.SLOW_VARYING, FaultKind.NOISE) or sensor.startswith("accel"):
            value = size
        else:
            value = math.radians(size)
        return cls(kind=kind, t_s=t_s, value=value, sensor=sensor, imu=imu)

    @classmethod
    def from_json(cls, doc: dict) -> FaultSpec:
        """The fault of a :meth:`to_json` record (a record without ``sensor`` is a pitch fault, as before)."""
        return cls.from_display(doc["kind"], doc["size"], doc["t_s"], sensor=doc.get("sensor", "pitch"), imu=doc.get("imu"))

    def display_size(self) -> float | None:
        """Size in display units (see :attr:`unit`); None for a stuck hold."""
        if self.value is None or self.kind in (FaultKind.SLOW_VARYING, FaultKind.NOISE):
            return self.value
        return _display(self.sensor, self.value)

    def text(self) -> str:
        """The fault in the command line's syntax, ``[SENSOR=]KIND:SIZE@T`` (no prefix for pitch)."""
        size = "hold" if self.value is None else f"{self.display_size():g}"
        prefix = "" if self.sensor == "pitch" else f"{self.sensor_label}="
        return f"{prefix}{self.kind.label}:{size}@{self.t_s:g}"

    def to_json(self) -> dict:
        """The ``{kind, size, t_s, sensor, imu}`` record of the ``aftc simulate`` JSON."""
        return {"kind": self.kind.label, "size": self.display_size(), "t_s": self.t_s, "sensor": self.sensor, "imu": self.imu}


def _display(sensor: str, value: float) -> float:
    """An SI size in display units: degrees for angles and the gyro, as is for the accelerometer."""
    return value if sensor.startswith("accel") else math.degrees(value)


def finite(text: str, what: str) -> float:
    """``text`` as a finite float, or ValueError naming ``what``."""
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {text!r}")
    return v


_FAULT_RE = re.compile(r"^\s*(?:([A-Za-z0-9_.]+)\s*=\s*)?([A-Za-z_]+)\s*:\s*([^@\s]+)\s*@\s*([^\s]+)\s*$")
_SENSOR_RE = re.compile(r"^(?:imu(\d+)\.)?([a-z_]+)$")


def sensor_words(sensor: str, imu: int | None) -> str:
    """How a text names a detection's sensor: an angle of the attitude output by its name
    (``pitch``), an IMU channel with its IMU, ``imu1 gyro_y`` (``imu? gyro_y`` where the IMU vote
    could not tell which)."""
    if sensor not in IMU_CHANNELS:
        return sensor
    return f"imu{'?' if imu is None else imu} {sensor}"


def parse_sensor(text: str) -> tuple[str, int | None]:
    """``pitch``, ``gyro_y``, ``imu1.gyro_y`` as (sensor, imu): imu None for an angle, 0 when not given."""
    m = _SENSOR_RE.match(text.strip().lower())
    if not m or m.group(2) not in SENSORS:
        raise ValueError(f"unknown sensor {text!r}; expected one of {', '.join(SENSORS)}, an IMU channel optionally as imuN.CHANNEL")
    imu_s, sensor = m.groups()
    if imu_s is not None and sensor not in IMU_CHANNELS:
        raise ValueError(f"{text!r}: {sensor} is an angle of the attitude output, not of an IMU")
    if sensor not in IMU_CHANNELS:
        return sensor, None
    imu = 0 if imu_s is None else int(imu_s)
    if not 0 <= imu < MAX_IMUS:
        raise ValueError(f"{text!r}: an IMU index is 0 to {MAX_IMUS - 1}")
    return sensor, imu


def parse_fault(text: str) -> FaultSpec:
    """Parse ``[SENSOR=]KIND:SIZE@T`` (SIZE in deg, deg/s, m/s^2 or the gain; ``stuck:hold@T`` holds the value at T).

    SENSOR is ``pitch`` when not given (the attitude output's pitch, the paper's sensor).
    """
    m = _FAULT_RE.match(text)
    if not m:
        raise ValueError(f"expected [SENSOR=]KIND:SIZE@T (e.g. hard_over:2@1.5 or gyro_y=drift:0.5@3), got {text!r}")
    sensor_s, kind_s, size_s, t_text = m.groups()
    sensor, imu = parse_sensor(sensor_s) if sensor_s is not None else ("pitch", None)
    kind = FaultKind.from_label(kind_s)
    if kind is FaultKind.NORMAL or kind is FaultKind.UNKNOWN:
        raise ValueError(f"{kind.label!r} is not a fault kind; use hard_over, stuck, slow_varying or outlier (noise or drift on an IMU)")
    if size_s.lower() == "hold":
        if kind is not FaultKind.STUCK:
            raise ValueError(f"'hold' is a size only for stuck, not {kind.label}")
        size: float | None = None
    else:
        size = finite(size_s, "SIZE")
    t_s = finite(t_text, "T")
    try:
        return FaultSpec.from_display(kind, size, t_s, sensor=sensor, imu=imu)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise ValueError(f"{text!r}: {_first_error(exc)}") from None


def _first_error(exc: ValueError) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        err = errors()[0]
        loc = ".".join(str(p) for p in err.get("loc", ()))
        msg = str(err.get("msg", exc)).removeprefix("Value error, ")
        return msg if not loc or msg.startswith(loc) else f"{loc}: {msg}"
    return str(exc)
