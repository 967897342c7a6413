"""aftc-companion: sensor-fault-tolerant attitude companion for quadrotors.

The numerical core (control primitives, residual tracker, features, forests,
sequential decision, compensation) lives in this package and imports no
MAVLink, socket or asyncio code. Edges (CLI, daemon, MAVLink adapter) sit on
top of it.
"""

__version__ = "0.1.0"
