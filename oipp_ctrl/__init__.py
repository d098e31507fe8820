"""Control: the robot base, PID, MPC and hedging MPC, protocols, the closed loop, the runtime.

The public names below are imported on first use (``from oipp_ctrl import make_controller``),
so that the command line starts fast; docs/api.md shows them at work."""

from __future__ import annotations

from oipp_est.lazy import lazy_exports

_NAMES = {
    "make_predictor": "registry", "CLASSICAL_PREDICTORS": "registry", "LEARNED_PREDICTORS": "registry",
    "UnknownPredictorError": "registry", "UnknownControllerError": "registry",
    "make_controller": "registry", "register_predictor": "registry", "register_controller": "registry",
    "predictor_names": "registry", "controller_names": "registry",
    "load_protocol": "protocol", "robot_config": "protocol", "catch_config": "protocol",
    "controller_config": "protocol",
    "Robot": "robot", "RobotConfig": "robot",
    "PIDConfig": "pid", "PIDController": "pid", "paper_pid": "pid", "p_controller": "pid",
    "MPCConfig": "mpc", "MPCController": "mpc",
    "HedgeConfig": "hedge", "HedgeController": "hedge",
    "ControlInput": "interface", "Controller": "interface",
    "CatchConfig": "catching", "prepare_case": "catching", "predict_cases": "catching",
    "oracle_predictions": "catching", "handover_predictions": "catching", "trial_starts": "catching",
    "simulate_throw": "catching",
    "run_controller": "catching", "success_rates": "catching",
    "Catcher": "runtime", "CatcherConfig": "runtime", "Command": "runtime",
}
"""Public name -> the module (below this package) that defines it."""

__getattr__, __dir__, __all__ = lazy_exports(__name__, _NAMES)
