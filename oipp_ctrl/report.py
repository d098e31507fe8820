"""Catching results as a Table-I-like Markdown table, JSON and PNG plots (Agg backend).

JSON layout::

    {"radii": [0.05, ...],
     "results": {"<predictor>/<controller>": {"seen": {"0.05": sr, ...}, "unseen": {...}}},
     "bound": {"seen": {...}, "unseen": {...}},          # physical bound per radius
     "prediction_errors": {"<predictor>": {"point": m, "time": s}},  # mean over all ticks
     "details": {"<predictor>/<controller>": {"fallbacks": n, "solves": n, "mean_miss": m}},
     "timing": {...}}                                     # wall times: the only part that varies
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from oipp_est import outputs  # noqa: E402


def _cell(rates: dict, r: str) -> str:
    seen = rates.get("seen", {}).get(r)
    unseen = rates.get("unseen", {}).get(r)
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    return f"{fmt(seen)}/{fmt(unseen)}"


def markdown_table(result: dict, title: str = "") -> str:
    """Table I layout: one row per predictor and controller, seen/unseen success per radius."""
    radii = [f"{r:.2f}" for r in result["radii"]]
    lines = [f"**{title}**", ""] if title else []
    lines.append("| Method | Controller | " + " | ".join(f"r={r}" for r in radii) + " |")
    lines.append("| --- | --- | " + " | ".join("---" for _ in radii) + " |")
    for key, rates in result["results"].items():
        pred, ctrl = key.rsplit("/", 1)
        lines.append(f"| {pred} | {ctrl} | " + " | ".join(_cell(rates, r) for r in radii) + " |")
    lines.append("| physical bound | - | " + " | ".join(_cell(result["bound"], r) for r in radii) + " |")
    lines.append("")
    lines.append("Each cell: success rate on seen / unseen objects.")
    return "\n".join(lines) + "\n"


def radius_matrix(result: dict, radius: float) -> str:
    """One radius at a glance: a row per predictor, a column per controller, seen/unseen cells."""
    r = f"{radius:.2f}"
    if r not in {f"{x:.2f}" for x in result["radii"]}:
        raise ValueError(f"radius {radius} is not one of the table's radii {result['radii']}")
    preds, ctrls = split_keys(result["results"])
    lines = [f"Success at r = {r} m (seen/unseen; physical bound {_cell(result['bound'], r)}):", "",
             "| Method | " + " | ".join(ctrls) + " |", "| --- | " + " | ".join("---" for _ in ctrls) + " |"]
    for pred in preds:
        cells = [_cell(result["results"].get(f"{pred}/{c}", {}), r) for c in ctrls]
        lines.append(f"| {pred} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, payload: dict, default=None) -> None:
    """Write a result ``payload`` as indented JSON, atomically and stamped with its schema and the
    package version (:func:`oipp_est.outputs.write_json`)."""
    outputs.write_json(path, payload, default=default)


_LINESTYLES = ("-", "--", ":", "-.")
"""Line style per controller in the path plots (the colour is the predictor's)."""


def _styles(predictors: Sequence[str], pairs: Sequence[str]) -> tuple[dict, dict]:
    """A colour per predictor and a line style per controller of the ``pairs`` keys, in order."""
    cmap = plt.get_cmap("tab10" if len(predictors) <= 10 else "tab20")
    colours = {name: cmap(i % cmap.N) for i, name in enumerate(predictors)}
    ctrls = split_keys(pairs)[1]
    return colours, {c: _LINESTYLES[i % len(_LINESTYLES)] for i, c in enumerate(ctrls)}


def _legend(ax, colours: dict, styles: dict, extra: Sequence = ()) -> None:
    """One compact legend: a colour patch per predictor, a line style per controller, extras."""
    handles = [Line2D([], [], color=c, lw=3, label=name) for name, c in colours.items()]
    handles += [Line2D([], [], color="0.3", ls=ls, lw=1.5, label=f"controller {c}") for c, ls in styles.items()]
    ax.legend(handles=[*handles, *extra], fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))


def plot_success(result: dict, out: str | Path) -> None:
    """Success rate against basket radius, seen and unseen: a colour per predictor, a line style
    per controller, the physical bound as a thick grey line."""
    radii = np.asarray(result["radii"])
    colours, styles = _styles(split_keys(result["results"])[0], list(result["results"]))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, group in zip(axes, ("seen", "unseen"), strict=True):
        for key, rates in result["results"].items():
            if group in rates:
                pred, ctrl = key.rsplit("/", 1)
                ax.plot(radii, [rates[group][f"{r:.2f}"] for r in radii], marker="o", ms=4, color=colours[pred],
                        ls=styles[ctrl])
        if group in result["bound"]:
            ax.plot(radii, [result["bound"][group][f"{r:.2f}"] for r in radii], color="k", lw=3, alpha=0.35)
        ax.set_title(f"{group} objects")
        ax.set_xlabel("basket radius r (m)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    _legend(axes[1], colours, styles, [Line2D([], [], color="k", lw=3, alpha=0.35, label="physical bound")])
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def plot_paths(label: str, impact: np.ndarray, targets: dict[str, np.ndarray],
               paths: dict[str, np.ndarray], out: str | Path) -> None:
    """Base path against the impact estimates over time for one throw.

    Each predictor has one colour (its estimates as dots, its bases as lines), each
    controller one line style.

    Parameters
    ----------
    label : str
        Throw label for the title.
    impact : (2,) float
        True impact, m.
    targets : dict of (K, 2) float
        Per predictor: the estimate at each tick, m.
    paths : dict of (K + 1, 2) float
        Per ``predictor/controller``: base positions, m.
    """
    colours, styles = _styles(list(targets), list(paths))
    fig, ax = plt.subplots(figsize=(8, 6))
    for name, pts in targets.items():
        ax.scatter(pts[:, 0], pts[:, 1], s=5, alpha=0.4, color=colours[name])
    for key, path in paths.items():
        pred, ctrl = key.rsplit("/", 1)
        ax.plot(path[:, 0], path[:, 1], lw=1.4, color=colours.get(pred), ls=styles[ctrl])
        ax.plot(path[0, 0], path[0, 1], "ks", ms=4)
    star = ax.plot(impact[0], impact[1], "r*", ms=14, label="true impact")[0]
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"throw {label}: estimates (dots) and base paths (lines)")
    _legend(ax, colours, styles, [star])
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def paths_over_time(t: np.ndarray, impact: np.ndarray, targets: dict[str, np.ndarray],
                    paths: dict[str, np.ndarray], out: str | Path, t_impact: float) -> None:
    """Distance of the estimates (thin) and of the base (thick) to the true impact against time."""
    colours, styles = _styles(list(targets), list(paths))
    fig, ax = plt.subplots(figsize=(9, 4))
    for name, pts in targets.items():
        ax.plot(t, np.linalg.norm(pts - impact, axis=1), lw=0.7, alpha=0.5, color=colours[name])
    for key, path in paths.items():
        pred, ctrl = key.rsplit("/", 1)
        ax.plot(np.append(t, t[-1] + (t[1] - t[0] if t.size > 1 else 0.0)), np.linalg.norm(path - impact, axis=1),
                lw=1.6, color=colours.get(pred), ls=styles[ctrl])
    ax.axvline(t_impact, color="k", lw=0.8)
    ax.set_title("estimate error (thin) and base distance (thick) to the true impact")
    ax.set_xlabel("time after the first tick (s)")
    ax.set_ylabel("distance to the true impact (m)")
    ax.set_yscale("symlog", linthresh=0.05)
    ax.grid(alpha=0.3)
    _legend(ax, colours, styles)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def keys(predictors: Sequence[str], controllers: Sequence[str]) -> list[str]:
    """Result keys ``predictor/controller`` in table order."""
    return [f"{p}/{c}" for p in predictors for c in controllers]


def split_keys(pairs) -> tuple[list[str], list[str]]:
    """The predictors and the controllers of ``predictor/controller`` keys, each in first-seen order."""
    split = [key.rsplit("/", 1) for key in pairs]
    return list(dict.fromkeys(p for p, _ in split)), list(dict.fromkeys(c for _, c in split))
