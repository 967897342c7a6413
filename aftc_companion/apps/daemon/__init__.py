"""The companion daemon ``aftc run``: diagnose pitch-sensor faults over MAVLink.

It wires the numerical core (:class:`~aftc_companion.core.diagnosis.Diagnoser`, reused as is)
to a MAVLink link (:mod:`aftc_companion.io.link`) through the codec
(:mod:`aftc_companion.io.mavlink_codec`). ``docs/daemon.md`` is the reference. The parts:

- :mod:`.settings` one frozen pydantic-settings model (TOML file < ``AFTC_*`` environment <
  command line);
- :mod:`.companion` the owner object, ``async with Companion(settings, link) as c:
  stats = await c.run(stop)``;
- :mod:`.reports` STATUSTEXT per detection (severity by fault kind), NAMED_VALUE series, the
  optional standard command on a confirmed fault;
- :mod:`.stats` the counters of the summary JSON; :mod:`.logs` text or JSON log lines;
  the ``.tlog`` writer is :mod:`aftc_companion.io.tlog`;
- :mod:`.cli` ``aftc run`` and ``python -m aftc_companion.apps.daemon``.

Importing this package loads the settings only (the command line builds its parser from
them; ``aftc --help`` needs neither numpy nor the MAVLink dialect); the names of
:mod:`.reports` load on first use, and :class:`~.companion.Companion`, and with it the
diagnoser and its forests, is imported from :mod:`.companion`.
"""

from aftc_companion.apps.daemon.cli import add_run_arguments, main, run_daemon
from aftc_companion.apps.daemon.settings import CompanionSettings, SettingsError, load_settings

_REPORTS = ("CORRECTION_QUALITY_FAILED", "ON_FAULT_COMMANDS", "STATUSTEXT_SEVERITY", "detection_text", "fault_command", "statustext_messages")


def __getattr__(name: str):
    if name in _REPORTS:
        from aftc_companion.apps.daemon import reports

        return getattr(reports, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "CORRECTION_QUALITY_FAILED",
    "ON_FAULT_COMMANDS",
    "STATUSTEXT_SEVERITY",
    "CompanionSettings",
    "SettingsError",
    "add_run_arguments",
    "detection_text",
    "fault_command",
    "load_settings",
    "main",
    "run_daemon",
    "statustext_messages",
]

