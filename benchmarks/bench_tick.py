"""One 120 Hz catching tick: online EKF step + OIPP-NAE rollout to the plane + MPC solve.

For every tick of a few throws (simulated by the filter's own model with noise, missing
frames and an outlier, or ``--data DIR --format F``: the first throws of a dataset folder,
e.g. the real recordings), from the first tick with ``history`` samples to the last sample
above the plane, the benchmark times, each on its own and in the same run:

- EKF: the filterpy filter's predict + gated update (reference) and :class:`OnlineEKF.step`;
- OIPP-NAE prediction (history pass, rollout to the plane, crossing): the naive reference
  that steps ``nn.LSTM`` once per future step, the torch predictor as it ships
  (``LearnedPredictor.predict``) and the numpy fast path (``FastNAEPredictor.predict``);
- MPC: ``MPCController.command``, warm (set up once, warm-started), on the paper's robot or
  the quadruped one, driving a simulated base towards the prediction;
- the tick: the sum of the three parts in each configuration, against the DESIGN targets
  (median <= 2.5 ms, p99 <= 8.3 ms), with the naive configuration (filterpy EKF, per-step
  ``nn.LSTM`` rollout, the same warm MPC) on the first ``--naive-throws`` throws.

Plus the fixed-length OIPP-NAE rollout of 120 steps at batch 1 (target <= 2 ms).

The model is the shipped ``oipp-nae`` checkpoint (or ``--checkpoint PATH``). Without one,
an untrained model is timed, whose paths never descend: each tick then rolls out exactly the
true number of steps to the plane (what a trained model's stop at the plane does) and the MPC
is given the true impact point and time; ``--worst-case`` instead rolls out the full
``max_future`` steps every tick. The script says which it timed.

    PYTHONPATH=. taskset -c 0 python benchmarks/bench_tick.py [--throws 3] [--robot paper|quadruped]
        [--data ../shared/data/oipp-real --format oipp-csv] [--checkpoint PATH] [--json out.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace

import numpy as np
import torch

from benchmarks.bench_ekf_online import machine, make_throw
from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.robot import Robot, RobotConfig
from oipp_est.data.loaders import load
from oipp_est.ekf import EKFConfig, ObjectEKF, initial_prior
from oipp_est.ekf_online import OnlineEKF
from oipp_est.types import CheckpointError, Observation
from oipp_learn.fast_rollout import FastNAEPredictor
from oipp_learn.losses import plane_crossing
from oipp_learn.models import build_model
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import Normalizer, WindowConfig, history_from_states

TICK_MEDIAN_MS = 2.5
"""DESIGN target: median tick, ms."""
TICK_P99_MS = 8.3
"""DESIGN target: p99 tick (one 120 Hz period), ms."""
ROLLOUT_MS = 2.0
"""DESIGN target: OIPP-NAE rollout of 120 steps at batch 1, ms."""
ROBOTS = {"paper": RobotConfig(), "quadruped": RobotConfig(accel_limit=4.0, latency=0.03)}
"""Robot presets (as in benchmarks/bench_mpc.py)."""


@torch.inference_mode()
def naive_predict(learned: LearnedPredictor, obs: Observation, end: int, plane_height: float) -> np.ndarray:
    """Naive reference: the same prediction with one ``nn.LSTM`` call per future step; point (3,)."""
    model, window = learned.model, learned.window
    hist = torch.as_tensor(history_from_states(obs.states, end, window.history))[None]
    origin = obs.states[end, :3]
    plane = torch.tensor([plane_height - origin[2]], dtype=torch.float32)
    out, state = model.history_pass(hist)
    h = out[:, -1:]
    preds = [model.decoder(h)]
    for _ in range(window.max_future - 1):
        if bool(model.denorm(preds[-1])[0, 0, 2] <= plane[0]):
            break
        h, state = model.core(h, state)
        preds.append(model.decoder(h))
    path = torch.cat([torch.zeros(1, 1, 3), model.denorm(torch.cat(preds, dim=1))[..., :3]], dim=1)
    point = plane_crossing(path, plane)[0][0].double().numpy()
    return point + origin


def load_model(checkpoint: str) -> tuple[LearnedPredictor, bool]:
    """The predictor to time and whether it is trained (an untrained stand-in without checkpoint)."""
    try:
        return load_predictor(checkpoint), True
    except CheckpointError as err:
        print(f"NOTE: {err}; timing an UNTRAINED oipp-nae stand-in")
        torch.manual_seed(0)
        norm = Normalizer(np.zeros(9), np.ones(9), np.zeros(3), np.ones(3), 0.5, 0.2)
        return LearnedPredictor(build_model("oipp-nae", norm), WindowConfig()), False


def with_future(pred, steps: int):
    """A shallow copy of a predictor whose rollouts stop after ``steps`` steps."""
    out = copy.copy(pred)
    out.window = replace(pred.window, max_future=max(2, int(steps)))
    return out


def _ns(fn, *args):
    t0 = time.perf_counter_ns()
    out = fn(*args)
    return out, time.perf_counter_ns() - t0


def run_throw(t, z, learned, fast, robot_cfg, cfg, plane, naive: bool, oracle: bool, rng) -> dict[str, list]:
    """Time every tick of one throw; returns per-tick nanoseconds by component (and diagnostics).

    With ``oracle`` the rollouts run the true number of steps to the plane and the MPC gets
    the true impact (for an untrained model, see the module docstring).
    """
    L = learned.window.history
    n = t.size
    below = np.flatnonzero(z[:, 2] <= plane)
    k_cross = int(below[0]) if below.size else n - 1
    true_point = z[k_cross]
    ref = ObjectEKF(cfg, *initial_prior(z[0], cfg))
    lean = OnlineEKF(cfg)
    states = np.zeros((n, 9))
    obs = Observation(t, z, states)
    mpc = MPCController(MPCConfig(), robot_cfg)
    mpc.reset(1)
    rows: dict[str, list] = {k: [] for k in ("ekf_ref", "ekf_lean", "pred_torch", "pred_fast", "pred_naive",
                                             "mpc", "steps", "point_diff")}
    robot = None
    for k in range(n):
        if k:
            t0 = time.perf_counter_ns()
            ref.predict(t[k] - t[k - 1])
            ref.gated_update(z[k])
            rows["ekf_ref"].append(time.perf_counter_ns() - t0)
        else:
            ref.gated_update(z[k])
        post, dt_lean = _ns(lean.step, t[k], z[k])
        states[k] = post.s
        if k < L - 1:
            continue
        if states[k, 2] <= plane:
            break
        rows["ekf_lean"].append(dt_lean)
        torch_k, fast_k = (with_future(learned, k_cross - k + 1), with_future(fast, k_cross - k + 1)) if oracle \
            else (learned, fast)
        est, dt_fast = _ns(fast_k.predict, obs, k, plane)
        rows["pred_fast"].append(dt_fast)
        est_torch, dt_torch = _ns(torch_k.predict, obs, k, plane)
        rows["pred_torch"].append(dt_torch)
        rows["point_diff"].append(float(np.abs(est.point - est_torch.point).max()))
        rows["steps"].append(est.path.shape[0] - 1)
        if naive:
            rows["pred_naive"].append(_ns(naive_predict, torch_k, obs, k, plane)[1])
        target, tti = (true_point, (k_cross - k) * (t[1] - t[0])) if oracle else (est.point, est.time_to_impact)
        if robot is None:
            robot = Robot(robot_cfg, target[None, :2] + rng.uniform(-0.3, 0.3, (1, 2)))
        inp = ControlInput(robot.position, robot.velocity, robot.preview_velocities(), target[None, :2],
                           np.array([tti]), np.array([True]))
        u, dt_mpc = _ns(mpc.command, inp)
        rows["mpc"].append(dt_mpc)
        robot.step(u)
    return rows


def rollout_120(learned: LearnedPredictor, fast: FastNAEPredictor, reps: int) -> dict[str, np.ndarray]:
    """Fixed 120-step rollouts at batch 1 (no plane): naive nn.LSTM steps, torch model, numpy fast path."""
    model = learned.model
    hist_np = np.random.default_rng(0).normal(size=(learned.window.history, 9)).astype(np.float32)
    hist = torch.as_tensor(hist_np)[None]

    @torch.inference_mode()
    def naive():
        out, state = model.history_pass(hist)
        h = out[:, -1:]
        preds = [model.decoder(h)]
        for _ in range(119):
            h, state = model.core(h, state)
            preds.append(model.decoder(h))
        return torch.cat(preds, dim=1)

    @torch.inference_mode()
    def torch_model():
        return model.rollout(hist, 120)

    out = {}
    for name, fn in (("naive nn.LSTM per step", naive), ("torch model (as shipped)", torch_model),
                     ("numpy fast path", lambda: fast.fast.rollout(hist_np, 120))):
        fn()
        out[name] = np.array([_ns(fn)[1] for _ in range(reps)])
    return out


def throws_to_time(args, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """``args.throws`` throws: simulated, or spread evenly over the dataset folder ``args.data``."""
    if args.data is None:
        return [make_throw(rng) for _ in range(args.throws)]
    trajs = load(args.data, args.format, plane_height=args.plane_height).dataset.trajectories
    pick = np.linspace(0, len(trajs) - 1, min(args.throws, len(trajs))).round().astype(int)
    return [(trajs[i].t, trajs[i].p) for i in pick]


def _stats(ns) -> tuple[float, float]:
    ms = np.asarray(ns, dtype=float) * 1e-6
    return float(np.median(ms)), float(np.percentile(ms, 99))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throws", type=int, default=3, help="throws timed (all ticks of each)")
    ap.add_argument("--data", help="dataset folder to take the throws from (default: simulated throws)")
    ap.add_argument("--format", default="oipp-csv", help="format of --data (see oipp_est.data.loaders)")
    ap.add_argument("--naive-throws", type=int, default=1, help="throws that also run the naive reference")
    ap.add_argument("--robot", choices=sorted(ROBOTS), default="paper")
    ap.add_argument("--checkpoint", default="oipp-nae", help="model name or checkpoint path")
    ap.add_argument("--plane-height", type=float, default=0.63)
    ap.add_argument("--rollout-reps", type=int, default=20)
    ap.add_argument("--worst-case", action="store_true",
                    help="untrained model: roll out the full max_future steps every tick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write config, machine and results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    learned, trained = load_model(args.checkpoint)
    fast = FastNAEPredictor(learned)
    cfg = EKFConfig()
    rows: dict[str, list] = {}
    throws = throws_to_time(args, rng)
    for i, (t, z) in enumerate(throws):
        got = run_throw(t, z, learned, fast, ROBOTS[args.robot], cfg, args.plane_height, i < args.naive_throws,
                        not trained and not args.worst_case, rng)
        for key, val in got.items():
            rows.setdefault(key, []).extend(val)
    n_naive = len(rows["pred_naive"])
    parts = {
        "EKF step, filterpy (reference)": rows["ekf_ref"],
        "EKF step, lean online": rows["ekf_lean"],
        "OIPP-NAE predict, naive nn.LSTM per step": rows["pred_naive"],
        "OIPP-NAE predict, torch predictor (as shipped)": rows["pred_torch"],
        "OIPP-NAE predict, numpy fast path": rows["pred_fast"],
        f"MPC command, warm ({args.robot} robot)": rows["mpc"],
    }
    ticks = {
        "tick, naive (filterpy + nn.LSTM steps + MPC)": np.add.reduce(
            [np.array(r[:n_naive]) for r in (rows["ekf_ref"], rows["pred_naive"], rows["mpc"])]
        ),
        "tick, torch predictor (lean EKF + torch + MPC)": np.add.reduce(
            [np.array(rows[k]) for k in ("ekf_lean", "pred_torch", "mpc")]
        ),
        "tick, ours (lean EKF + numpy fast path + MPC)": np.add.reduce(
            [np.array(rows[k]) for k in ("ekf_lean", "pred_fast", "mpc")]
        ),
    }
    results: dict = {"parts": {}, "ticks": {}, "rollout_120": {}}
    print(f"machine: {machine()}")
    mode = "trained" if trained else "UNTRAINED stand-in, " + (
        "full max_future rollouts" if args.worst_case else "rollouts of the true steps to the plane, MPC on the truth")
    print(f"model: {args.checkpoint} ({mode}); "
          f"{len(rows['mpc'])} ticks over {len(throws)} {'simulated' if args.data is None else args.data} throws "
          f"({n_naive} with the naive reference); "
          f"rollout steps per tick median {np.median(rows['steps']):.0f}, max {max(rows['steps'])}; "
          f"fast vs torch impact point max diff {max(rows['point_diff']):.1e} m")
    print(f"{'what':50s} {'median ms':>10s} {'p99 ms':>9s}")
    for name, ns in parts.items():
        med, p99 = _stats(ns)
        results["parts"][name] = {"median_ms": med, "p99_ms": p99, "n": len(ns)}
        print(f"{name:50s} {med:10.3f} {p99:9.3f}")
    naive_med = _stats(ticks["tick, naive (filterpy + nn.LSTM steps + MPC)"])[0]
    print(f"{'tick (targets: median <= 2.5, p99 <= 8.3 ms)':50s} {'median ms':>10s} {'p99 ms':>9s} "
          f"{'vs naive':>9s}  met")
    for name, ns in ticks.items():
        med, p99 = _stats(ns)
        met = med <= TICK_MEDIAN_MS and p99 <= TICK_P99_MS
        results["ticks"][name] = {"median_ms": med, "p99_ms": p99, "speedup_vs_naive": naive_med / med, "met": met}
        print(f"{name:50s} {med:10.3f} {p99:9.3f} {naive_med / med:8.1f}x  {'yes' if met else 'NO'}")
    roll = rollout_120(learned, fast, args.rollout_reps)
    naive_roll = _stats(roll["naive nn.LSTM per step"])[0]
    print(f"{'OIPP-NAE rollout, 120 steps, batch 1 (<= 2 ms)':50s} {'median ms':>10s} {'p99 ms':>9s} {'vs naive':>9s}")
    for name, ns in roll.items():
        med, p99 = _stats(ns)
        results["rollout_120"][name] = {"median_ms": med, "p99_ms": p99, "speedup_vs_naive": naive_roll / med,
                                        "met": med <= ROLLOUT_MS}
        print(f"{'  ' + name:50s} {med:10.3f} {p99:9.3f} {naive_roll / med:8.1f}x")
    report = {"config": vars(args), "model_mode": mode, "machine": machine(), "results": results,
              "rollout_steps_median": float(np.median(rows["steps"])), "rollout_steps_max": int(max(rows["steps"]))}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    return report


if __name__ == "__main__":
    main()
