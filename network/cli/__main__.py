"""``python -m network.cli``: the ``ncs`` command."""

import sys

from network.cli import main

sys.exit(main())
