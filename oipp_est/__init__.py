"""Estimation: data, the world simulator, the EKF, the classical predictors, calibration, adaptation, metrics.

The public names below are imported on first use (``from oipp_est import load, observe_many``),
so that importing the package stays cheap; docs/api.md shows them at work."""

from __future__ import annotations

from oipp_est.lazy import lazy_exports

_NAMES = {
    "Trajectory": "types", "Dataset": "types", "Observation": "types", "ImpactEstimate": "types",
    "ImpactBatch": "types", "Predictor": "types", "Split": "types", "DataError": "types", "CheckpointError": "types",
    "Query": "types",
    "load": "data.loaders", "LoadResult": "data.loaders",
    "FORMATS": "data.formats", "FormatProfile": "data.formats", "format_profile": "data.formats",
    "plane_height": "data.formats", "ekf_config": "data.formats",
    "make_split": "data.split", "describe_split": "data.split", "augment": "data.split", "subset": "data.split",
    "save_dataset": "data.store", "load_dataset": "data.store",
    "EKFConfig": "ekf", "observe": "ekf", "observe_many": "ekf", "run_filter": "ekf", "refilter": "ekf",
    "OnlineEKF": "ekf_online",
    "NewtonConfig": "baselines.newton", "NewtonPredictor": "baselines.newton",
    "SVRConfig": "baselines.svr", "SVRPredictor": "baselines.svr",
    "PhysicsConfig": "baselines.physics", "PhysicsPredictor": "baselines.physics",
    "ErrorModel": "calibration", "fit_error_model": "calibration", "coverage": "calibration",
    "CalibratedPredictor": "calibration", "gaussian_nll": "calibration", "physics_leads": "calibration",
    "AdaptationPrior": "adaptation", "ObjectMemory": "adaptation", "fit_adaptation_prior": "adaptation",
    "track_frame": "drift", "track_errors": "adaptation",
    "query_residuals": "forecast", "ForecastResidualOnline": "forecast",
    "EvalConfig": "evaluation", "evaluate": "evaluation", "build_queries": "evaluation",
    "trajectory_impact": "impact",
    "online_form": "online", "OnlinePredictor": "online",
    "load_builtin": "world.builtin", "generate": "world.builtin",
}
"""Public name -> the module (below this package) that defines it."""

__getattr__, __dir__, __all__ = lazy_exports(__name__, _NAMES)
