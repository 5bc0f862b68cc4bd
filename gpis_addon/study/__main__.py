"""``python -m gpis_addon.study``: the error study on a built-in scene."""

import sys

from ..measurement import measuring_process
from .command_line import main

measuring_process()
sys.exit(main())
