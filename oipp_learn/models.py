"""The learned impact predictors: NAE, DPE, OIPP-NAE, OIPP-DPE, the OAE ablations, residual.

Every model maps a window-frame history ``(B, L, 9)`` (raw units; positions relative to the
last sample, see :mod:`oipp_learn.windows`) to impact predictions. The normalisation
statistics live in the module as buffers, so inputs and outputs are physical.

Architectures (hidden size 128 everywhere, paper Sec. IV-C and Appendix B)
---------------------------------------------------------------------------
- encoder E: ``fc`` = Linear(9, 128) + tanh (NAE, DPE, OIPP-NAE-FC); ``lstm`` = 1-layer LSTM
  (the OAE of OIPP-NAE / OIPP-DPE / residual); ``transformer`` = Linear(9, 128) + sinusoidal
  positional encoding + a causal Transformer encoder (OIPP-NAE-TR). The causal mask keeps
  e_i a function of s_{..i}, so that the teacher-forcing targets s_{i+1} do not leak in.
- core: 2-layer LSTM (128) over e_{t-T..t} (eq. 2, first case).
- NAE-type decoder D: Linear(128, 9) giving the next state (eq. 3). Future steps (eq. 2,
  second case): OIPP-* feed the LSTM its own previous output h (the paper's
  ``LSTM(h_{t-T+i})``); the NAE baseline (Yu et al.) feeds back the re-encoded prediction
  E(s_hat), its autoregressive scheme.
- DPE-type decoder: Linear(128, 4) on h_{t+1} giving the impact point (3) and, as a
  documented deviation, the time to impact (1); a Linear(128, 9) state decoder serves the
  reconstruction term D(E(s)) of L_DPE, which the paper's 3-D impact decoder cannot produce.
- residual (beyond the paper): the OAE embedding of the last history sample conditions an MLP
  (128 + 3 -> 128, tanh -> 3) that adds an acceleration to the drag-plus-lift model of
  :mod:`oipp_learn.physics`, rolled out from the last EKF state; its last layer starts at
  zero so that training starts from pure physics.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oipp_est.types import DT, STATE_DIM
from oipp_learn.physics import AeroModel
from oipp_learn.specs import ENCODERS, HEADS, MODEL_SPECS, ModelSpec  # noqa: F401 (re-exported)
from oipp_learn.windows import Normalizer

MIN_ROLLOUT_ROWS = 128
"""Smallest batch a rollout with a plane shrinks to (smaller batches take another path in the
matrix products, whose last bits differ: measured at 64 rows, not at 128 to 1024)."""


class PositionalEncoding(nn.Module):
    """Sinusoidal positional encoding (Vaswani et al. 2017), added to ``(B, L, d)``."""

    def __init__(self, d: int, max_len: int = 512) -> None:
        super().__init__()
        pos = torch.arange(max_len).unsqueeze(1)  # (max_len, 1)
        div = torch.exp(torch.arange(0, d, 2) * (-math.log(10000.0) / d))  # (d/2,)
        pe = torch.zeros(max_len, d)
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)
        self.register_buffer("pe", pe, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pe[: x.shape[1]]


class Encoder(nn.Module):
    """Encoder E: normalised states ``(B, L, 9)`` -> representations ``(B, L, H)``."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        h = spec.hidden
        self.kind = spec.encoder
        if self.kind == "lstm":
            self.lstm = nn.LSTM(STATE_DIM, h, num_layers=1, batch_first=True)
        else:
            self.fc = nn.Linear(STATE_DIM, h)
        if self.kind == "transformer":
            self.pos = PositionalEncoding(h)
            layer = nn.TransformerEncoderLayer(
                h, spec.tf_heads, spec.tf_ff, dropout=0.0, batch_first=True, norm_first=True
            )
            self.tf = nn.TransformerEncoder(layer, spec.tf_layers, enable_nested_tensor=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "lstm":
            return self.lstm(x)[0]  # (B, L, H)
        e = torch.tanh(self.fc(x))  # (B, L, H)
        if self.kind == "fc":
            return e
        mask = nn.Transformer.generate_square_subsequent_mask(x.shape[1], device=x.device)
        return self.tf(self.pos(e), mask=mask, is_causal=True)  # (B, L, H)


class ImpactNet(nn.Module):
    """One learned predictor (see the module docstring for the variants).

    Parameters
    ----------
    spec : ModelSpec
        Architecture.
    normalizer : Normalizer
        Training statistics, stored as buffers.
    """

    def __init__(self, spec: ModelSpec, normalizer: Normalizer) -> None:
        super().__init__()
        self.spec = spec
        h = spec.hidden
        self.encoder = Encoder(spec)
        self.decoder = nn.Linear(h, STATE_DIM)
        if spec.head != "residual":
            self.core = nn.LSTM(h, h, num_layers=spec.core_layers, batch_first=True)
        if spec.head == "dpe":
            self.impact_head = nn.Linear(h, 4)
        if spec.head == "residual":
            self.residual = nn.Sequential(nn.Linear(h + 3, h), nn.Tanh(), nn.Linear(h, 3))
            nn.init.zeros_(self.residual[2].weight)
            nn.init.zeros_(self.residual[2].bias)
            self.aero = AeroModel()
        f32 = torch.float32
        self.register_buffer("state_mean", torch.as_tensor(normalizer.state_mean, dtype=f32))
        self.register_buffer("state_std", torch.as_tensor(normalizer.state_std, dtype=f32))
        self.register_buffer("impact_mean", torch.as_tensor(normalizer.impact_mean, dtype=f32))
        self.register_buffer("impact_std", torch.as_tensor(normalizer.impact_std, dtype=f32))
        self.register_buffer("tti_stats", torch.tensor([normalizer.tti_mean, normalizer.tti_std], dtype=f32))

    # -- normalisation -------------------------------------------------------------------
    def norm(self, s: torch.Tensor) -> torch.Tensor:
        """Raw window-frame states ``(..., 9)`` -> normalised."""
        return (s - self.state_mean) / self.state_std

    def denorm(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised states ``(..., 9)`` -> raw window-frame states."""
        return z * self.state_std + self.state_mean

    # -- shared pieces -------------------------------------------------------------------
    def embed(self, hist: torch.Tensor) -> torch.Tensor:
        """OAE representations e of a raw history ``(B, L, 9)`` -> ``(B, L, H)``."""
        return self.encoder(self.norm(hist))

    def reconstruct(self, hist: torch.Tensor) -> torch.Tensor:
        """D(E(s_i)) for every history sample, normalised ``(B, L, 9)``."""
        return self.decoder(self.embed(hist))

    def history_pass(self, hist: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """Core LSTM over e_{t-T..t}: outputs h_{t-T+1..t+1} ``(B, L, H)`` and the LSTM state."""
        out, state = self.core(self.embed(hist))
        return out, state

    def teacher(self, hist: torch.Tensor) -> torch.Tensor:
        """One-step predictions s_hat_{t-T+1..t+1} with true inputs, normalised ``(B, L, 9)``."""
        return self.decoder(self.history_pass(hist)[0])

    # -- NAE-type ------------------------------------------------------------------------
    def rollout(self, hist: torch.Tensor, steps: int, plane: torch.Tensor | None = None) -> torch.Tensor:
        """Autoregressive future s_hat_{t+1..t+steps}, raw window frame ``(B, steps', 9)``.

        With ``plane`` (B,) given (window-frame plane heights), the loop stops early once every
        path is below its plane (``steps' <= steps``); the caller interpolates the crossing.
        """
        if self.spec.head == "residual":
            return self._physics_rollout(hist, steps, plane)
        if self.spec.kind != "rollout":
            raise ValueError(f"{self.spec.name} is a direct (DPE-type) model: it has no rollout")
        return self.rollout_from(*self.history_pass(hist), steps, plane)

    def rollout_from(
        self,
        out: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor],
        steps: int,
        plane: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`rollout` continued from a :meth:`history_pass` (``out`` (B, L, H), LSTM state).

        The future steps run the core LSTM's own weights through ``torch.lstm_cell`` (the same
        equations as ``nn.LSTM``, without its per-call overhead, which dominates a step-by-step
        rollout on a CPU). With a plane, rows whose path has crossed it leave the batch
        (:func:`_rows_to_keep`) and repeat their last state up to the end: the first crossing of
        every row is the one of the full batch (to the bit above :data:`MIN_ROLLOUT_ROWS` rows),
        at the cost of the steps each row needs.
        """
        weights = [
            tuple(getattr(self.core, f"{kind}_l{layer}") for kind in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
            for layer in range(self.spec.core_layers)
        ]
        hs, cs = list(state[0].unbind(0)), list(state[1].unbind(0))  # per layer (B, H)
        h = out[:, -1, :]  # (B, H): h_{t+1}
        z = self.decoder(h)  # (B, 9): s_hat_{t+1}, normalised
        batch = out.shape[0]
        preds = z.new_empty(batch, steps, z.shape[1])  # (B, steps, 9)
        preds[:, 0] = z
        rows = torch.arange(batch, device=out.device)  # the query of each row still rolled out
        last = torch.full((batch,), steps - 1, device=out.device)  # last step written per query
        below = torch.zeros(batch, dtype=torch.bool, device=out.device)
        crossed = torch.zeros_like(below)
        height = torch.zeros_like(plane) if plane is not None else None  # path height, 0 at the last sample
        done = 1
        for i in range(1, steps):
            if plane is not None:
                previous, height = height, self.denorm(z)[:, 2]
                under = height <= plane
                below |= under
                if bool(below.all()):
                    break
                # the first descending crossing, as :func:`oipp_learn.losses.plane_crossing` finds it
                crossed |= (previous > plane) & under & (height < previous)
                if i == 1:
                    crossed |= (previous <= plane) & (height < previous)
                keep = _rows_to_keep(crossed)
                if keep is not None:  # fewer rows from here on; the others keep their last state
                    last[rows[~keep]] = i - 1
                    kept = (x[keep] for x in (rows, h, z, plane, height, below, crossed))
                    rows, h, z, plane, height, below, crossed = kept
                    hs, cs = [x[keep] for x in hs], [x[keep] for x in cs]
            inp = self.encoder(z[:, None, :])[:, 0] if self.spec.head == "nae" else h  # (B, H)
            for layer, w in enumerate(weights):
                hs[layer], cs[layer] = torch.lstm_cell(inp, (hs[layer], cs[layer]), *w)
                inp = hs[layer]
            h = inp
            z = self.decoder(h)
            preds[rows, i] = z
            done = i + 1
        path = preds[:, :done]
        if rows.numel() < batch:  # rows left the batch: each repeats its last state from then on
            at = torch.minimum(torch.arange(done, device=out.device)[None, :], last[:, None])  # (B, steps')
            path = torch.gather(path, 1, at[..., None].expand(-1, -1, preds.shape[2]))
        return self.denorm(path)

    def _physics_rollout(self, hist: torch.Tensor, steps: int, plane: torch.Tensor | None) -> torch.Tensor:
        """Drag-plus-lift rollout with the learned residual (semi-implicit Euler, step DT)."""
        e = self.embed(hist)[:, -1, :]  # (B, H): OAE embedding at t
        p, v, a0 = hist[:, -1, 0:3], hist[:, -1, 3:6], hist[:, -1, 6:9]  # (B, 3) each
        coeffs = self.aero.identify(v, a0)
        v_scale = self.state_std[3:6]
        out = []
        for _ in range(steps):
            a = self.aero.acceleration(v, coeffs) + self.residual(torch.cat([e, v / v_scale], dim=1))
            v = v + DT * a
            p = p + DT * v
            out.append(torch.cat([p, v, a], dim=1))  # (B, 9)
            if plane is not None and bool((p[:, 2] <= plane).all()):
                break
        return torch.stack(out, dim=1)  # (B, steps', 9)

    # -- DPE-type ------------------------------------------------------------------------
    def direct(self, hist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """DPE head on h_{t+1}: raw relative impact point ``(B, 3)`` and time to impact ``(B,)``."""
        if self.spec.kind != "direct":
            raise ValueError(f"{self.spec.name} is a rollout model: it has no direct impact head")
        out, _ = self.history_pass(hist)
        y = self.impact_head(out[:, -1, :])  # (B, 4)
        point = y[:, :3] * self.impact_std + self.impact_mean
        tti = y[:, 3] * self.tti_stats[1] + self.tti_stats[0]
        return point, tti


def build_model(name: str, normalizer: Normalizer, spec: ModelSpec | None = None) -> ImpactNet:
    """A fresh model by name (or from an explicit ``spec``)."""
    if spec is None:
        if name not in MODEL_SPECS:
            raise ValueError(f"unknown model {name!r}; known: {sorted(MODEL_SPECS)}")
        spec = MODEL_SPECS[name]
    return ImpactNet(spec, normalizer)


def _rows_to_keep(crossed: torch.Tensor) -> torch.Tensor | None:
    """Rows of a rollout batch to go on with once many have crossed their plane, or None (all).

    The batch shrinks when at most three quarters of its rows have not crossed yet, to those
    rows, topped up with crossed ones up to :data:`MIN_ROLLOUT_ROWS` (the later steps of a
    crossed row do not change its first crossing). Rows are independent, and above that size
    the matrix products give each row the same bits whatever the batch.
    """
    size, going = crossed.numel(), int((~crossed).sum())
    if size <= MIN_ROLLOUT_ROWS or 4 * going > 3 * size:
        return None
    keep = ~crossed
    if going < MIN_ROLLOUT_ROWS:
        keep |= crossed & (torch.cumsum(crossed, 0) <= MIN_ROLLOUT_ROWS - going)
    return keep
