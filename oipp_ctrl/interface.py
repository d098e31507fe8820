"""What a catching controller sees each tick, and the protocol every controller follows.

Controllers are vectorised over a batch of B trials of the same throw: the closed loop
(:mod:`oipp_ctrl.catching`) calls ``reset(B)`` once per batch and ``command(inp)`` once per
120 Hz tick, and feeds the returned velocity commands to :class:`oipp_ctrl.robot.Robot`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ControlInput:
    """One tick's input to a controller, for B trials.

    Attributes
    ----------
    position : (B, 2) float
        Measured base positions, m.
    velocity : (B, 2) float
        Measured base velocities, m/s.
    pending : (d, B, 2) float
        Velocities the already issued but not yet applied commands will produce, oldest
        first, m/s (d = actuation delay in ticks; empty without delay).
    target : (B, 2) float
        Latest predicted horizontal impact point, m (ignored where ``has_target`` is False).
    time_to_go : (B,) float
        Predicted time from this tick to the impact, s.
    has_target : (B,) bool
        Whether a prediction exists yet.
    cov : (B, 2, 2) float or None
        Covariance of the predicted point, m^2, where the predictor gives one.
    scenarios : (B, S, 2) float or None
        An explicit mixture of impact points, m, for controllers that plan over scenarios
        (``mpc-hedge``): where given it replaces the scenarios drawn from ``cov``.
    scenario_weights : (B, S) float or None
        Their probabilities (normalised by the controller; None: equal).
    """

    position: np.ndarray
    velocity: np.ndarray
    pending: np.ndarray
    target: np.ndarray
    time_to_go: np.ndarray
    has_target: np.ndarray
    cov: np.ndarray | None = None
    scenarios: np.ndarray | None = None
    scenario_weights: np.ndarray | None = None


class Controller(Protocol):
    """A velocity-command controller for the planar base."""

    name: str

    def reset(self, batch: int) -> None:
        """Forget all state and prepare for B trials."""
        ...

    def command(self, inp: ControlInput) -> np.ndarray:
        """Velocity commands ``(B, 2)`` m/s for this tick."""
        ...
