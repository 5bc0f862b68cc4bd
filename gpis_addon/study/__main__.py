"""``python -m gpis_addon.study``: the error study on a built-in scene."""

import sys

from .command_line import main

sys.exit(main())
