"""The online catcher: one motion-capture sample in, one base command out, every tick.

``from oipp_ctrl.runtime import Catcher`` is the entry point (see ``docs/runtime.md``); the
transports are in :mod:`oipp_ctrl.runtime.transport`. Names are imported on first use, so
that the command line starts without loading the predictors.
"""

from __future__ import annotations

from oipp_est.lazy import lazy_exports

_NAMES = {
    "Catcher": "catcher", "CatcherConfig": "catcher", "Command": "catcher", "TickTiming": "catcher",
    "TransportConfig": "transport", "open_catcher": "transport", "open_source": "transport",
    "serve": "serve", "replay": "replay", "Faults": "replay",
    "make_realtime": "realtime", "realtime_scheduling": "realtime", "host_steal_seconds": "realtime",
    "stall_probes": "stalls", "StallRecord": "stalls",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _NAMES)
