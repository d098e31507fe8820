"""``oipp world generate`` and ``oipp world calibrate``."""

from __future__ import annotations

import argparse
from pathlib import Path

from oipp_ctrl.cli.common import positive_int
from oipp_est.outputs import write_json

DEFAULT_REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "oipp-real"
"""Default real recordings: ``../shared/data/oipp-real`` beside the project root."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``world generate`` and ``world calibrate`` to the ``oipp`` parser."""
    world = sub.add_parser("world", help="simulate the built-in dataset and calibrate it against real data")
    wsub = world.add_subparsers(dest="world_command", required=True)

    gen = wsub.add_parser("generate", help="simulate every catalogue object into a project-format folder")
    gen.add_argument("--out", type=Path, required=True, help="output dataset folder")
    gen.add_argument("--throws-per-object", type=positive_int, default=100, help="throws of each of the 20 objects")
    gen.add_argument("--seed", type=int, default=0, help="simulation seed")
    gen.add_argument("--config", type=Path, help="world TOML (default: the packaged oipp_est/configs/world.toml)")
    gen.set_defaults(func=run_generate)

    cal = wsub.add_parser("calibrate", help="side-by-side table of real vs simulated objects")
    cal.add_argument("--json", type=Path, required=True, help="output JSON table")
    cal.add_argument("--real", type=Path, default=DEFAULT_REAL, help="real OIPP recordings folder")
    cal.add_argument("--plot-dir", type=Path, help="write overlay PNGs of real and simulated flights here")
    cal.add_argument("--throws-per-object", type=positive_int, default=100, help="simulated throws per object")
    cal.add_argument("--seed", type=int, default=0, help="simulation seed")
    cal.set_defaults(func=run_calibrate)


def run_generate(args: argparse.Namespace) -> int:
    """Simulate the dataset and write it (plus its config as JSON in the manifest and beside it)."""
    from oipp_est.data.store import save_dataset
    from oipp_est.world.builtin import dataset_meta, generate
    from oipp_est.world.settings import load_world_config

    config = load_world_config(args.config)
    ds = generate(args.throws_per_object, args.seed, config, progress=True)
    meta = dataset_meta(args.throws_per_object, args.seed, config)
    save_dataset(ds, args.out, meta)
    write_json(args.out / "world_config.json", meta, indent=1, sort_keys=True, stamp=False)  # the cache key
    print(f"wrote {len(ds)} throws of {len(ds.objects)} objects to {args.out}")
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    """Print and write the calibration table (and overlay plots)."""
    from oipp_est.types import DataError
    from oipp_est.world.builtin import dataset_meta, generate
    from oipp_est.world.calibrate import calibration_table, format_table, load_real, overlay_plots
    from oipp_est.world.simulation import WorldConfig

    if not Path(args.real).is_dir():
        raise DataError(f"{args.real}: real recordings folder not found (pass --real DIR)")
    real, excluded = load_real(args.real)
    sim = generate(args.throws_per_object, args.seed, WorldConfig(), progress=True)
    table = calibration_table(real, sim)
    table["excluded_real"] = excluded
    table["config"] = dataset_meta(args.throws_per_object, args.seed, WorldConfig())
    table["real_dir"] = str(args.real)
    print(format_table(table))
    if args.plot_dir:
        table["plots"] = [str(p) for p in overlay_plots(real, sim, args.plot_dir)]
    write_json(args.json, table, indent=1)
    return 0
