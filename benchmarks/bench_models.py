"""Speed of the learned predictors on one CPU thread, against naive references in the same run.

Measures (median of repeats, milliseconds):
- OIPP-DPE prediction at batch 1 (DESIGN target <= 0.3 ms),
- OIPP-NAE rollout of 120 steps at batch 1 (target <= 2 ms): ``torch.lstm_cell`` loop (ours)
  against stepping ``nn.LSTM`` one call per step (naive),
- ``predict_many`` over 1,000 queries in one batched pass against a Python loop of ``predict``,
- the shipped OIPP-NAE's ``predict_many`` over 8,000 queries in height-sorted chunks against
  one chunk of all queries.

Run: ``python benchmarks/bench_models.py [--repeats N]``. Untrained weights (timing only),
except the shipped checkpoint of the last line.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from oipp_est.types import DT, GRAVITY, Observation
from oipp_learn.models import build_model
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import Normalizer, WindowConfig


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
    args = parser.parse_args()
    torch.set_num_threads(1)
    norm = Normalizer(np.zeros(9), np.ones(9), np.zeros(3), np.ones(3), 0.5, 0.2)
    torch.manual_seed(0)
    dpe, nae = build_model("oipp-dpe", norm).eval(), build_model("oipp-nae", norm).eval()
    h1 = torch.randn(1, 15, 9)
    with torch.inference_mode():
        t_dpe = median_ms(lambda: dpe.direct(h1), args.repeats)
        t_fast = median_ms(lambda: nae.rollout(h1, 120), args.repeats)
        t_naive = median_ms(lambda: naive_rollout(nae, h1, 120), args.repeats)
    print(f"OIPP-DPE prediction, batch 1:          {t_dpe:8.3f} ms   (target <= 0.3 ms)")
    print(f"OIPP-NAE rollout 120 steps, batch 1:   {t_fast:8.3f} ms   (target <= 2 ms)")
    print(f"  naive nn.LSTM per step:              {t_naive:8.3f} ms   ratio naive/ours {t_naive / t_fast:5.1f}x")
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


if __name__ == "__main__":
    main()
