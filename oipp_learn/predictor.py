"""A trained checkpoint as an ``oipp_est.types.Predictor``, and :func:`load_predictor`.

``predict_many`` answers all queries in one batched model pass (queries are stacked into
``(B, L, 9)`` histories; very large batches are cut into chunks of ``chunk`` windows only to
bound memory). Rollout models (NAE, OIPP-NAE and ablations, residual) roll every path forward
together until all have crossed the plane or ``max_future`` steps have passed; the impact is
the interpolated first descending crossing and the time to impact is the fractional number of
steps to it times DT. A path that never crosses within ``max_future`` steps is answered with
its last point projected on the plane and ``max_future * DT`` as time to impact. DPE-type
models give the impact point and the time to impact from their direct head (the time head
is a documented deviation from the paper); they are trained for one plane height and refuse
another.

Queries with fewer than ``history`` samples are left-padded by repeating their first sample.

Every model reads the states of the filter its training states came from: the checkpoint's
stored ``filter_config`` (``oipp_learn.checkpoint.filter_config_of``; the ``sim`` preset that
``oipp_learn.train.default_observe`` picks for simulated throws, for the shipped models), which
:func:`load_predictor` hands to the predictor as its ``filter_config``. Queries whose
observation was made with another filter configuration (``Observation.filter_config``, e.g. a
real recording filtered with the ``real`` preset and asked of a shipped model) are filtered
again with the predictor's own first, once per observation, so that a model always reads the
kind of states it was trained on.
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from oipp_est.ekf import EKFConfig, refilter
from oipp_est.types import DT, CheckpointError, ImpactBatch, ImpactEstimate, Observation, Query
from oipp_learn.checkpoint import filter_config_of, load_checkpoint, model_from_payload
from oipp_learn.losses import plane_crossing
from oipp_learn.models import MODEL_SPECS, ImpactNet
from oipp_learn.windows import WindowConfig, history_from_states

PLANE_TOLERANCE = 1e-6
"""Largest difference between the asked and the trained plane height of a DPE-type model, m."""


@torch.inference_mode()
def predict_windows(
    model: ImpactNet, hist: np.ndarray, plane: np.ndarray, max_future: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Batched prediction in the window frame.

    Parameters
    ----------
    model : ImpactNet
    hist : (B, L, 9) float
        Relative histories (positions relative to the last sample).
    plane : (B,) float
        Plane heights relative to the last sample, m.
    max_future : int
        Longest rollout, steps.

    Returns
    -------
    points : (B, 3)
        Relative impact points, m.
    tti : (B,)
        Times to impact, s.
    paths : (B, M, 3) or None
        Rolled-out relative positions from the last sample (index 0) on (rollout models).
    """
    h = torch.as_tensor(hist, dtype=torch.float32)
    pl = torch.as_tensor(plane, dtype=torch.float32)
    if model.spec.kind == "direct":
        point, tti = model.direct(h)
        return point.double().numpy(), tti.double().numpy(), None
    pred = model.rollout(h, max_future, plane=pl)  # (B, M, 9)
    path = torch.cat([torch.zeros(h.shape[0], 1, 3), pred[..., :3]], dim=1)  # (B, M+1, 3)
    point, steps, _ = plane_crossing(path, pl)
    return point.double().numpy(), (steps.double() * DT).numpy(), path.double().numpy()


class LearnedPredictor:
    """A trained model behind the ``Predictor`` protocol.

    Parameters
    ----------
    model : ImpactNet
        Trained network (eval mode).
    window : WindowConfig
        The geometry it was trained with (history length, plane height, longest rollout).
    name : str
        Predictor name (defaults to the model name).
    chunk : int
        Most windows per model call (memory bound only), count.
    rollout_chunk : int
        Most windows per rollout call, count: smaller chunks of queries sorted by height stop
        their rollouts earlier (measured on the simulator's catching queries: see docs/performance.md).
    filter_config : EKFConfig, optional
        The filter of the training states (a checkpoint's stored one; default ``EKFConfig()``):
        observations of another filter are filtered again with it.
    """

    def __init__(self, model: ImpactNet, window: WindowConfig, name: str | None = None, chunk: int = 8192,
                 rollout_chunk: int = 1024, filter_config: EKFConfig | None = None) -> None:
        self.model = model.eval()
        self.window = window
        self.name = name or model.spec.name
        self.chunk = int(chunk)
        self.rollout_chunk = int(rollout_chunk)
        self.filter_config = EKFConfig() if filter_config is None else filter_config

    def _own_states(self, queries: Sequence[Query]) -> list[Query]:
        """Queries whose observations come from another filter, re-filtered with the training one."""
        foreign = {id(obs): obs for obs, _ in queries
                   if obs.filter_config is not None and obs.filter_config != self.filter_config}
        if not foreign:
            return list(queries)
        redone = dict(zip(foreign, refilter(list(foreign.values()), self.filter_config), strict=True))
        return [(redone.get(id(obs), obs), end) for obs, end in queries]

    def _check_plane(self, plane_height: float) -> None:
        if self.model.spec.kind == "direct" and abs(plane_height - self.window.plane_height) > PLANE_TOLERANCE:
            raise ValueError(
                f"{self.name} is a direct (DPE-type) predictor trained for a plane at "
                f"{self.window.plane_height} m; it cannot answer for {plane_height} m"
            )

    def _stack(self, queries: Sequence[Query]) -> tuple[np.ndarray, np.ndarray]:
        L = self.window.history
        hist = np.stack([history_from_states(np.asarray(obs.states), end, L) for obs, end in queries])  # (B, L, 9)
        origin = np.stack([np.asarray(obs.states[end, :3], dtype=float) for obs, end in queries])  # (B, 3)
        return hist, origin

    def _run(self, queries: Sequence[Query], plane_height: float) -> tuple[np.ndarray, np.ndarray, list]:
        """Points (B, 3), times to impact (B,) and the per-chunk paths, in the queries' order.

        A rollout runs until every path of its chunk is below the plane, so the queries are
        processed in chunks of ``rollout_chunk`` sorted by height above the plane: a chunk of
        late ticks stops after a few steps instead of waiting for the earliest tick of the batch
        (results are per row and do not depend on the order). The per-chunk paths follow the
        sorted order; only :meth:`predict` (one query) reads them.
        """
        self._check_plane(plane_height)
        hist, origin = self._stack(self._own_states(queries))
        rollout = self.model.spec.kind != "direct"
        order = np.argsort(origin[:, 2], kind="stable") if rollout else np.arange(len(queries))
        size = min(self.chunk, self.rollout_chunk) if rollout else self.chunk
        points, tti, paths = np.empty((len(queries), 3)), np.empty(len(queries)), []
        for lo in range(0, len(queries), size):
            idx = order[lo : lo + size]
            plane = plane_height - origin[idx, 2]
            p, t, path = predict_windows(self.model, hist[idx], plane, self.window.max_future)
            points[idx] = p + origin[idx]
            tti[idx] = t
            paths.append(None if path is None else path + origin[idx, None, :])
        return points, tti, paths

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Impact estimates of all queries in one batched pass (see the module docstring)."""
        if len(queries) == 0:
            return ImpactBatch(np.zeros((0, 3)), np.zeros(0))
        points, tti, _ = self._run(queries, plane_height)
        points[:, 2] = plane_height
        return ImpactBatch(points, tti)

    def online(self):
        """The online form: the batch-1 fast path (``oipp_learn.fast_rollout``) over the growing history."""
        from oipp_est.online import HistoryOnline
        from oipp_learn.fast_rollout import fast_predictor

        return HistoryOnline(fast_predictor(self), self.filter_config)

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """One estimate; rollout models also return the predicted path up to the crossing."""
        points, tti, paths = self._run([(obs, end)], plane_height)
        point = points[0].copy()
        point[2] = plane_height
        path = None
        if paths[0] is not None:
            steps = int(np.ceil(tti[0] / DT))
            path = paths[0][0, : steps + 1]
        return ImpactEstimate(point, float(tti[0]), path)


def shipped_checkpoint(name: str) -> Path:
    """Path of the shipped checkpoint of model ``name`` (``oipp_learn/checkpoints/<name>.pt``)."""
    ref = resources.files("oipp_learn").joinpath("checkpoints", f"{name}.pt")
    path = Path(str(ref))
    if not path.is_file():
        raise CheckpointError(f"no shipped checkpoint for model {name!r} (looked for {path})")
    return path


def load_predictor(name_or_path: str, expect_model: str | None = None):
    """A learned predictor from a shipped model name or a checkpoint file path.

    Names: ``"nae"``, ``"dpe"``, ``"oipp-nae"``, ``"oipp-dpe"``, ``"oipp-nae-fc"``,
    ``"oipp-nae-tr"``, ``"residual"`` and ``"oipp-fusion"`` (alias ``"recommended"``; weights
    trained with the ``cpu`` config on the built-in simulated dataset, loaded without network).
    Anything else is read as a path; with ``expect_model`` the file must hold that model
    (``"recommended"`` expects ``"oipp-fusion"``). A fusion checkpoint gives a
    :class:`oipp_learn.fusion.FusionPredictor`, any other a :class:`LearnedPredictor`; either
    filters with the checkpoint's stored filter config (its ``filter_config``).
    """
    from oipp_learn.fusion import FUSION_NAME, RECOMMENDED, load_fusion

    name_or_path = FUSION_NAME if name_or_path == RECOMMENDED else name_or_path
    expect_model = FUSION_NAME if expect_model == RECOMMENDED else expect_model
    if name_or_path in MODEL_SPECS or name_or_path == FUSION_NAME:
        path = shipped_checkpoint(name_or_path)
        expect_model = name_or_path
    else:
        path = Path(name_or_path)
        if not path.exists():
            known = sorted([*MODEL_SPECS, FUSION_NAME, RECOMMENDED])
            raise CheckpointError(f"{name_or_path!r} is neither a known model {known} nor a file")
    model, window, payload = load_checkpoint(path, expect_model=expect_model)
    config = filter_config_of(payload, path)
    net = LearnedPredictor(model, window, filter_config=config)
    if payload["model"] == FUSION_NAME:
        late = payload.get("fusion_late")
        late = None if late is None else LearnedPredictor(*model_from_payload(late, path), filter_config=config)
        return load_fusion(path, payload, net, late)
    return net
