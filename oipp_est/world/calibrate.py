"""Calibration of the simulator against the real recordings: a side-by-side table and overlays.

For each real object (``../shared/data/oipp-real``, loaded by :func:`oipp_est.data.loaders.load`
with throws that never cross the 0.63 m plane excluded), the table compares the simulated
object of the same name and the *nearest* simulated object (smallest distance over the four
statistics, each scaled by its spread over the real objects) on: mean PDS (paper Appendix A),
median vertical acceleration (median second difference of height, m/s^2), recording duration
(s) and horizontal travel (m) from first to last sample, and the timing-glitch rate, all
computed by :func:`oipp_est.data.analysis.object_stats` on both sides. It also checks that the
simulated PDS covers the real range with at least 5 objects above 0.25 m.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from oipp_est.data.analysis import object_stats
from oipp_est.data.formats import PAPER_PLANE_HEIGHT
from oipp_est.types import Dataset

FEATURES = ("pds_mean", "vertical_accel", "flight_time", "travel")
"""Statistics compared real vs simulated (ObjectStats field names)."""

PLANE_HEIGHT = PAPER_PLANE_HEIGHT
"""Catching plane used to exclude incomplete real throws, m."""

HIGH_PDS = 0.25
"""PDS above which an object counts as strongly non-parabolic, m."""


def load_real(real_dir: str | Path) -> tuple[Dataset, list[tuple[str, str]]]:
    """The real OIPP recordings (z up) and the excluded throws with reasons."""
    from oipp_est.data.loaders import load

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # exclusions are returned and reported
        result = load(real_dir, "oipp-csv", plane_height=PLANE_HEIGHT)
    return result.dataset, list(result.excluded)


def stats_by_object(ds: Dataset) -> dict[str, dict]:
    """Per-object statistics (ObjectStats as dicts) of a dataset."""
    return {name: object_stats(trs).as_dict() for name, trs in ds.by_object().items()}


def calibration_table(real: Dataset, sim: Dataset) -> dict:
    """Side-by-side statistics of real and simulated objects, nearest matches and coverage.

    Returns
    -------
    dict
        ``rows`` (one per real object: real stats, namesake sim stats or None, nearest sim
        object and its stats, distance), ``coverage`` (PDS ranges, count above 0.25 m, pass
        flag), ``glitch_rate`` (mean real and simulated).
    """
    real_stats = stats_by_object(real)
    sim_stats = stats_by_object(sim)
    scale = np.array([np.std([s[f] for s in real_stats.values()]) for f in FEATURES])
    scale = np.where(scale > 0, scale, 1.0)
    sim_names = list(sim_stats)
    sim_feat = np.array([[sim_stats[n][f] for f in FEATURES] for n in sim_names])
    rows = []
    for name, rs in real_stats.items():
        dist = np.linalg.norm((sim_feat - np.array([rs[f] for f in FEATURES])) / scale, axis=1)
        best = int(np.argmin(dist))
        rows.append({
            "real": name,
            "real_stats": rs,
            "namesake_stats": sim_stats.get(name),
            "namesake_distance": float(dist[sim_names.index(name)]) if name in sim_stats else None,
            "nearest": sim_names[best],
            "nearest_stats": sim_stats[sim_names[best]],
            "nearest_distance": float(dist[best]),
        })
    real_pds = [s["pds_mean"] for s in real_stats.values()]
    sim_pds = [s["pds_mean"] for s in sim_stats.values()]
    high = int(np.sum(np.array(sim_pds) > HIGH_PDS))
    coverage = {
        "real_pds_range": [min(real_pds), max(real_pds)],
        "sim_pds_range": [min(sim_pds), max(sim_pds)],
        "sim_objects_above_0.25": high,
        "covers_real_range": bool(min(sim_pds) <= min(real_pds) and max(sim_pds) >= max(real_pds) and high >= 5),
    }
    glitch = {"real_mean": float(np.mean([s["glitch_rate"] for s in real_stats.values()])),
              "sim_mean": float(np.mean([s["glitch_rate"] for s in sim_stats.values()]))}
    return {"features": list(FEATURES), "scale": scale.tolist(), "rows": rows, "coverage": coverage,
            "glitch_rate": glitch, "sim_stats": sim_stats}


def format_table(table: dict) -> str:
    """The calibration table as fixed-width text (real / namesake sim / nearest sim)."""
    titles = ("PDS m", "az m/s2", "duration s", "travel m", "glitch")
    head = f"{'real object':<16}" + "".join(f"{t:^14}" for t in titles) + "  nearest sim"
    lines = [head, f"{'':<16}" + "   real / sim" * 5]
    for row in table["rows"]:
        r, s = row["real_stats"], row["namesake_stats"] or {}
        cells = "".join(f"{r[f]:>7.3f}/{s.get(f, float('nan')):<6.3f}" for f in (*FEATURES, "glitch_rate"))
        lines.append(f"{row['real']:<16}{cells}  {row['nearest']} (d={row['nearest_distance']:.2f})")
    cov = table["coverage"]
    lines.append(f"PDS range real {cov['real_pds_range'][0]:.3f}-{cov['real_pds_range'][1]:.3f} m, "
                 f"sim {cov['sim_pds_range'][0]:.3f}-{cov['sim_pds_range'][1]:.3f} m, "
                 f"{cov['sim_objects_above_0.25']} sim objects above 0.25 m, covers: {cov['covers_real_range']}")
    g = table["glitch_rate"]
    lines.append(f"glitch rate real {g['real_mean']:.3f}, sim {g['sim_mean']:.3f}")
    return "\n".join(lines)


def overlay_plots(real: Dataset, sim: Dataset, out_dir: str | Path, per_object: int = 10) -> list[Path]:
    """PNG overlays of real and simulated flights: height vs horizontal travel, one panel per
    real object with its namesake simulated object (first ``per_object`` throws of each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    real_by, sim_by = real.by_object(), sim.by_object()
    names = [n for n in real_by if n in sim_by]
    cols = 4
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        for trs, colour, label in ((real_by[name], "tab:blue", "real"), (sim_by[name], "tab:red", "sim")):
            for i, tr in enumerate(trs[:per_object]):
                travel = np.linalg.norm(tr.p[:, :2] - tr.p[0, :2], axis=1)
                ax.plot(travel, tr.p[:, 2], color=colour, alpha=0.5, lw=0.8, label=label if i == 0 else None)
        ax.axhline(PLANE_HEIGHT, color="k", lw=0.5, ls="--")
        ax.set_title(name)
        ax.set_xlabel("horizontal travel (m)")
        ax.set_ylabel("height (m)")
        ax.legend(loc="lower left", fontsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    path = out / "calibration_overlay.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]
