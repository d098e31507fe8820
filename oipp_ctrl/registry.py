"""Predictors by name: the classical ones built here, learned ones loaded from checkpoints.

``make_predictor("newton" | "svr" | "ekf-physics", ...)`` builds a classical predictor;
any other name is handed to :func:`oipp_learn.predictor.load_predictor` (imported lazily,
so that the classical stack needs no torch), with ``checkpoints[name]`` as the path when
given. The control engineer's ``"oracle"`` lives in the catching code (it needs truth).
"""

from __future__ import annotations

from pathlib import Path

from oipp_est.baselines.newton import NewtonConfig, NewtonPredictor
from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor
from oipp_est.baselines.svr import SVRConfig, SVRPredictor
from oipp_est.ekf import EKFConfig
from oipp_est.types import Dataset, Predictor

CLASSICAL_PREDICTORS = ("newton", "svr", "ekf-physics")
"""Names of the predictors built without a checkpoint."""

LEARNED_PREDICTORS = ("nae", "dpe", "oipp-nae", "oipp-dpe", "oipp-nae-fc", "oipp-nae-tr", "residual", "oipp-fusion",
                      "recommended")
"""Names of the shipped learned models (loaded by ``oipp_learn.predictor.load_predictor``);
``"recommended"`` is the alias of ``"oipp-fusion"``, the predictor recommended for unseen objects."""

ALIASES = {"recommended": "oipp-fusion"}
"""Predictor names that stand for another one."""


class UnknownPredictorError(ValueError):
    """A predictor name that is neither classical nor a loadable checkpoint."""


def make_predictor(
    name: str,
    *,
    train: Dataset | None = None,
    checkpoints: dict[str, str] | None = None,
    seed: int = 0,
    val: Dataset | None = None,
    ekf: EKFConfig | None = None,
) -> Predictor:
    """Build the predictor called ``name``.

    Parameters
    ----------
    name : str
        ``"newton"``, ``"svr"``, ``"ekf-physics"``, a learned model's name or a checkpoint file.
        A checkpoint given for a learned model's name must hold that model.
    train : Dataset, optional
        Training throws of the seen objects; required by ``"svr"``.
    checkpoints : dict of str to str, optional
        Checkpoint path per learned predictor name (default: the shipped one).
    seed : int
        Seed of the random parts (RANSAC draws, SVR subsampling).
    val : Dataset, optional
        Validation throws for the SVR grid search.
    ekf : EKFConfig, optional
        Filter of the classical predictors (default ``EKFConfig()``, the "real" preset).
    """
    checkpoints = checkpoints or {}
    if name == "newton":
        return NewtonPredictor(NewtonConfig(seed=seed))
    if name == "ekf-physics":
        return PhysicsPredictor(PhysicsConfig(ekf=ekf or EKFConfig()))
    if name == "svr":
        if train is None or not len(train):
            raise ValueError("predictor 'svr' needs training throws (train=...)")
        return SVRPredictor.fit(train, val, SVRConfig(seed=seed), ekf)
    if name not in LEARNED_PREDICTORS and name not in checkpoints and not Path(name).is_file():
        known = ", ".join(CLASSICAL_PREDICTORS + LEARNED_PREDICTORS)
        raise UnknownPredictorError(f"unknown predictor {name!r}; known: {known} (or pass a checkpoint NAME=PATH)")
    from oipp_learn.predictor import load_predictor

    target = ALIASES.get(name, name)
    path = checkpoints.get(name) or checkpoints.get(target)
    if path is None:
        return load_predictor(name)
    return load_predictor(path, expect_model=target if target in LEARNED_PREDICTORS else None)
