"""``oipp tsne``: t-SNE of a checkpoint's early-stage embeddings (paper Fig. 5).

``oipp tsne --data DIR --format F --checkpoint CKPT --out PNG`` embeds the seen objects' test
throws and all unseen throws of the checkpoint's own split.
"""

from __future__ import annotations

import argparse

from oipp_est.data.formats import FORMATS


def register(subparsers) -> None:
    """Add the ``tsne`` command."""
    p = subparsers.add_parser("tsne", help="t-SNE of early-stage embeddings (paper Fig. 5)")
    p.add_argument("--data", default=None, help="dataset folder (unused for --format sim)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--checkpoint", required=True, help="checkpoint of a learned model (its split is used)")
    p.add_argument("--out", required=True, help="PNG file")
    p.add_argument("--seed", type=int, default=0, help="t-SNE seed")
    p.set_defaults(func=run_tsne)


def run_tsne(args: argparse.Namespace) -> int:
    """Entry point of ``oipp tsne``."""
    from oipp_est.data.loaders import load
    from oipp_est.data.split import subset
    from oipp_est.types import Split
    from oipp_learn.checkpoint import filter_config_of, load_checkpoint
    from oipp_learn.embedding import TSNEConfig, plot_tsne
    from oipp_learn.train import default_observe

    model, window, payload = load_checkpoint(args.checkpoint)
    sp = payload["split"]
    split = Split(tuple(sp["seen"]), tuple(sp["unseen"]),
                  *({o: tuple(v) for o, v in sp[part].items()} for part in ("train", "val", "test")))
    ds = load(args.data, args.format, plane_height=window.plane_height).dataset
    test = subset(ds, split, "test", "all")
    observe, _ = default_observe(args.format, filter_config_of(payload, args.checkpoint))
    obs = observe(test.trajectories)
    print(f"t-SNE of the early embeddings of {len(test)} throws (one scikit-learn fit, no progress to show) ...",
          flush=True)
    plot_tsne(model, obs, test.trajectories, split.unseen, window.history, args.out, TSNEConfig(seed=args.seed))
    print(f"t-SNE of {len(test)} throws -> {args.out}")
    return 0
