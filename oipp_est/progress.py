"""Progress bars for the long phases: tqdm on stderr, quiet when stderr is not a terminal.

``OIPP_PROGRESS=1`` forces the bars on (e.g. in a CI log), ``OIPP_PROGRESS=0`` off; a caller's
``enabled=False`` always wins.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

from tqdm import tqdm

ENV = "OIPP_PROGRESS"
"""Environment variable: 1 forces the bars on, 0 off (default: on only on a terminal)."""


def _disable(enabled: bool) -> bool | None:
    """tqdm's ``disable``: True (off), False (on) or None (on only when writing to a terminal)."""
    if not enabled:
        return True
    choice = os.environ.get(ENV, "")
    if choice in ("0", "1"):
        return choice == "0"
    return None


def progress(iterable: Iterable | None = None, *, total: int | None = None, desc: str, unit: str = "it",
             enabled: bool = True, leave: bool = True) -> tqdm:
    """A tqdm bar over ``iterable`` (or one to ``update`` by hand, of ``total`` steps)."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=_disable(enabled), leave=leave)
