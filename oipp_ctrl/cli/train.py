"""``oipp train``: train learned impact predictors.

``oipp train --data DIR --format F --model NAME --config cpu|paper|PATH --out CKPT
[--seen A,B] [--unseen C,D|all] [--resume] [--seed S] [--split-seed S] [--plane-height H]
[--cache DIR] [--ekf-preset NAME]`` trains one model (see :mod:`oipp_learn.train`); the object split defaults to
``oipp_est.data.split.default_split_objects`` with split seed 0, the same split as
``oipp evaluate``'s default. The models train on the states of the format's filter preset (the
one ``oipp evaluate`` and ``oipp catch`` filter that format with: ``sim`` for the simulator,
``real`` for the recordings) unless ``--ekf-preset`` names another; the checkpoint stores that
filter and its predictor reads the states of it.

``--model A,B`` and ``--seed 0,1,2`` train every model with every seed (one run each, the
training data prepared once per seed): ``--out`` then names each checkpoint with ``{model}``
and ``{seed}`` (e.g. ``runs/{model}-s{seed}.pt``). The runs are tasks on ``--jobs N`` processes
or on Ray (``--ray [ADDRESS]``, :mod:`oipp_ctrl.parallel`); each gives the checkpoint it gives
alone. On a Ray cluster of several machines ``--out`` must lie in a folder every machine sees.

Training runs on portable CPU kernels (:mod:`oipp_learn.kernels`: the command sets
``MKL_CBWR=COMPATIBLE`` and ``ATEN_CPU_CAPABILITY=avx2`` unless the environment has them), so
that another x86-64 machine gives the same checkpoint; ``--kernels native`` chooses the
processor's own, faster ones instead; each run's JSON records its ``kernels``.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from oipp_ctrl.cli.common import add_kernels_flag, add_parallel_flags, int_list, names, open_executor
from oipp_est.data.formats import FORMATS
from oipp_learn.specs import ALIASES, LEARNED_MODELS

TRAINABLE = (*LEARNED_MODELS, *ALIASES)
"""Models ``oipp train`` trains: every learned model and its aliases."""


def model_list(text: str) -> tuple[str, ...]:
    """An argparse type: one or more comma-separated names of :data:`TRAINABLE`, each once."""
    models = tuple(part.strip() for part in text.split(",") if part.strip())
    bad = [m for m in models if m not in TRAINABLE]
    if not models or bad:
        raise argparse.ArgumentTypeError(f"invalid choice: {', '.join(bad) or repr(text)} "
                                         f"(choose from {', '.join(TRAINABLE)})")
    if len(set(models)) != len(models):
        raise argparse.ArgumentTypeError(f"a model named twice in {text!r}")
    return models


def run_paths(out: str, models: tuple[str, ...], seeds: tuple[int, ...]) -> dict[tuple[str, int], Path]:
    """The checkpoint of each ``(model, seed)`` run: ``out`` with ``{model}`` and ``{seed}`` filled in.

    Raises SystemExit (a usage error) when several models (seeds) would share one file.
    """
    for what, values in (("model", models), ("seed", seeds)):
        if len(values) > 1 and "{" + what + "}" not in out:
            raise SystemExit(f"--out {out}: several {what}s need {{{what}}} in the path "
                             f"(e.g. runs/{{model}}-s{{seed}}.pt)")
    return {(m, s): Path(out.replace("{model}", m).replace("{seed}", str(s))) for s in seeds for m in models}


def _train_run(data, model: str, cfg, out: Path, seed: int, resume: bool, overwrite: bool, progress: bool) -> dict:
    """Task: one training run (:func:`oipp_learn.train.train_model`); its summary."""
    from oipp_learn.train import train_model

    return train_model(data, model, cfg, out, seed=seed, resume=resume, overwrite=overwrite, progress=progress)


def run_train(args: argparse.Namespace) -> int:
    """Entry point of ``oipp train``."""
    from oipp_learn.kernels import request_portable

    request_portable(args.kernels)  # before the first torch operation, here and in the workers
    from oipp_ctrl.parallel import Pipeline
    from oipp_est.data.formats import ekf_config
    from oipp_est.data.split import describe_split, make_split
    from oipp_learn.train import TrainConfig, default_observe, prepare_data

    models, seeds = args.model, args.seed
    paths = run_paths(args.out, models, seeds)
    if len(paths) > 1 and not (args.resume or args.overwrite):
        taken = [str(p) for p in paths.values() if p.exists() or p.with_name(p.name + ".state.pt").exists()]
        if taken:
            raise FileExistsError(f"{', '.join(taken)}: a training run exists here; pass --resume to continue it "
                                  "or --overwrite to start again")
    cfg = TrainConfig.named(args.config)
    if args.plane_height is not None:
        cfg = replace(cfg, plane_height=args.plane_height)
    from oipp_est.data.loaders import load

    result = load(args.data, args.format, plane_height=cfg.plane_height)
    ds = result.dataset
    split = make_split(ds, names(args.seen), names(args.unseen), seed=args.split_seed)
    print(describe_split(ds, split, names(args.seen), names(args.unseen)))
    observe, key = default_observe(args.format, ekf_config(args.format, args.ekf_preset))
    summaries: dict[tuple[str, int], dict] = {}
    with open_executor(args) as executor:
        alone = executor.kind == "inline"
        with Pipeline(executor, desc="training runs", unit="run", total=len(paths), progress=len(paths) > 1) as pipe:
            for seed in seeds:
                data = prepare_data(ds, split, cfg, seed, observe, key, Path(args.cache) if args.cache else None)
                data.source.update({"path": str(args.data), "format": args.format,
                                    "loader_excluded": result.excluded, "split_seed": args.split_seed})
                ref = executor.put(data)
                for model in models:
                    pipe.submit(_train_run, ref, model, cfg, paths[(model, seed)], seed, args.resume, args.overwrite,
                                alone, task={"model": model, "seed": seed},
                                then=lambda summary, run=(model, seed): summaries.__setitem__(run, summary))
    for (model, seed), out in paths.items():
        summary = summaries[(model, seed)]
        tag = model if len(seeds) == 1 else f"{model} (seed {seed})"
        print(f"{tag}: best validation IE {summary['best_val_ie']:.4f} m after {summary['epochs']} epochs "
              f"({summary['minutes']:.1f} min, {summary['stop_reason']}) -> {out}")
    return 0


def register(subparsers) -> None:
    """Add the ``train`` command."""
    p = subparsers.add_parser("train", help="train learned impact predictors (one or several runs)")
    p.add_argument("--data", default=None, help="dataset folder (unused for --format sim)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--model", required=True, type=model_list, metavar="MODEL[,MODEL...]",
                   help=f"model(s) to train, comma-separated, from {', '.join(TRAINABLE)}; "
                        "'recommended' is 'oipp-fusion'")
    p.add_argument("--config", default="cpu", help="cpu, paper or a TOML path")
    p.add_argument("--out", required=True,
                   help="checkpoint file to write; with several models or seeds a path with {model} and {seed}")
    p.add_argument("--seen", help="comma-separated seen objects (default: documented split)")
    p.add_argument("--unseen", help="comma-separated unseen objects, or 'all'")
    p.add_argument("--resume", action="store_true", help="continue the run at OUT (same model, seed and split)")
    p.add_argument("--overwrite", action="store_true", help="start again where a run exists at OUT")
    p.add_argument("--seed", type=int_list, default=(0,), metavar="SEED[,SEED...]",
                   help="training seed(s) (init, augmentation, sampling); several: one run each (default: 0)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the train/val/test split")
    p.add_argument("--plane-height", type=float, default=None, help="override the config's plane, m")
    p.add_argument("--cache", default=None, help="folder caching the EKF states of the training throws")
    p.add_argument("--ekf-preset", default=None, choices=("real", "sim"),
                   help="EKF preset whose states the models train on and read "
                        "(default: the format's, sim for sim data, else real)")
    add_kernels_flag(p)
    add_parallel_flags(p, "the training runs")
    p.set_defaults(func=run_train)
