"""The simulated vehicle served over MAVLink like a PX4 vehicle (``aftc sitl``).

An edge of the simulator: it imports ``sitl_shim``, the core and ``aftc_companion.io`` (codec,
links, command-line values); nothing imports it but the command line and the tests.

Modules: :mod:`~sitl_shim.mavlink.config` (configuration, link roles, counters),
:mod:`~sitl_shim.mavlink.streams` (per-link streams in simulated and wall time),
:mod:`~sitl_shim.mavlink.failures` (MAV_CMD_INJECT_FAILURE and the fault history),
:mod:`~sitl_shim.mavlink.commands` (commands, parameters, TIMESYNC, PING),
:mod:`~sitl_shim.mavlink.vehicle` (:class:`MavlinkVehicle`, the step loop),
:mod:`~sitl_shim.mavlink.summary` (the summary JSON) and :mod:`~sitl_shim.mavlink.cli`
(``python -m sitl_shim.mavlink``). Import the public names from here. The command-line
names load at once and cheaply; the others, which need numpy, pymavlink and the simulator,
load on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from sitl_shim.mavlink.cli import add_sitl_arguments, main, run_sitl

if TYPE_CHECKING:
    from sitl_shim.mavlink.config import LinkRole, MavlinkVehicleConfig, SitlStats
    from sitl_shim.mavlink.failures import DEFAULT_FAULT_SIZES, DEFAULT_IMU_FAULT_SIZES, FAILURE_UNIT_ATTITUDE, ClearFaults, ImuOff, fault_from_failure
    from sitl_shim.mavlink.vehicle import MavlinkVehicle

__all__ = [
    "MavlinkVehicle",
    "MavlinkVehicleConfig",
    "LinkRole",
    "SitlStats",
    "add_sitl_arguments",
    "run_sitl",
    "main",
    "fault_from_failure",
    "DEFAULT_FAULT_SIZES",
    "DEFAULT_IMU_FAULT_SIZES",
    "FAILURE_UNIT_ATTITUDE",
    "ClearFaults",
    "ImuOff",
]

_LAZY = {
    "MavlinkVehicle": "vehicle",
    "MavlinkVehicleConfig": "config",
    "LinkRole": "config",
    "SitlStats": "config",
    "fault_from_failure": "failures",
    "DEFAULT_FAULT_SIZES": "failures",
    "DEFAULT_IMU_FAULT_SIZES": "failures",
    "FAILURE_UNIT_ATTITUDE": "failures",
    "ClearFaults": "failures",
    "ImuOff": "failures",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # once loaded, an ordinary attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
