"""``python -m sitl_shim.mavlink``: the simulated vehicle over MAVLink (see :mod:`sitl_shim.mavlink.cli`)."""

import sys

from sitl_shim.mavlink.cli import main

sys.exit(main())
