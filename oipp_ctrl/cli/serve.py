"""``oipp serve``: a catcher as a process on a transport (ROS 2 or UDP).

Example::

    oipp serve --transport ros2 --protocol quadruped --predictor oipp-nae --controller mpc

With ``--adapt runs/cv/real.json --object frisbee`` the catcher corrects its estimates by what
the frisbee's earlier throws taught it, learning from every throw that lands (few-shot
adaptation, :mod:`oipp_est.adaptation`).
"""

from __future__ import annotations

import signal

from oipp_ctrl.cli.catcher_args import (
    add_adapt_flags,
    add_catcher_flags,
    add_transport_flags,
    build_catcher,
    transport_config,
)
from oipp_ctrl.cli.common import positive_float, rt_priority
from oipp_est.outputs import write_json


def register(subparsers) -> None:
    """Add the ``serve`` command."""
    p = subparsers.add_parser("serve", help="run a catcher on a transport (ROS 2 or UDP)",
                              description="Run a catcher: object samples and base states in, commands out.")
    add_catcher_flags(p)
    add_adapt_flags(p)
    add_transport_flags(p)
    p.add_argument("--sim-base", action="store_true", help="simulate the base instead of reading its state")
    p.add_argument("--frame-timeout", type=positive_float, default=None,
                   help="the watchdog: mid-throw, a frame not arrived this many seconds after it was due is "
                        "commanded as missed, e.g. 0.003 (default: no watchdog)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--idle-exit", type=float, default=None, help="stop after this many seconds without a message")
    p.add_argument("--stats", default=None, help="write the run's statistics (JSON) here on exit")
    p.add_argument("--cpu", type=int, default=None, help="pin the catcher to this CPU core (default: not pinned)")
    p.add_argument("--priority", type=rt_priority, default=None,
                   help="run under SCHED_FIFO at this real-time priority (1-99), as a robot's control "
                        "process does; needs the right to (default: the normal time-sharing priority)")
    p.set_defaults(func=run_serve)


def run_serve(args) -> int:
    """The ``serve`` command."""
    from oipp_ctrl.runtime.realtime import make_realtime, one_math_thread
    from oipp_ctrl.runtime.serve import serve
    from oipp_ctrl.runtime.transport import open_catcher

    catcher = build_catcher(args)
    with one_math_thread():  # a tick's matrices are too small for a second math thread (realtime.py)
        catcher.warm_up()
        make_realtime(args.priority, args.cpu)
        stopping = []
        signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
        with open_catcher(transport_config(args)) as endpoint:
            print(f"ready: {args.predictor} + {args.controller}, {args.protocol} protocol, {args.transport}",
                  flush=True)
            try:
                stats = serve(catcher, endpoint, measured_base=not args.sim_base, frame_timeout=args.frame_timeout,
                              duration=args.duration, idle_exit=args.idle_exit, stop=lambda: bool(stopping))
            except KeyboardInterrupt:
                stats = None
    if stats is not None and args.stats:
        write_json(args.stats, stats.to_dict(catcher))
    if args.adapt_memory and catcher.memory is not None:
        write_json(args.adapt_memory, catcher.memory.as_dict())
    return 0
