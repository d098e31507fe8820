"""``oipp loop``: the PID loop analysed with python-control (margins, step response, Bode plot)."""

from __future__ import annotations

from pathlib import Path

from oipp_ctrl.analysis import GAIN_MARGIN_NOTE, analyse, plot_loop
from oipp_ctrl.pid import PIDConfig
from oipp_ctrl.robot import RobotConfig


def register(subparsers) -> None:
    """Add the ``loop`` command: margins and step info of the PID, plus a PNG."""
    d = PIDConfig()
    p = subparsers.add_parser("loop", help="PID loop analysis (python-control): margins, step info, Bode plot")
    p.add_argument("--kp", type=float, nargs=2, default=d.kp, metavar=("X", "Y"),
                   help=f"proportional gain per axis, 1/s (default: {d.kp[0]:g} {d.kp[1]:g}, the paper's)")
    p.add_argument("--ki", type=float, nargs=2, default=d.ki, metavar=("X", "Y"),
                   help=f"integral gain per axis, 1/s^2 (default: {d.ki[0]:g} {d.ki[1]:g})")
    p.add_argument("--kd", type=float, nargs=2, default=d.kd, metavar=("X", "Y"),
                   help=f"derivative gain per axis, on the measurement (default: {d.kd[0]:g} {d.kd[1]:g})")
    p.add_argument("--latency", type=float, default=0.0,
                   help="actuation delay, s, rounded to whole 120 Hz ticks")
    p.add_argument("--plot", type=Path, default=None,
                   help="output PNG of axis x (Bode plot of L, step of T); axis y goes beside it as NAME_y.png "
                        "(default: none, the margins are printed only)")
    p.set_defaults(func=_run_loop)


def _run_loop(args) -> int:
    try:
        pid = PIDConfig(tuple(args.kp), tuple(args.ki), tuple(args.kd))
        robot = RobotConfig(latency=args.latency)
    except ValueError as exc:  # a negative gain or latency: a user error
        raise SystemExit(str(exc)) from exc
    for axis, name in enumerate("xy"):
        rep = analyse(pid, robot, axis)
        print(f"axis {name}: {rep.describe()}, rise {rep.step['RiseTime']:.3f} s, "
              f"settling {rep.step['SettlingTime']:.3f} s, overshoot {rep.step['Overshoot']:.1f} %")
        if args.plot is not None:
            out = args.plot if axis == 0 else args.plot.with_name(f"{args.plot.stem}_{name}{args.plot.suffix}")
            plot_loop(pid, robot, out, axis)
    print(GAIN_MARGIN_NOTE)
    return 0
