"""``python -m haarvol.cli``: the same as the ``haarvol`` command."""

import sys

from haarvol.cli import main

sys.exit(main())
