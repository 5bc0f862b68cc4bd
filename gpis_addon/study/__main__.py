"""``python -m gpis_addon.study``: the error study on a built-in scene."""

import sys

from ..measurement import one_blas_thread
from .command_line import main

one_blas_thread()
sys.exit(main())
