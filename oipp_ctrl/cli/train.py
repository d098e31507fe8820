"""``oipp train``: train one learned impact predictor.

``oipp train --data DIR --format F --model NAME --config cpu|paper|PATH --out CKPT
[--seen A,B] [--unseen C,D|all] [--resume] [--seed S] [--split-seed S] [--plane-height H]
[--cache DIR]`` trains one model (see :mod:`oipp_learn.train`); the object split defaults to
``oipp_est.data.split.default_split_objects`` with split seed 0, the same split as
``oipp evaluate``'s default.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from oipp_ctrl.cli.common import names
from oipp_est.data.formats import FORMATS
from oipp_learn.specs import ALIASES, LEARNED_MODELS

TRAINABLE = (*LEARNED_MODELS, *ALIASES)
"""Models ``oipp train`` trains: every learned model and its aliases."""


def run_train(args: argparse.Namespace) -> int:
    """Entry point of ``oipp train``."""
    from oipp_est.data.split import describe_split, make_split
    from oipp_learn.train import TrainConfig, default_observe, prepare_data, train_model

    cfg = TrainConfig.named(args.config)
    if args.plane_height is not None:
        cfg = replace(cfg, plane_height=args.plane_height)
    from oipp_est.data.loaders import load

    result = load(args.data, args.format, plane_height=cfg.plane_height)
    ds = result.dataset
    split = make_split(ds, names(args.seen), names(args.unseen), seed=args.split_seed)
    print(describe_split(ds, split, names(args.seen), names(args.unseen)))
    observe, key = default_observe(args.format)
    data = prepare_data(ds, split, cfg, args.seed, observe, key, Path(args.cache) if args.cache else None)
    data.source.update({"path": str(args.data), "format": args.format, "loader_excluded": result.excluded,
                        "split_seed": args.split_seed})
    summary = train_model(data, args.model, cfg, args.out, seed=args.seed, resume=args.resume, overwrite=args.overwrite)
    print(f"{args.model}: best validation IE {summary['best_val_ie']:.4f} m after {summary['epochs']} epochs "
          f"({summary['minutes']:.1f} min, {summary['stop_reason']}) -> {args.out}")
    return 0


def register(subparsers) -> None:
    """Add the ``train`` command."""
    p = subparsers.add_parser("train", help="train a learned impact predictor")
    p.add_argument("--data", default=None, help="dataset folder (unused for --format sim)")
    p.add_argument("--format", required=True, choices=FORMATS)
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
