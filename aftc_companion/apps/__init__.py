"""What users run: the companion daemon, the demo and the ``aftc`` command line.

Apps import ``aftc_companion.io`` and ``aftc_companion.core``. The command line alone reaches the
research layer and the simulated vehicle, lazily, inside the command that needs them
(``docs/architecture.md``).
"""
