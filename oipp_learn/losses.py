"""Training objectives: L_NAE and L_DPE of the paper (Sec. III-C), the NAE baseline's, the residual's.

All state terms compare **normalised** 9-D states (channel-wise standardisation of
:class:`oipp_learn.windows.Normalizer`, so metres, m/s and m/s^2 weigh alike), the impact
term compares impact points divided by their per-axis training standard deviation. Each
squared-norm term is averaged over its time steps, then over the batch, as in the paper:

.. math::

    \\mathcal{L}_{TF} = \\tfrac{1}{T+1}\\sum_{i=1}^{T+1} \\lVert s_{t-T+i} - \\hat s_{t-T+i}\\rVert^2,\\quad
    \\mathcal{L}_{R} = \\tfrac{1}{T+1}\\sum_{i=0}^{T} \\lVert s_{t-T+i} - D(E(s_{t-T+i}))\\rVert^2,

.. math::

    \\mathcal{L}_{A} = \\tfrac{1}{K-1}\\sum_{i=2}^{K} \\lVert s_{t+i} - \\hat s_{t+i}\\rVert^2,\\quad
    \\mathcal{L}_{I} = \\lVert p_{imp} - \\hat p_{imp}\\rVert^2 .

Open choices (documented deviations): windows with K = 1 have no alignment term (the paper's
1/(K-1) is undefined) and the batch mean of L_A runs over windows with K >= 2; when a
predicted path has not crossed the plane by step K, its impact term uses the predicted
position at step K projected on the plane; DPE-type models add
``tti_weight * ((tau - tau_hat) / sigma_tau)^2`` for their time-to-impact output.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oipp_learn.models import ImpactNet
from oipp_learn.windows import WindowBatch


@dataclass(frozen=True)
class LossConfig:
    """Weights and horizons of the objectives."""

    nae_horizon: int = 40
    """Fixed prediction horizon of the NAE baseline's autoregressive loss, steps (1/120 s)."""
    tti_weight: float = 1.0
    """Weight of the time-to-impact term of DPE-type models (deviation: the paper has no such head)."""


@dataclass(frozen=True)
class TorchBatch:
    """A :class:`WindowBatch` as tensors (same fields and shapes)."""

    hist: torch.Tensor
    future: torch.Tensor
    valid: torch.Tensor
    k: torch.Tensor
    impact: torch.Tensor
    tti: torch.Tensor
    plane: torch.Tensor

    @classmethod
    def of(cls, b: WindowBatch) -> TorchBatch:
        """Convert (no copy where the dtype already fits)."""
        return cls(
            hist=torch.from_numpy(b.hist),
            future=torch.from_numpy(b.future),
            valid=torch.from_numpy(b.valid),
            k=torch.from_numpy(b.k),
            impact=torch.from_numpy(b.impact),
            tti=torch.from_numpy(b.tti),
            plane=torch.from_numpy(b.plane),
        )


def sequence_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Batch mean of the per-window time mean of squared norms, ``(B, L, n)`` pairs -> scalar."""
    return ((pred - target) ** 2).sum(dim=-1).mean(dim=1).mean()


def masked_sequence_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """:func:`sequence_loss` over the masked steps only.

    Parameters
    ----------
    pred, target : (B, F, n)
    mask : (B, F) bool
        Steps that count; padded steps contribute nothing.

    Returns
    -------
    Scalar: mean over windows with at least one step of (sum of masked squared norms / count);
    zero when no window has a step.
    """
    m = mask.to(pred.dtype)
    sq = ((pred - target) ** 2).sum(dim=-1) * m  # (B, F)
    count = m.sum(dim=1)  # (B,)
    has = count > 0
    if not bool(has.any()):
        return pred.sum() * 0.0
    return (sq.sum(dim=1)[has] / count[has]).mean()


def plane_crossing(path: torch.Tensor, plane: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """First descending crossing of each path with its plane, linearly interpolated.

    Parameters
    ----------
    path : (B, M, 3)
        Positions; index 0 is the last observed position, index i the prediction i steps on.
    plane : (B,)
        Plane heights in the same frame.

    Returns
    -------
    point : (B, 3)
        Crossing points (z = plane); where there is no crossing, the last path point with z set
        to the plane.
    steps : (B,)
        Fractional steps from index 0 to the crossing (M - 1 where there is none).
    found : (B,) bool
        Whether the path crosses. A path that starts at or below the plane and descends has
        crossed at its start (point = start, steps = 0: the filtered state of the last sample
        before the impact can lie just below the plane). The crossing index is found without
        gradient; the interpolation is differentiable in the positions.
    """
    z = path[..., 2]  # (B, M)
    hz = plane[:, None]
    cross = (z[:, :-1] > hz) & (z[:, 1:] <= hz) & (z[:, 1:] < z[:, :-1])  # (B, M-1)
    # a descending path that starts at or below the plane has just crossed it: the impact is its start
    started = (z[:, 0] <= plane) & (z[:, 1] < z[:, 0])  # (B,)
    found = cross.any(dim=1) | started
    last = torch.full_like(found, path.shape[1] - 1, dtype=torch.long)
    j = torch.where(found, cross.to(torch.int8).argmax(dim=1) + 1, last)  # (B,)
    j = torch.where(started, torch.ones_like(j), j)
    rows = torch.arange(path.shape[0])
    p0, p1 = path[rows, j - 1], path[rows, j]  # (B, 3)
    denom = torch.where(found & ~started, p0[:, 2] - p1[:, 2], torch.ones_like(plane))
    w = torch.where(found, (p0[:, 2] - plane) / denom, torch.ones_like(plane))  # (B,)
    w = torch.where(started, torch.zeros_like(w), w)
    point = p0 + w[:, None] * (p1 - p0)
    point = torch.cat([point[:, :2], plane[:, None]], dim=1)
    steps = (j - 1).to(path.dtype) + w
    return point, steps, found


def rollout_impact(pred: torch.Tensor, b: TorchBatch) -> torch.Tensor:
    """Differentiable impact point ``(B, 3)`` of predicted raw paths ``pred (B, F, 9)``.

    Paths that do not cross by step F fall back to the predicted position at the true step K.
    """
    start = torch.zeros(pred.shape[0], 1, 3, dtype=pred.dtype)
    path = torch.cat([start, pred[..., :3]], dim=1)  # (B, F+1, 3)
    point, _, found = plane_crossing(path, b.plane)
    at_k = pred[torch.arange(pred.shape[0]), (b.k - 1).clamp(0, pred.shape[1] - 1), :3]
    at_k = torch.cat([at_k[:, :2], b.plane[:, None]], dim=1)
    return torch.where(found[:, None], point, at_k)


def impact_loss(model: ImpactNet, point: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Batch mean of the squared impact error in units of the training std."""
    return (((point - target) / model.impact_std) ** 2).sum(dim=1).mean()


def compute_loss(model: ImpactNet, b: TorchBatch, cfg: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The training objective of ``model``'s type and its terms (floats, for logging).

    - ``nae`` (Yu et al.): teacher forcing + reconstruction + autoregressive over a fixed
      horizon of ``nae_horizon`` steps (wherever the recording has them).
    - ``oipp-nae``: L_NAE = teacher forcing + reconstruction + alignment (steps 2..K) + impact.
    - ``dpe``: L_DPE = reconstruction + impact (+ the time-to-impact term).
    - ``residual``: IPE = alignment over steps 1..K + impact.
    """
    head = model.spec.head
    parts: dict[str, torch.Tensor] = {}
    target = model.norm(b.future)  # (B, F, 9)
    if head == "residual":
        steps = int(b.k.max())
        pred = model.rollout(b.hist, steps)  # (B, K, 9)
        idx = torch.arange(steps)[None, :]
        mask = (idx < b.k[:, None]) & b.valid[:, :steps]
        parts["align"] = masked_sequence_loss(model.norm(pred), target[:, :steps], mask)
        parts["impact"] = impact_loss(model, rollout_impact(pred, b), b.impact)
    else:
        parts["recon"] = sequence_loss(model.reconstruct(b.hist), model.norm(b.hist))
        out, state = model.history_pass(b.hist)
        if head == "dpe":
            y = model.impact_head(out[:, -1, :])  # (B, 4)
            z_imp = (b.impact - model.impact_mean) / model.impact_std
            parts["impact"] = ((y[:, :3] - z_imp) ** 2).sum(dim=1).mean()
            z_tti = (b.tti - model.tti_stats[0]) / model.tti_stats[1]
            parts["tti"] = cfg.tti_weight * ((y[:, 3] - z_tti) ** 2).mean()
        else:
            tf_target = torch.cat([model.norm(b.hist[:, 1:]), target[:, :1]], dim=1)  # s_{t-T+1..t+1}
            parts["teacher"] = sequence_loss(model.decoder(out), tf_target)
            if head == "nae":
                steps = min(cfg.nae_horizon, b.future.shape[1])
                pred = model.rollout_from(out, state, steps)
                parts["autoreg"] = masked_sequence_loss(model.norm(pred), target[:, :steps], b.valid[:, :steps])
            else:
                steps = int(b.k.max())
                pred = model.rollout_from(out, state, steps)  # (B, K, 9)
                idx = torch.arange(steps)[None, :]
                mask = (idx >= 1) & (idx < b.k[:, None]) & b.valid[:, :steps]
                parts["align"] = masked_sequence_loss(model.norm(pred), target[:, :steps], mask)
                parts["impact"] = impact_loss(model, rollout_impact(pred, b), b.impact)
    total = sum(parts.values())
    return total, {name: float(v.detach()) for name, v in parts.items()}
