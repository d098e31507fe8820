"""``python -m oipp_ctrl`` runs the ``oipp`` console script."""

import sys

from oipp_ctrl.cli import main

sys.exit(main())
