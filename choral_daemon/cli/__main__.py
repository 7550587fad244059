"""``python -m choral_daemon.cli``: the ``choral`` command."""

import sys

from . import main

sys.exit(main())
