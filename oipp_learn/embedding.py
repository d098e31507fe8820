"""t-SNE of OAE embeddings of early-stage windows (paper Fig. 5).

The embedding of a window is the encoder output :math:`e_t` at its last history sample
(``(H,)``; for the FC encoders of NAE / DPE that is tanh(FC(s_t)), for the OAE the LSTM
encoder's output after the whole history). The *early stage* of a throw is its first five
windows (ends at samples L-1 .. L+3), as in the paper. The points are the test throws of the
seen objects and all throws of the unseen objects; the 2-D map is scikit-learn's t-SNE.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from oipp_est.types import Observation, Trajectory
from oipp_learn.models import ImpactNet
from oipp_learn.windows import history_from_states


@dataclass(frozen=True)
class TSNEConfig:
    """t-SNE settings."""

    early_windows: int = 5
    """Windows per throw from its start (the paper's early stage), count."""
    perplexity: float = 30.0
    """t-SNE perplexity."""
    seed: int = 0
    """Seed of the t-SNE initialisation."""


@torch.inference_mode()
def early_embeddings(
    model: ImpactNet, observations: Sequence[Observation], history: int, n_windows: int
) -> tuple[np.ndarray, np.ndarray]:
    """Encoder outputs of the first ``n_windows`` windows of each throw.

    Returns
    -------
    emb : (M, H) float
        Embeddings.
    throw : (M,) int
        Index of the observation each row comes from.
    """
    hist, owner = [], []
    for i, obs in enumerate(observations):
        last = min(history - 1 + n_windows, obs.states.shape[0])
        for end in range(history - 1, last):
            hist.append(history_from_states(np.asarray(obs.states), end, history))
            owner.append(i)
    h = torch.as_tensor(np.stack(hist))  # (M, L, 9)
    emb = model.embed(h)[:, -1, :]  # (M, H)
    return emb.double().numpy(), np.asarray(owner)


def plot_tsne(
    model: ImpactNet,
    observations: Sequence[Observation],
    trajectories: Sequence[Trajectory],
    unseen: Sequence[str],
    history: int,
    out: str | Path,
    config: TSNEConfig | None = None,
) -> np.ndarray:
    """Write the t-SNE PNG; return the 2-D points ``(M, 2)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    cfg = config or TSNEConfig()
    emb, owner = early_embeddings(model, observations, history, cfg.early_windows)
    perplexity = min(cfg.perplexity, max(2.0, (emb.shape[0] - 1) / 3))
    xy = TSNE(2, perplexity=perplexity, random_state=cfg.seed, init="pca").fit_transform(emb)
    names = np.array([trajectories[i].object_name for i in owner])
    fig, ax = plt.subplots(figsize=(8, 7))
    cmap = plt.get_cmap("tab20")
    for j, obj in enumerate(dict.fromkeys(names)):
        sel = names == obj
        marker, tag = ("x", " (unseen)") if obj in unseen else ("o", "")
        ax.scatter(xy[sel, 0], xy[sel, 1], s=10, marker=marker, color=cmap(j % 20), label=obj + tag)
    ax.set(title=f"t-SNE of {model.spec.name} embeddings, first {cfg.early_windows} windows per throw",
           xlabel="t-SNE 1", ylabel="t-SNE 2")
    ax.legend(fontsize=7, markerscale=2, loc="best", ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return xy
