"""``python -m hvslab`` is the ``hvslab`` command."""

import sys

from hvslab.cli import main

sys.exit(main())
