"""``python -m sim.mock_robot``."""

import sys

from sim.mock_robot.cli import main

sys.exit(main())
