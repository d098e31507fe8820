"""Learned impact predictors (NAE, DPE, OIPP-NAE, OIPP-DPE, ablations, residual, the fusion):
models, training, checkpoints; see docs/learning.md.

The public names below are imported on first use (``from oipp_learn import load_predictor``),
so that importing the package does not load torch; docs/api.md shows them at work."""

from __future__ import annotations

from oipp_est.lazy import lazy_exports

_NAMES = {
    "TrainConfig": "train", "prepare_data": "train", "train_model": "train", "default_observe": "train",
    "LearnedPredictor": "predictor", "load_predictor": "predictor", "shipped_checkpoint": "predictor",
    "FusionPredictor": "fusion", "FUSION_NAME": "fusion", "RECOMMENDED": "fusion",
    "load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint",
    "MODEL_SPECS": "models", "build_model": "models", "ImpactNet": "models",
    "make_folds": "cv", "fold_split": "cv",
    "fast_predictor": "fast_rollout",
}
"""Public name -> the module (below this package) that defines it."""

__getattr__, __dir__, __all__ = lazy_exports(__name__, _NAMES)
