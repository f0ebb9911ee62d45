"""``python -m sitl_shim.harness.explorer``: the explorer as a planner process (``process.py``)."""

import sys

from sitl_shim.harness.explorer.process import main

sys.exit(main())
