"""``python -m hil.controls``: see :mod:`hil.controls`."""

import sys

from hil.controls import main

sys.exit(main())
