"""``python -m aftc_companion.apps.daemon``: the daemon (the same options as ``aftc run``)."""

import sys

from aftc_companion.apps.daemon.cli import main

sys.exit(main())
