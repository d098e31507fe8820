"""Catching results as a Table-I-like Markdown table, JSON and PNG plots (Agg backend).

JSON layout (issue 6)::

    {"radii": [0.05, ...],
     "results": {"<predictor>/<controller>": {"seen": {"0.05": sr, ...}, "unseen": {...}}},
     "bound": {"seen": {...}, "unseen": {...}},          # physical bound per radius
     "prediction_errors": {"<predictor>": {"point": m, "time": s}},  # mean over all ticks
     "details": {"<predictor>/<controller>": {"fallbacks": n, "solves": n, "mean_miss": m}},
     "timing": {...}}                                     # wall times: the only part that varies
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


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
    preds, ctrls = [], []
    for key in result["results"]:
        pred, ctrl = key.rsplit("/", 1)
        preds += [pred] if pred not in preds else []
        ctrls += [ctrl] if ctrl not in ctrls else []
    lines = [f"Success at r = {r} m (seen/unseen; physical bound {_cell(result['bound'], r)}):", "",
             "| Method | " + " | ".join(ctrls) + " |", "| --- | " + " | ".join("---" for _ in ctrls) + " |"]
    for pred in preds:
        cells = [_cell(result["results"].get(f"{pred}/{c}", {}), r) for c in ctrls]
        lines.append(f"| {pred} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, payload: dict) -> None:
    """Write ``payload`` as indented JSON (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")


def plot_success(result: dict, out: str | Path) -> None:
    """Success rate against basket radius, one line per predictor/controller, seen and unseen."""
    radii = np.asarray(result["radii"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, group in zip(axes, ("seen", "unseen"), strict=True):
        for key, rates in result["results"].items():
            if group in rates:
                ax.plot(radii, [rates[group][f"{r:.2f}"] for r in radii], marker="o", label=key)
        if group in result["bound"]:
            ax.plot(radii, [result["bound"][group][f"{r:.2f}"] for r in radii], "k--", label="physical bound")
        ax.set_title(f"{group} objects")
        ax.set_xlabel("basket radius r (m)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def plot_paths(label: str, impact: np.ndarray, targets: dict[str, np.ndarray],
               paths: dict[str, np.ndarray], out: str | Path) -> None:
    """Base path against the impact estimates over time for one throw.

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
    fig, ax = plt.subplots(figsize=(6, 6))
    for name, pts in targets.items():
        ax.scatter(pts[:, 0], pts[:, 1], s=6, alpha=0.5, label=f"{name} estimates")
    for key, path in paths.items():
        ax.plot(path[:, 0], path[:, 1], lw=1.5, label=f"base: {key}")
        ax.plot(path[0, 0], path[0, 1], "ks", ms=4)
    ax.plot(impact[0], impact[1], "r*", ms=14, label="true impact")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"throw {label}")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def paths_over_time(t: np.ndarray, impact: np.ndarray, targets: dict[str, np.ndarray],
                    paths: dict[str, np.ndarray], out: str | Path, t_impact: float) -> None:
    """Distance of the estimates and of the base to the true impact against time."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, pts in targets.items():
        ax.plot(t, np.linalg.norm(pts - impact, axis=1), "--", label=f"{name} estimate error")
    for key, path in paths.items():
        ax.plot(np.append(t, t[-1] + (t[1] - t[0] if t.size > 1 else 0.0)),
                np.linalg.norm(path - impact, axis=1), label=f"base: {key}")
    ax.axvline(t_impact, color="k", lw=0.8)
    ax.set_xlabel("time after the first tick (s)")
    ax.set_ylabel("distance to the true impact (m)")
    ax.set_yscale("symlog", linthresh=0.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def keys(predictors: Sequence[str], controllers: Sequence[str]) -> list[str]:
    """Result keys ``predictor/controller`` in table order."""
    return [f"{p}/{c}" for p in predictors for c in controllers]
