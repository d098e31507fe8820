"""``oipp data summary`` and ``oipp data analyze`` (paper RQ1, Fig. 3)."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from oipp_est.data.analysis import object_stats
from oipp_est.data.formats import FORMATS, plane_height
from oipp_est.data.loaders import LoadResult, load
from oipp_est.outputs import write_json


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``data summary`` and ``data analyze`` to the ``oipp`` parser."""
    data = sub.add_parser("data", help="load, check and analyse trajectory datasets")
    dsub = data.add_subparsers(dest="data_command", required=True)

    summary = dsub.add_parser("summary", help="per-object throws, exclusions, flight time, travel, glitch rate, "
                                              "inserted frames, tumbling marker")
    summary.add_argument("dir", nargs="?", help="dataset folder (unused for --format sim)")
    summary.add_argument("--format", required=True, choices=FORMATS, help="dataset format")
    summary.add_argument("--plane-height", type=float, help="catching plane, m (default per format)")
    summary.add_argument("--up-axis", choices=("y", "z"), help="vertical axis of the files (default per format)")
    summary.add_argument("--json", type=Path, help="also write the summary as JSON")
    summary.set_defaults(func=run_summary)

    analyze = dsub.add_parser("analyze", help="mean PDS per object (RQ1), JSON and bar plot")
    analyze.add_argument("dirs", nargs="*", metavar="DIR", help="dataset folders (none for --format sim)")
    analyze.add_argument("--format", required=True, action="append", choices=FORMATS,
                         help="format of each folder, in order, given once per folder (or once for all); "
                              "each --format sim adds the built-in simulated dataset, which takes no folder")
    analyze.add_argument("--plane-height", type=float,
                         help="exclude throws that never cross this plane, m (default: keep all throws)")
    analyze.add_argument("--json", type=Path, required=True, help="output JSON")
    analyze.add_argument("--plot", type=Path, help="output PNG bar plot of mean PDS per object")
    analyze.set_defaults(func=run_analyze)


def _load(path: str | None, fmt: str, plane_height: float | None, up_axis: str | None = None) -> LoadResult:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # exclusions are reported in the summary instead
        return load(path, fmt, up_axis=up_axis, plane_height=plane_height)


def _stats(result: LoadResult) -> dict[str, dict]:
    excluded: dict[str, int] = {}
    for label, _ in result.excluded:
        name = label.split("#")[0]
        excluded[name] = excluded.get(name, 0) + 1
    groups = result.dataset.by_object()
    names = list(dict.fromkeys(list(groups) + list(excluded)))
    return {o: object_stats(groups[o], excluded.get(o, 0)).as_dict() if o in groups
            else {"throws": 0, "excluded": excluded[o]} for o in names}


def run_summary(args: argparse.Namespace) -> int:
    """Print (and optionally write) the per-object summary of one dataset."""
    h = plane_height(args.format, args.plane_height)
    result = _load(args.dir, args.format, h, args.up_axis)
    stats = _stats(result)
    print(f"{'object':<18}{'throws':>7}{'excl':>6}{'flight s':>10}{'travel m':>10}{'glitch':>8}{'PDS m':>8}"
          f"{'insert':>8}{'tumble m':>10}{'Hz':>6}{'ratio':>7}")
    for name, s in stats.items():
        if s["throws"]:
            print(f"{name:<18}{s['throws']:>7}{s['excluded']:>6}{s['flight_time']:>10.3f}{s['travel']:>10.3f}"
                  f"{s['glitch_rate']:>8.3f}{s['pds_mean']:>8.3f}{s['inserted_rate']:>8.3f}{s['tumble_radius']:>10.3f}"
                  f"{s['tumble_frequency']:>6.1f}{s['tumble_ratio']:>7.2f}")
        else:
            print(f"{name:<18}{0:>7}{s['excluded']:>6}")
    for label, reason in result.excluded:
        print(f"excluded {label}: {reason}")
    print(f"{len(result.dataset)} throws kept, {len(result.excluded)} excluded, {len(result.gaps)} time gaps")
    for gap in result.gaps[:20]:
        print(f"gap in {gap.label} at index {gap.index}: step {gap.step:.4f} s")
    if args.json:
        write_json(args.json, {"objects": stats, "excluded": result.excluded,
                               "gaps": [g.__dict__ for g in result.gaps]}, indent=1)
    return 0


def dataset_pairs(dirs: list[str], formats: list[str]) -> list[tuple[str | None, str]]:
    """(folder or None, format) per dataset of ``oipp data analyze``.

    One format other than ``sim`` applies to every folder; otherwise the formats pair with the
    folders in order, each ``sim`` taking none.
    """
    if len(formats) == 1 and formats[0] != "sim":
        if not dirs:
            raise SystemExit(f"--format {formats[0]} needs at least one dataset folder")
        return [(d, formats[0]) for d in dirs]
    with_folder = [f for f in formats if f != "sim"]
    if len(with_folder) != len(dirs):
        raise SystemExit(f"give --format once, or once per dataset with a folder for every format but sim "
                         f"({len(dirs)} folders for {len(with_folder)} formats that read one)")
    folders = iter(dirs)
    return [(None if f == "sim" else next(folders), f) for f in formats]


def run_analyze(args: argparse.Namespace) -> int:
    """Mean PDS per object of one or more datasets: JSON and a Fig.-3-like bar plot."""
    pairs = dataset_pairs(args.dirs, args.format)
    formats = [fmt for _, fmt in pairs]
    objects: dict[str, dict] = {}
    groups: list[tuple[str, list[str]]] = []
    for path, fmt in pairs:
        stats = _stats(_load(path, fmt, args.plane_height))
        dataset = fmt if path is None else Path(path).name
        for name, s in stats.items():
            if name in objects:
                raise SystemExit(f"object {name!r} is in both {objects[name]['dataset']} and {dataset}: "
                                 f"analyze them in separate runs")
            objects[name] = {**s, "dataset": dataset, "format": fmt}
        groups.append((dataset, list(stats)))
    out = {"objects": objects, "config": {"dirs": args.dirs, "formats": formats, "plane_height": args.plane_height}}
    write_json(args.json, out, indent=1)
    if args.plot:
        plot_pds(objects, groups, args.plot)
    for name, s in objects.items():
        print(f"{s['dataset']:<14}{name:<18}PDS {s.get('pds_mean', float('nan')):.3f} m  "
              f"throws {s['throws']}  excluded {s['excluded']}")
    return 0


def plot_pds(objects: dict[str, dict], groups: list[tuple[str, list[str]]], path: Path) -> None:
    """Bar plot of mean PDS (+- std) per object, one colour per dataset (paper Fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(objects)), 3.8))
    positions = bar_positions(groups, objects)
    for i, (dataset, _) in enumerate(groups):
        mine = [(x, n) for x, n, d in positions if d == dataset]
        ax.bar([x for x, _ in mine], [objects[n]["pds_mean"] for _, n in mine],
               yerr=[objects[n]["pds_std"] for _, n in mine], color=f"C{i}", label=dataset, capsize=2)
    ax.set_xticks([x for x, _, _ in positions], [n for _, n, _ in positions], rotation=60, ha="right")
    ax.set_ylabel("mean PDS (m)")
    ax.set_title("Parabola deviation score per object")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bar_positions(groups: list[tuple[str, list[str]]], objects: dict[str, dict]) -> list[tuple[int, str, str]]:
    """(position, object, dataset) of each bar, with one empty slot between datasets."""
    out, x = [], 0
    for dataset, names in groups:
        for n in names:
            if objects[n]["throws"]:
                out.append((x, n, dataset))
                x += 1
        x += 1
    return out
