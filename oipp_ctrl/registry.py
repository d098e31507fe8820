"""Predictors and controllers by name: one registry for both.

A *predictor* is built by name with :func:`make_predictor`: the classical ones from a builder
registered here (``newton``, ``svr``, ``ekf-physics``, ``ekf-drift``), the learned ones (every model of
:mod:`oipp_learn.specs` and its aliases) from a checkpoint through
:func:`oipp_learn.predictor.load_predictor` (imported lazily, so that the classical stack needs
no torch). ``oracle`` is not a predictor: it is the catching code's truth.

A *controller* is built by name with :func:`make_controller` from the robot's limits and the
catching protocol's tables (its gains and weights: :mod:`oipp_ctrl.protocol`).

Adding one is a builder and one call::

    register_predictor("my-predictor", lambda *, train, val, seed, ekf: MyPredictor())
    register_controller("my-controller", lambda robot, protocol: MyController(robot))

after which every command (``--predictors my-predictor``, ``--controllers my-controller``),
the runtime and the catching table know the name (in this process and in the worker processes
it forks).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from oipp_ctrl.hedge import HedgeController
from oipp_ctrl.interface import Controller
from oipp_ctrl.mpc import MPCController
from oipp_ctrl.pid import PIDController
from oipp_ctrl.protocol import PROTOCOL_CONTROLLERS, controller_config
from oipp_ctrl.robot import RobotConfig
from oipp_est.ekf import EKFConfig
from oipp_est.types import Dataset, Predictor
from oipp_learn.specs import ALIASES, LEARNED_MODELS

PredictorBuilder = Callable[..., Predictor]
"""``build(*, train, val, seed, ekf) -> Predictor``: training and validation throws of the seen
objects (or None), the seed of the random parts and the filter of the observations."""

ControllerBuilder = Callable[[RobotConfig, dict], Controller]
"""``build(robot, protocol) -> Controller``: a fresh controller for the robot's limits with the
protocol's tables."""

PREDICTORS: dict[str, PredictorBuilder] = {}
"""Predictors built without a checkpoint, by name (see :func:`register_predictor`)."""

CONTROLLERS: dict[str, ControllerBuilder] = {}
"""Controllers by name (see :func:`register_controller`)."""

LEARNED_PREDICTORS = (*LEARNED_MODELS, *ALIASES)
"""Names of the learned predictors (loaded from checkpoints): every learned model and its aliases;
``"recommended"`` is ``"oipp-fusion"``, the predictor recommended for unseen objects."""


class UnknownPredictorError(ValueError):
    """A predictor name that is neither registered nor a learned model nor a checkpoint."""


class UnknownControllerError(ValueError):
    """A controller name that is not registered."""


def register_predictor(name: str, build: PredictorBuilder, *, replace: bool = False) -> None:
    """Make ``name`` a predictor built by ``build`` (a name taken already needs ``replace=True``)."""
    if not replace and (name in PREDICTORS or name in LEARNED_PREDICTORS):
        raise ValueError(f"predictor {name!r} is registered already (pass replace=True)")
    PREDICTORS[name] = build


def register_controller(name: str, build: ControllerBuilder, *, replace: bool = False) -> None:
    """Make ``name`` a controller built by ``build`` (a name taken already needs ``replace=True``)."""
    if not replace and name in CONTROLLERS:
        raise ValueError(f"controller {name!r} is registered already (pass replace=True)")
    CONTROLLERS[name] = build


def predictor_names() -> tuple[str, ...]:
    """Every predictor name: the registered ones, then the learned ones."""
    return (*PREDICTORS, *LEARNED_PREDICTORS)


def controller_names() -> tuple[str, ...]:
    """Every controller name, in registration order."""
    return tuple(CONTROLLERS)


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
        A registered name (``"newton"``, ``"svr"``, ``"ekf-physics"``, ...), a learned model's
        name or a checkpoint file. A checkpoint given for a learned model's name must hold that model.
    train : Dataset, optional
        Training throws of the seen objects; required by ``"svr"`` and ``"ekf-drift"``.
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
    if name in PREDICTORS and name not in checkpoints:
        if needs_training(name) and (train is None or not len(train)):
            raise ValueError(f"predictor {name!r} needs training throws (train=...)")
        return PREDICTORS[name](train=train, val=val, seed=seed, ekf=ekf or EKFConfig())
    if name not in LEARNED_PREDICTORS and name not in checkpoints and not Path(name).is_file():
        known = ", ".join(predictor_names())
        raise UnknownPredictorError(f"unknown predictor {name!r}; known: {known} (or pass a checkpoint NAME=PATH)")
    from oipp_learn.predictor import load_predictor

    target = ALIASES.get(name, name)
    path = checkpoints.get(name) or checkpoints.get(target)
    if path is None:
        return load_predictor(name)
    return load_predictor(path, expect_model=target if target in LEARNED_PREDICTORS else None)


def make_controller(name: str, robot: RobotConfig, protocol: dict) -> Controller:
    """A fresh controller by name (module level so worker processes can build it)."""
    try:
        build = CONTROLLERS[name]
    except KeyError:
        raise UnknownControllerError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}") from None
    return build(robot, protocol)


def check_controllers(names) -> None:
    """Raise :class:`UnknownControllerError` naming every name in ``names`` that is not registered."""
    bad = [c for c in names if c not in CONTROLLERS]
    if bad:
        raise UnknownControllerError(f"unknown controller(s) {bad}; choose from {', '.join(CONTROLLERS)}")


# -- the built-in ones ----------------------------------------------------------------------------
def _newton(*, train, val, seed, ekf):
    from oipp_est.baselines.newton import NewtonConfig, NewtonPredictor

    return NewtonPredictor(NewtonConfig(seed=seed))


def _physics(*, train, val, seed, ekf):
    from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor

    return PhysicsPredictor(PhysicsConfig(ekf=ekf))


def _drift(*, train, val, seed, ekf):
    from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor

    return PhysicsPredictor.with_side_drift(train, PhysicsConfig(ekf=ekf))


def _svr(*, train, val, seed, ekf):
    from oipp_est.baselines.svr import SVRConfig, SVRPredictor

    return SVRPredictor.fit(train, val, SVRConfig(seed=seed), ekf)


def _protocol_controller(name: str) -> ControllerBuilder:
    """The builder of a controller whose config is a section of the protocol."""
    cls = {"mpc": MPCController, "mpc-hedge": HedgeController}.get(name, PIDController)

    def build(robot: RobotConfig, protocol: dict) -> Controller:
        return cls(controller_config(name, protocol), robot, name)

    return build


register_predictor("newton", _newton)
register_predictor("svr", _svr)
register_predictor("ekf-physics", _physics)
register_predictor("ekf-drift", _drift)
for _name in PROTOCOL_CONTROLLERS:
    register_controller(_name, _protocol_controller(_name))
CLASSICAL_PREDICTORS = tuple(PREDICTORS)
"""Names of the built-in predictors built without a checkpoint."""
FITTED_PREDICTORS = ("svr", "ekf-drift")
"""Built-in predictors fitted on the seen objects' training throws (``train=``) when built."""


def needs_training(name: str) -> bool:
    """Whether the predictor ``name`` is fitted on training throws when built."""
    return name in FITTED_PREDICTORS
