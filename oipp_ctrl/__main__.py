"""``python -m oipp_ctrl`` runs the ``oipp`` console script."""

from oipp_ctrl.cli import entry

entry()
