"""Batched drag-plus-lift acceleration model in torch, the prior of the residual predictor.

The acceleration is the estimator's drag-plus-lift law (:mod:`oipp_est.dynamics`),

.. math::

    a(v) = g - k_d \\lVert v \\rVert v + \\lVert v \\rVert (c \\times v),

with drag coefficient :math:`k_d` (1/m) and lift vector :math:`c` (1/m), written here in torch
and batched over windows. The EKF tracks k_d and c internally but its observation exposes only
[p, v, a], so they are identified per window from the last causal state :math:`(v_t, a_t)`: the
component of :math:`a_t - g` along :math:`v_t` gives :math:`k_d`, the perpendicular part
:math:`L` gives the part of c across v, :math:`c = v \\times L / \\lVert v \\rVert^3` (the part
of c along v has no effect). Both are clipped to physical ranges so that a noisy acceleration
estimate cannot produce thrust or runaway lift. The residual network learns what this
constant-coefficient model misses (tumbling, flutter, changing attitude).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from oipp_est.types import GRAVITY


@dataclass(frozen=True)
class AeroConfig:
    """Bounds of the identified aerodynamic coefficients."""

    max_drag: float = 1.0
    """Largest drag coefficient k_d, 1/m (a sheet of paper is about 0.5)."""
    max_lift: float = 1.0
    """Largest norm of the lift vector c, 1/m."""
    min_speed: float = 0.1
    """Speeds below this are treated as this when identifying, m/s."""


class AeroModel(nn.Module):
    """Drag-plus-lift acceleration, batched over windows (no trainable parameters)."""

    def __init__(self, config: AeroConfig | None = None) -> None:
        super().__init__()
        self.config = config or AeroConfig()
        self.register_buffer("g", torch.as_tensor(GRAVITY, dtype=torch.float32), persistent=False)

    def identify(self, v: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Coefficients ``(B, 4)`` = [k_d, c_x, c_y, c_z] from velocity and acceleration ``(B, 3)``."""
        cfg = self.config
        speed = v.norm(dim=1, keepdim=True).clamp_min(cfg.min_speed)  # (B, 1)
        unit = v / speed
        aero = a - self.g  # (B, 3)
        along = (aero * unit).sum(dim=1, keepdim=True)  # (B, 1), negative for drag
        drag = (-along / speed**2).clamp(0.0, cfg.max_drag)  # (B, 1)
        lift = torch.linalg.cross(v, aero - along * unit) / speed**3  # (B, 3)
        norm = lift.norm(dim=1, keepdim=True)
        lift = lift * (norm.clamp_max(cfg.max_lift) / norm.clamp_min(1e-9))
        return torch.cat([drag, lift], dim=1)

    def acceleration(self, v: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        """Acceleration ``(B, 3)`` at velocity ``v (B, 3)``, m/s^2."""
        speed = v.norm(dim=1, keepdim=True)  # (B, 1)
        return self.g - coeffs[:, :1] * speed * v + speed * torch.linalg.cross(coeffs[:, 1:], v)
