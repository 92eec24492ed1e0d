"""``python -m vscbf_service.cli``: the ``vscbf`` command."""

import sys

from vscbf_service.cli.app import main

sys.exit(main())
