"""Speed of the learned predictors on one CPU thread, against naive references in the same run.

Measures (milliseconds):
- OIPP-DPE prediction at batch 1 (target <= 0.3 ms),
- OIPP-NAE rollout of 120 steps at batch 1: the torch model's ``torch.lstm_cell`` loop
  against stepping ``nn.LSTM`` one call per step (naive),
- ``predict_many`` over 1,000 queries in one batched pass against a Python loop of ``predict``,
- the shipped OIPP-NAE's ``predict_many`` over 8,000 queries in height-sorted chunks against
  one chunk of all queries,
- every shipped model's batch-1 ``predict`` (target <= 1.5 ms median), the torch predictor
  against the numpy fast path (:func:`oipp_learn.fast_rollout.fast_predictor`), median and
  p99 over every tick of a few simulated throws (samples 14 to the last above the plane,
  states of the default ``EKFConfig()``; one predictor at a time over a throw's ticks, as in
  the tick loop) with the largest difference of their impact points,
- the shipped OIPP-NAE's 120-step rollout at batch 1 without a plane (target < 2 ms median):
  naive ``nn.LSTM`` per step, the torch model, the previous numpy fast path (:class:`NumpyPath`,
  the loops in Python) and the fast path with its compiled loops (median and p99, the four in
  alternating blocks), and each shipped rollout model's torch model against its fast path.

Run: ``taskset -c 0 python benchmarks/bench_models.py [--repeats N] [--throws N] [--fast-only]``.
Untrained weights (timing only) for the first four lines, the shipped checkpoints after.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.linalg.blas import sgemv

from oipp_est.data.loaders import load
from oipp_est.ekf import observe
from oipp_est.types import DT, GRAVITY, Observation
from oipp_learn.fast_models import DEC, F32, FastNAE
from oipp_learn.fast_rollout import fast_predictor
from oipp_learn.models import MODEL_SPECS, build_model
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import Normalizer, WindowConfig, history_from_states

PLANE = 0.63
"""Catching plane of the shipped models, m."""


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in ms (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def naive_rollout(model, hist: torch.Tensor, steps: int) -> torch.Tensor:
    """Reference: eq. (2)-(3) with one ``nn.LSTM`` call per future step."""
    out, state = model.history_pass(hist)
    h = out[:, -1:]
    preds = [model.decoder(h)]
    for _ in range(steps - 1):
        h, state = model.core(h, state)
        preds.append(model.decoder(h))
    return torch.cat(preds, dim=1)


class NumpyPath:
    """Reference: the previous numpy fast path of an OIPP-NAE model with an LSTM encoder, no plane.

    The arithmetic of :meth:`FastNAE.rollout` on the engine's own weights, with the loops in
    Python and every LSTM cell as six ufunc / BLAS calls (``tanh``, ``add``, ``multiply``, a
    ``dot`` with ``[0.5, 0.5]``, ``tanh``, ``multiply``), the recurrent term of the history
    pass as one ``sgemv`` per sample: the path that :mod:`oipp_learn.fused_lstm` replaced
    (the same operations in the same order). Rows ``[lead | o i f g | c]`` (a cell's
    ``[g | c]`` is one operand, its new c goes to the next row), in the engine's arena.
    """

    def __init__(self, engine: FastNAE, length: int, steps: int) -> None:
        hist = engine.history
        if engine.feedback or hist.kind != "lstm":
            raise ValueError("the reference runs OIPP-NAE models with an LSTM encoder")
        H, arena = engine.hidden, engine.arena
        self.engine, self.hidden = engine, H
        self.prod, self.tc = arena.array((2 * H,)), arena.array((H,))
        self.x = arena.array((length, 10), 1.0)
        self.layers = []  # per layer: (w_in, ones_first, W_hh^T, rows, out, per-sample views)
        for layer in [hist.enc, *hist.core]:
            lead = layer.lead
            rows = arena.array((length + 1, lead + 5 * H))  # row k: [lead | o i f g | c_{k-1}]
            out = arena.array((length, 16 + H + 16), 1.0)  # [. | 1 | h~_k | 1 | .]
            views = [(rows[k, : lead + 4 * H], *self._cell_views(rows[k, lead:], rows[k + 1, lead + 4 * H :]),
                      out[k, 16 : 16 + H], out[k - 1, 16 : 16 + H]) for k in range(length)]
            self.layers.append((layer.w_in, layer.ones_first, layer.w_hh.T, rows, out, views))
        self.u = arena.array((2 * H + 1,))  # [h~top; 1; h~0]
        self.u[H] = 1.0
        self.future = arena.array((steps, DEC + 5 * H))  # row n: [z_n | gates of layer 0 | c0_{n-1}]
        self.cell1 = arena.array((5 * H,))  # [gates | c] of layer 1
        self.step_views = [(self.future[n, : DEC + 4 * H],
                            *self._cell_views(self.future[n, DEC:], self.future[n + 1, DEC + 4 * H :]))
                           for n in range(steps - 1)]

    def _cell_views(self, buf: np.ndarray, c_next: np.ndarray) -> tuple:
        """Views of one cell buffer ``[o | i | f | g | c]``: gates, o i f, i f, g c, o, c'."""
        H = self.hidden
        return buf[: 4 * H], buf[: 3 * H], buf[H : 3 * H], buf[3 * H :], buf[:H], c_next

    def rollout(self, hist: np.ndarray) -> np.ndarray:
        """Future raw states ``(steps, 9)`` of a raw history ``(L, 9)``."""
        e, H = self.engine, self.hidden
        tanh, add, mul, dot = np.tanh, np.add, np.multiply, np.dot
        one, half2, prod, tc = np.ones((), F32), np.array([0.5, 0.5], F32), self.prod, self.tc
        prod2 = prod.reshape(2, H)
        np.subtract(np.asarray(hist, dtype=F32), e.mean, out=self.x[:, :9])
        np.divide(self.x[:, :9], e.std, out=self.x[:, :9])
        src = None  # the previous layer's out
        for w_in, ones_first, w_hh, rows, out, views in self.layers:
            x = self.x if src is None else src[:, 15 : 16 + H] if ones_first else src[:, 16 : 17 + H]
            np.matmul(x, w_in, out=rows[:-1, : w_in.shape[1]])
            for k, (row, g4, s3, sif, gc, so, c_next, h, h_prev) in enumerate(views):
                if k:
                    sgemv(1.0, w_hh, h_prev, 1.0, row, 0, 1, 0, 1, 0, 1)  # gates += W_hh h~_{k-1}, in place
                tanh(g4, g4)
                add(s3, one, s3)  # 1 + tanh(a / 2) = 2 sigmoid(a)
                mul(sif, gc, prod)
                dot(half2, prod2, c_next)  # c_k = sigmoid_f c + sigmoid_i g
                tanh(c_next, tc)
                mul(so, tc, h)  # h~_k = 2 sigmoid_o tanh(c_k)
            src = out
        (*_, rows0, out0, _), (*_, rows1, out1, _) = self.layers[1:]
        u, h_top, h0 = self.u, self.u[:H], self.u[H + 1 :]
        h0[...], h_top[...] = out0[-1, 16 : 16 + H], out1[-1, 16 : 16 + H]
        self.future[0, DEC + 4 * H :], self.cell1[4 * H :] = rows0[-1, -H:], rows1[-1, -H:]
        g1, s1, sif1, gc1, so1, c1 = self._cell_views(self.cell1, self.cell1[4 * H :])
        w0, w1 = e.w0, e.w1
        for out, g0, s0, sif0, gc0, so0, c0 in self.step_views:
            dot(u, w0, out)  # z_n = D(h~top) and layer 0's gates
            tanh(g0, g0)
            add(s0, one, s0)
            mul(sif0, gc0, prod)
            dot(half2, prod2, c0)
            tanh(c0, tc)
            mul(so0, tc, h0)
            dot(u, w1, g1)
            tanh(g1, g1)
            add(s1, one, s1)
            mul(sif1, gc1, prod)
            dot(half2, prod2, c1)
            tanh(c1, tc)
            mul(so1, tc, h_top)
        dot(u[: H + 1], e.dec, self.future[-1, :DEC])
        return self.future[:, :9] * e.std + e.mean


def interleaved_ms(fns: dict, repeats: int, block: int = 10) -> dict[str, np.ndarray]:
    """Wall times in ms of each of ``fns`` (name -> callable), ``repeats`` calls each.

    The callables take turns in blocks of ``block`` consecutive calls (each block after one
    untimed call): every one is timed with its own data in the caches, as a predictor called
    tick after tick, and all see the same drift of a shared machine.
    """
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(-(-repeats // block)):
        for name, fn in fns.items():
            fn()
            for _ in range(block):
                t0 = time.perf_counter()
                fn()
                out[name].append(1e3 * (time.perf_counter() - t0))
    return {name: np.asarray(t) for name, t in out.items()}


def sim_throws(n: int) -> list[Observation]:
    """``n`` simulated throws spread over the built-in dataset, filtered with the default ``EKFConfig()``."""
    trajs = load(None, "sim", plane_height=PLANE).dataset.trajectories
    return [observe(trajs[int(i)]) for i in np.linspace(0, len(trajs) - 1, n).round()]


def predict_ticks(name: str, throws: list[Observation]) -> dict[str, np.ndarray]:
    """Batch-1 ``predict`` times (ms) of one shipped model over every tick, torch and fast path.

    As in the tick loop, one predictor answers all ticks of a throw in turn; the two run
    throw by throw, alternating which goes first. ``diff``: largest impact point difference
    per tick, m.
    """
    learned = load_predictor(name)
    paths = {"torch": learned, "fast": fast_predictor(learned)}
    times: dict[str, list[float]] = {key: [] for key in paths}
    diff: list[float] = []
    for pred in paths.values():
        pred.predict(throws[0], 20, PLANE)  # warm-up (first-call costs)
    for i, obs in enumerate(throws):
        last = int(np.nonzero(obs.states[:, 2] > PLANE)[0].max())
        ticks = range(14, last + 1)
        points = {}
        for key in sorted(paths, reverse=i % 2 == 1):
            pts = []
            for end in ticks:
                t0 = time.perf_counter()
                est = paths[key].predict(obs, end, PLANE)
                times[key].append(1e3 * (time.perf_counter() - t0))
                pts.append(est.point)
            points[key] = np.asarray(pts)
        diff.extend(np.abs(points["fast"] - points["torch"]).max(axis=1))
    return {key: np.asarray(val) for key, val in times.items()} | {"diff": np.asarray(diff)}


def stats(ms: np.ndarray) -> str:
    """``median / p99`` of times in ms."""
    return f"{np.median(ms):7.3f} / {np.percentile(ms, 99):7.3f}"


def flight(n: int = 130) -> Observation:
    """A ballistic flight's exact states (queries for predict_many)."""
    t = np.arange(n) * DT
    v0 = np.array([3.0, 0.0, 3.0])
    p = np.array([0.0, 0.0, 1.6]) + t[:, None] * v0 + 0.5 * t[:, None] ** 2 * GRAVITY
    v = v0 + t[:, None] * GRAVITY
    return Observation(t, p, np.hstack([p, v, np.tile(GRAVITY, (n, 1))]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--throws", type=int, default=3, help="simulated throws of the per-tick predict timing")
    parser.add_argument("--rollout-repeats", type=int, default=200, help="repeats of the 120-step rollouts")
    parser.add_argument("--fast-only", action="store_true", help="only the shipped models' batch-1 sections")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.fast_only:
        batched(args)
    fast_paths(args)


def batched(args: argparse.Namespace) -> None:
    """The untrained models' batch-1 timings and the batched ``predict_many`` sections."""
    norm = Normalizer(np.zeros(9), np.ones(9), np.zeros(3), np.ones(3), 0.5, 0.2)
    torch.manual_seed(0)
    dpe, nae = build_model("oipp-dpe", norm).eval(), build_model("oipp-nae", norm).eval()
    h1 = torch.randn(1, 15, 9)
    with torch.inference_mode():
        t_dpe = median_ms(lambda: dpe.direct(h1), args.repeats)
        t_torch = median_ms(lambda: nae.rollout(h1, 120), args.repeats)
        t_naive = median_ms(lambda: naive_rollout(nae, h1, 120), args.repeats)
    print(f"OIPP-DPE prediction, batch 1:          {t_dpe:8.3f} ms   (target <= 0.3 ms)")
    print(f"OIPP-NAE rollout 120 steps, batch 1, torch model: {t_torch:8.3f} ms")
    print(f"  naive nn.LSTM per step:              {t_naive:8.3f} ms   ratio naive/torch {t_naive / t_torch:5.1f}x")
    window = WindowConfig(max_future=120)
    obs = flight()
    queries = [(obs, int(e)) for e in np.random.default_rng(0).integers(14, 100, 1000)]
    for name, model in (("OIPP-DPE", dpe), ("OIPP-NAE", nae)):
        pred = LearnedPredictor(model, window)
        reps = max(3, args.repeats // 10)
        t_batch = median_ms(lambda p=pred: p.predict_many(queries, 0.63), reps)
        t_loop = median_ms(lambda p=pred: [p.predict(o, e, 0.63) for o, e in queries[:100]], 3) * 10
        print(f"{name} predict_many, 1000 queries:    {t_batch:8.1f} ms   loop of predict (x10 of 100) "
              f"{t_loop:8.1f} ms   ratio {t_loop / t_batch:5.1f}x")
    # the shipped OIPP-NAE (its paths cross the plane): rollouts in height-sorted chunks of
    # 1024 stop early for late ticks; one chunk of all queries (the naive reference) runs until
    # its earliest tick's path has crossed
    shipped = load_predictor("oipp-nae")
    many = queries * 8
    reps = max(3, args.repeats // 10)
    shipped.rollout_chunk = len(many)
    t_one = median_ms(lambda: shipped.predict_many(many, 0.63), reps)
    shipped.rollout_chunk = 1024
    t_sorted = median_ms(lambda: shipped.predict_many(many, 0.63), reps)
    print(f"shipped OIPP-NAE predict_many, {len(many)} queries: sorted chunks of 1024 {t_sorted:8.1f} ms   "
          f"one chunk {t_one:8.1f} ms   ratio {t_one / t_sorted:5.1f}x")


def fast_paths(args: argparse.Namespace) -> None:
    """The shipped models' batch-1 predict over simulated ticks and the 120-step rollouts: torch against fast."""
    throws = sim_throws(args.throws)
    print(f"\nshipped models, batch-1 predict over every tick of {args.throws} simulated throws "
          "(target <= 1.5 ms median), ms:")
    print(f"  {'model':12s} {'ticks':>5s}   {'torch median / p99':>19s}   {'fast median / p99':>19s}   "
          f"{'ratio':>6s}   max |dpoint|")
    for name in sorted(MODEL_SPECS):
        t = predict_ticks(name, throws)
        print(f"  {name:12s} {t['fast'].size:5d}   {stats(t['torch'])}   {stats(t['fast'])}   "
              f"{np.median(t['torch']) / np.median(t['fast']):5.1f}x   {t['diff'].max():.1e} m")

    shipped = load_predictor("oipp-nae")
    fast = fast_predictor(shipped)
    hist_np = history_from_states(throws[0].states, 30, shipped.window.history)
    hist = torch.as_tensor(hist_np)[None]
    previous = NumpyPath(fast.fast, hist_np.shape[0], 120)
    with torch.inference_mode():
        ref = shipped.model.rollout(hist, 120)[0].numpy()
        roll = interleaved_ms({"naive nn.LSTM per step": lambda: naive_rollout(shipped.model, hist, 120),
                               "torch model": lambda: shipped.model.rollout(hist, 120),
                               "previous numpy path": lambda: previous.rollout(hist_np),
                               "fast path": lambda: fast.fast.rollout(hist_np, 120)}, args.rollout_repeats)
    print(f"\nshipped OIPP-NAE rollout, 120 steps, batch 1, no plane (target < 2 ms median), "
          f"{args.rollout_repeats} repeats, median / p99 ms (max |d|: largest difference from the torch model's "
          "raw states, m, m/s, m/s^2):")
    naive, mine = np.median(roll["naive nn.LSTM per step"]), np.median(roll["fast path"])
    diffs = {"previous numpy path": np.abs(previous.rollout(hist_np) - ref).max(),
             "fast path": np.abs(fast.fast.rollout(hist_np, 120) - ref).max()}
    for key, ms in roll.items():
        diff = f"   max |d| {diffs[key]:.1e}" if key in diffs else ""
        print(f"  {key:24s} {stats(ms)}   naive / this {naive / np.median(ms):5.1f}x   "
              f"this / fast {np.median(ms) / mine:5.2f}x{diff}")
    print("  every shipped rollout model, torch model / fast path, median ms:")
    for name in sorted(n for n, spec in MODEL_SPECS.items() if spec.kind == "rollout"):
        learned = load_predictor(name)
        engine = fast_predictor(learned).fast
        with torch.inference_mode():
            t = interleaved_ms({"torch": lambda m=learned.model: m.rollout(hist, 120),
                                "fast": lambda e=engine: e.rollout(hist_np, 120)}, max(10, args.rollout_repeats // 4))
        print(f"  {name:12s} torch {np.median(t['torch']):7.3f}   fast {np.median(t['fast']):7.3f}   "
              f"ratio {np.median(t['torch']) / np.median(t['fast']):5.1f}x")


if __name__ == "__main__":
    main()
