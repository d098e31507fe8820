"""``oipp train`` and ``oipp tsne``.

``oipp train --data DIR --format F --model NAME --config cpu|paper|PATH --out CKPT
[--seen A,B] [--unseen C,D|all] [--resume] [--seed S] [--split-seed S] [--plane-height H]
[--cache DIR]`` trains one model (see :mod:`oipp_learn.train`); the object split defaults to
``oipp_est.data.split.default_split_objects`` with split seed 0, the same split as
``oipp evaluate``'s default.

``oipp tsne --data DIR --format F --checkpoint CKPT --out PNG`` draws paper Fig. 5 for the
checkpoint's split (seen test throws and all unseen throws).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

TRAINABLE = ("nae", "dpe", "oipp-nae", "oipp-dpe", "oipp-nae-fc", "oipp-nae-tr", "residual", "oipp-fusion",
             "recommended")
"""Models ``oipp train`` trains (tests hold it equal to the model registry)."""


def _names(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(s.strip() for s in text.split(",") if s.strip())


def _load(data: str, fmt: str, plane_height: float):
    from oipp_est.data.loaders import load

    return load(data, fmt, plane_height=plane_height)


def run_train(args: argparse.Namespace) -> int:
    """Entry point of ``oipp train``."""
    from oipp_est.data.split import describe_split, make_split
    from oipp_learn.train import TrainConfig, default_observe, prepare_data, train_model

    cfg = TrainConfig.named(args.config)
    if args.plane_height is not None:
        cfg = replace(cfg, plane_height=args.plane_height)
    result = _load(args.data, args.format, cfg.plane_height)
    ds = result.dataset
    split = make_split(ds, _names(args.seen), _names(args.unseen), seed=args.split_seed)
    print(describe_split(ds, split, _names(args.seen), _names(args.unseen)))
    observe, key = default_observe(args.format)
    data = prepare_data(ds, split, cfg, args.seed, observe, key, Path(args.cache) if args.cache else None)
    data.source.update({"path": str(args.data), "format": args.format, "loader_excluded": result.excluded,
                        "split_seed": args.split_seed})
    summary = train_model(data, args.model, cfg, args.out, seed=args.seed, resume=args.resume, overwrite=args.overwrite)
    print(f"{args.model}: best validation IE {summary['best_val_ie']:.4f} m after {summary['epochs']} epochs "
          f"({summary['minutes']:.1f} min, {summary['stop_reason']}) -> {args.out}")
    return 0


def run_tsne(args: argparse.Namespace) -> int:
    """Entry point of ``oipp tsne``."""
    from oipp_est.data.split import subset
    from oipp_est.types import Split
    from oipp_learn.checkpoint import load_checkpoint
    from oipp_learn.embedding import TSNEConfig, plot_tsne
    from oipp_learn.train import default_observe

    model, window, payload = load_checkpoint(args.checkpoint)
    sp = payload["split"]
    split = Split(tuple(sp["seen"]), tuple(sp["unseen"]),
                  *({o: tuple(v) for o, v in sp[part].items()} for part in ("train", "val", "test")))
    ds = _load(args.data, args.format, window.plane_height).dataset
    test = subset(ds, split, "test", "all")
    observe, _ = default_observe(args.format)
    obs = observe(test.trajectories)
    plot_tsne(model, obs, test.trajectories, split.unseen, window.history, args.out, TSNEConfig(seed=args.seed))
    print(f"t-SNE of {len(test)} throws -> {args.out}")
    return 0


def register(subparsers) -> None:
    """Add ``train`` and ``tsne`` to the ``oipp`` dispatcher."""
    p = subparsers.add_parser("train", help="train a learned impact predictor")
    p.add_argument("--data", required=True, help="dataset folder (ignored for --format sim)")
    p.add_argument("--format", required=True, help="oipp-csv, nae-npz, oipp or sim")
    p.add_argument("--model", required=True, choices=TRAINABLE,
                   help="model to train; 'recommended' is 'oipp-fusion'")
    p.add_argument("--config", default="cpu", help="cpu, paper or a TOML path")
    p.add_argument("--out", required=True, help="checkpoint file to write")
    p.add_argument("--seen", help="comma-separated seen objects (default: documented split)")
    p.add_argument("--unseen", help="comma-separated unseen objects, or 'all'")
    p.add_argument("--resume", action="store_true", help="continue the run at OUT (same model, seed and split)")
    p.add_argument("--overwrite", action="store_true", help="start again where a run exists at OUT")
    p.add_argument("--seed", type=int, default=0, help="training seed (init, augmentation, sampling)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the train/val/test split")
    p.add_argument("--plane-height", type=float, default=None, help="override the config's plane, m")
    p.add_argument("--cache", default=None, help="folder caching the EKF states of the training throws")
    p.set_defaults(func=run_train)
    q = subparsers.add_parser("tsne", help="t-SNE of early-stage embeddings (paper Fig. 5)")
    q.add_argument("--data", required=True)
    q.add_argument("--format", required=True)
    q.add_argument("--checkpoint", required=True)
    q.add_argument("--out", required=True, help="PNG file")
    q.add_argument("--seed", type=int, default=0, help="t-SNE seed")
    q.set_defaults(func=run_tsne)
