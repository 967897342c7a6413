"""The daemon's settings: one frozen pydantic-settings model, from a TOML file, the environment
(``AFTC_*``) and the command line; command line over environment over file over defaults.

Kept light (no diagnoser, no forests) so that the command line builds its parser quickly.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from aftc_companion.core.method import Method
from aftc_companion.io.urls import parse_url

#: MAV_COMP_ID_ONBOARD_COMPUTER and MAV_COMP_ID_AUTOPILOT1 of common.xml, as numbers: the
#: settings (and so ``aftc --help``) load without the MAVLink dialect (a test holds them equal).
COMPANION_COMPONENT_ID = 191
AUTOPILOT_COMPONENT_ID = 1

__all__ = ["CompanionSettings", "SettingsError", "load_settings"]


class SettingsError(ValueError):
    """A setting is refused; the message is one line naming the field and its source."""


class CompanionSettings(BaseSettings):
    """Settings of the companion daemon (file < ``AFTC_*`` environment < command line < nothing else).

    Every field carries its unit (in the name or the description), bounds and a
    description; ``docs/daemon.md`` lists them.
    """

    model_config = SettingsConfigDict(env_prefix="AFTC_", frozen=True, extra="forbid", validate_default=True)

    #: Values read from the TOML file; :func:`load_settings` binds them to a subclass per load.
    file_values: ClassVar[Mapping[str, Any]] = MappingProxyType({})

    connection: str = Field("udpin://127.0.0.1:14540", description="MAVLink URL of the autopilot link: udpin://HOST:PORT, udpout://HOST:PORT or serial:///dev/ttyX:BAUD. Default: PX4's onboard (API) port.")
    system_id: int = Field(1, ge=1, le=255, description="MAVLink system id: the autopilot's, which the companion shares.")
    component_id: int = Field(COMPANION_COMPONENT_ID, ge=1, le=255, description="Component id the daemon speaks as (191, MAV_COMP_ID_ONBOARD_COMPUTER).")
    autopilot_component_id: int = Field(AUTOPILOT_COMPONENT_ID, ge=1, le=255, description="Component whose samples are accepted and to which commands go (1, MAV_COMP_ID_AUTOPILOT1).")
    method: Method = Field(Method.OURS, description="Diagnosis method: ours (witness features), paper (the paper's), or contrast (the paper's sliding-window contrast).")
    models_dir: Path | None = Field(None, description="Directory of the trained models (default: the shipped models/).")
    stream_rate_hz: float = Field(1000.0, gt=0, le=10_000, description="Rate requested for HIGHRES_IMU, ATTITUDE, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET (Hz); 1000 = every firmware step.")
    stream_retry_s: float = Field(1.0, ge=0.1, le=60, description="Stream requests are repeated this often (s of wall time) while a stream is silent.")
    named_value_rate_hz: float = Field(10.0, ge=0, le=1000, description="NAMED_VALUE_INT aftc_kind and NAMED_VALUE_FLOAT aftc_size, aftc_conf, aftc_meas, aftc_corr per second of sample time (Hz); 0 = off.")
    fault_repeat_s: float = Field(3.0, ge=0, le=600, description="The STATUSTEXT of the fault being compensated is said again at most this often (s of wall time, checked every heartbeat), as PX4 repeats its failover messages; MAVProxy suppresses a repeat within 2 s. 0 = never repeated.")
    heartbeat_rate_hz: float = Field(1.0, ge=0.2, le=10, description="HEARTBEAT rate (Hz of wall time); peers count a link lost after 4-5 missed ones.")
    flight_phase: Literal["wait", "ignore"] = Field("wait", description="wait: diagnose once the autopilot says armed (HEARTBEAT) and airborne (EXTENDED_SYS_STATE), plus a settling time; ignore: diagnose from the first sample (a bench or a lockstep comparison).")
    send_correction: bool = Field(True, description="Send the ODOMETRY correction for every sample. Turn off against a real PX4, which cannot take a pitch from a companion.")
    imu_vote: bool = Field(True, description="On a stream diagnosed model-free (a PX4's), ask for each IMU's SCALED_IMU, SCALED_IMU2, SCALED_IMU3 at the stream rate and tell which channel of which IMU failed (the IMU vote, with two or three IMUs; a stuck channel with one).")
    imu_failover: bool = Field(False, description="Opt-in, with imu_vote: an IMU the vote names as failed (a bias, gain, drift, stuck channel or noise; not an outlier) on a vehicle with two or more IMUs is disabled as a PX4 user would, PARAM_SET of its CAL_GYROn_PRIO or CAL_ACCn_PRIO to 0 (never the last IMU in use); PX4 stops it within a second and its voter fails over. Tested against the simulated vehicle, not yet a real PX4 (docs/px4.md).")
    correction_max_offset_deg: float = Field(15.0, gt=0, le=90, description="A corrected pitch farther than this from the sample's measured pitch (deg) is not sent as a correction: the answer says failed (quality -1) and the vehicle flies on its own measurement. The largest fault the diagnosis is built for is a 5 deg hard-over; a stuck sensor is off by the maneuver's amplitude.")
    on_fault_command: Literal["none", "land", "rtl", "hold"] = Field("none", description="Command sent once per confirmed fault: none, land (MAV_CMD_NAV_LAND), rtl (MAV_CMD_NAV_RETURN_TO_LAUNCH), hold (MAV_CMD_DO_SET_MODE PX4 AUTO.LOITER).")
    signing_key_file: Path | None = Field(None, description="MAVLink 2 signing with the autopilot: the 32-byte key (raw, or 64 hex digits) in this file. Frames out are signed; frames in must be (valid signature, timestamps newer per stream), unless accept_unsigned.")
    accept_unsigned: bool = Field(False, description="With signing: take unsigned frames too (never a frame whose signature fails); for a migration, not for flight.")
    state_file: Path | None = Field(None, description="Keep the compensation in force in this JSON file (written atomically every heartbeat and at each detection); a daemon restarted on the same flight (the vehicle's clock on within state_max_gap_s of the file's last sample) takes it back from its first sample. The systemd unit sets /var/lib/aftc/state.json.")
    state_max_gap_s: float = Field(30.0, gt=0, le=3600, description="A saved compensation is taken back only if the first sample comes at most this long (s of the vehicle's clock) after the file's last one.")
    tlog: Path | None = Field(None, description="Record both directions to this .tlog file (pymavlink's format).")
    log_format: Literal["text", "json"] = Field("text", description="Log lines on stderr as text or as one JSON object per line.")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Logging level.")
    duration_s: float | None = Field(None, gt=0, le=1e7, description="Run this long (s of wall time), then exit; default: until SIGINT/SIGTERM.")
    summary_json: Path | None = Field(None, description="At exit write {detections: [...], stats: {...}} to this file.")

    @field_validator("connection")
    @classmethod
    def _check_connection(cls, v: str) -> str:
        return parse_url(v).url  # ValueError names the URL

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # first wins: command line (init kwargs), environment, the TOML file, defaults
        return (init_settings, env_settings, _TomlSource(settings_cls, getattr(settings_cls, "file_values", {})))


class _TomlSource(PydanticBaseSettingsSource):
    """Values already read from the TOML file (see :func:`load_settings`)."""

    def __init__(self, settings_cls: type[BaseSettings], values: Mapping[str, Any]) -> None:
        super().__init__(settings_cls)
        self._values = dict(values)

    def get_field_value(self, field, field_name: str):  # pragma: no cover - __call__ does the work
        return self._values.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._values)


def _env_name(name: str) -> str:
    return f"AFTC_{name.upper()}"


def load_settings(config_path: str | Path | None = None, cli: Mapping[str, Any] | None = None, environ: Mapping[str, str] | None = None) -> CompanionSettings:
    """Settings from a TOML file, the ``AFTC_*`` environment and command-line values.

    ``cli`` holds only the options given on the command line. ``environ``
    (default ``os.environ``) is consulted for the source of a refused value.
    Raises :class:`SettingsError` with one line naming the field.
    """
    from aftc_companion.io.tomlfile import read_toml

    cli = dict(cli or {})
    environ = os.environ if environ is None else environ
    file_values: dict[str, Any] = {}
    if config_path is not None:
        path = Path(config_path)
        try:
            file_values = read_toml(path, f"config {path}")
        except ValueError as exc:
            raise SettingsError(str(exc)) from None
    # one subclass per load carries the file's values to the source hook; the class itself stays pure
    bound = type("CompanionSettings", (CompanionSettings,), {"file_values": MappingProxyType(file_values), "__module__": __name__})
    try:
        return bound(**cli)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = ".".join(str(p) for p in err["loc"]) or "settings"
        if name in cli:
            where = f"--{name.replace('_', '-')}"
        elif _env_name(name) in environ:
            where = _env_name(name)
        elif name in file_values:
            where = f"{config_path}: {name}"
        else:
            where = name
        got = err.get("input")
        got_s = "" if err["type"] in ("extra_forbidden", "missing") or isinstance(got, dict) else f" (got {got!r})"
        msg = err["msg"].replace("\n", " ")
        if err["type"] == "extra_forbidden":
            msg = "unknown setting"
        raise SettingsError(f"{name}: {msg}{got_s} [from {where}]") from None
