"""Shapes of every model, rollout stopping, causality of the Transformer, the physics prior."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oipp_est.types import DT, GRAVITY
from oipp_learn.losses import plane_crossing
from oipp_learn.models import MODEL_SPECS, ModelSpec, build_model
from oipp_learn.physics import AeroModel
from oipp_learn.windows import Normalizer

B, L = 4, 15


def unit_normalizer() -> Normalizer:
    return Normalizer(np.zeros(9), np.ones(9), np.zeros(3), np.ones(3), 0.5, 0.2)


def history(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(B, L, 9, generator=g)
    h[:, :, :3] -= h[:, -1:, :3].clone()
    return h


@pytest.mark.parametrize("name", sorted(MODEL_SPECS))
def test_shapes_of_every_model(name):
    model = build_model(name, unit_normalizer())
    h = history()
    assert model.embed(h).shape == (B, L, 128)
    assert model.reconstruct(h).shape == (B, L, 9)
    if model.spec.kind == "direct":
        point, tti = model.direct(h)
        assert point.shape == (B, 3) and tti.shape == (B,)
        assert model.teacher(h).shape == (B, L, 9)
        with pytest.raises(ValueError, match="no rollout"):
            model.rollout(h, 5)
    else:
        assert model.rollout(h, 7).shape == (B, 7, 9)
        with pytest.raises(ValueError, match="no direct"):
            model.direct(h)
        if model.spec.head != "residual":
            assert model.teacher(h).shape == (B, L, 9)


def test_unknown_model_and_bad_spec():
    with pytest.raises(ValueError, match="unknown model"):
        build_model("lstm9000", unit_normalizer())
    with pytest.raises(ValueError, match="unknown encoder"):
        ModelSpec("x", "gru", "nae")


def test_rollout_stops_once_every_path_is_below_the_plane():
    model = build_model("oipp-nae", unit_normalizer())
    h = history()
    assert model.rollout(h, 50, plane=torch.full((B,), 1e6)).shape[1] == 1
    assert model.rollout(h, 50, plane=torch.full((B,), -1e6)).shape[1] == 50


@pytest.mark.parametrize("name", ["nae", "oipp-nae"])
def test_rollout_with_a_plane_drops_crossed_rows_and_keeps_every_crossing(name):
    """Rows leave the batch once their path has crossed its plane (each at another step) and
    repeat their last state; every row's crossing is the one of the full-batch rollout."""
    torch.manual_seed(1)
    model = build_model(name, unit_normalizer())
    batch, steps = 600, 40
    g = torch.Generator().manual_seed(2)
    h = torch.randn(batch, L, 9, generator=g)
    h[:, :, :3] -= h[:, -1:, :3].clone()
    rows = torch.arange(batch)
    with torch.no_grad():
        ref = model.rollout(h, steps)  # no plane: every row runs every step
        height = torch.cat([torch.zeros(batch, 1), ref[..., 2]], dim=1)  # 0: the last sample
        k = torch.randint(1, steps - 5, (batch,), generator=g)
        plane = 0.5 * (height[rows, k - 1] + height[rows, k])  # a crossing at step k where it descends
        out = model.rollout(h, steps, plane=plane)

    def crossing(path):
        return plane_crossing(torch.cat([torch.zeros(batch, 1, 3), path[..., :3]], dim=1), plane)

    point, at, found = crossing(out)
    point_ref, at_ref, found_ref = crossing(ref[:, : out.shape[1]])  # the full batch up to the same step
    assert found.sum() > batch // 2 and torch.equal(found, found_ref)
    torch.testing.assert_close(point, point_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(at, at_ref, atol=1e-4, rtol=0)
    for b in range(batch):
        j = int(torch.ceil(at_ref[b]))
        torch.testing.assert_close(out[b, :j], ref[b, :j], atol=1e-5, rtol=1e-5)
        # the full batch's states up to the step the row left, then that state held
        same = torch.isclose(out[b], ref[b, : out.shape[1]], atol=1e-5, rtol=1e-5).all(dim=1)
        left = int(same.to(torch.int8).argmin()) if not same.all() else out.shape[1]
        assert same[:left].all() and (out[b, left:] == out[b, left - 1]).all()
    held = (out[:, -1] == out[:, -2]).all(dim=1) & (ref[:, out.shape[1] - 1] != ref[:, out.shape[1] - 2]).any(dim=1)
    assert held.sum() > batch // 2  # most rows left the batch before its end
    assert not held[~found].any()  # a row that has not crossed is never dropped


def test_transformer_encoder_is_causal():
    model = build_model("oipp-nae-tr", unit_normalizer())
    h = history()
    h2 = h.clone()
    h2[:, -1] += 3.0
    e1, e2 = model.embed(h), model.embed(h2)
    torch.testing.assert_close(e1[:, :-1], e2[:, :-1])
    assert not torch.allclose(e1[:, -1], e2[:, -1])


def test_residual_starts_as_pure_physics_ballistic_closed_form():
    model = build_model("residual", unit_normalizer())
    g = torch.as_tensor(GRAVITY, dtype=torch.float32)
    v0 = torch.tensor([3.0, 0.5, 2.0])
    h = torch.zeros(1, L, 9)
    h[0, :, 3:6] = v0
    h[0, :, 6:9] = g  # no aerodynamic acceleration: drag and lift identify as zero
    n = 40
    pred = model.rollout(h, n)[0].detach().double()  # (n, 9)
    steps = torch.arange(1, n + 1, dtype=torch.float64)[:, None]
    # semi-implicit Euler: v_n = v0 + n dt g, p_n = n dt v0 + dt^2 g n (n + 1) / 2
    p = steps * DT * v0.double() + DT**2 * g.double() * steps * (steps + 1) / 2
    torch.testing.assert_close(pred[:, :3], p, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pred[:, 3:6], v0.double() + steps * DT * g.double(), atol=1e-5, rtol=1e-5)


def test_aero_identification_recovers_drag_and_lift():
    aero = AeroModel()
    v = torch.tensor([[4.0, 1.0, 2.0], [-2.0, 0.5, -3.0]])
    kd = torch.tensor([[0.2], [0.05]])
    c_raw = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.3, 0.1]])
    unit = v / v.norm(dim=1, keepdim=True)
    c = c_raw - (c_raw * unit).sum(1, keepdim=True) * unit  # only the part across v matters
    coeffs = torch.cat([kd, c], dim=1)
    a = aero.acceleration(v, coeffs)
    torch.testing.assert_close(aero.identify(v, a), coeffs, atol=1e-5, rtol=1e-5)
    thrust = aero.identify(v, aero.g + 5.0 * unit)  # a push along v is not drag
    assert torch.all(thrust[:, 0] == 0.0)


@pytest.mark.parametrize("name", ["nae", "oipp-nae"])
def test_cell_rollout_equals_stepping_nn_lstm(name):
    """The lstm_cell rollout must be eq. (2)-(3) run with nn.LSTM one step at a time."""
    torch.manual_seed(0)
    model = build_model(name, unit_normalizer())
    h = history()
    with torch.no_grad():
        fast = model.rollout(h, 12)
        out, state = model.history_pass(h)
        top = out[:, -1:]
        z = model.decoder(top)
        preds = [z]
        for _ in range(11):
            inp = model.encoder(z) if name == "nae" else top  # NAE re-encodes, OIPP feeds h
            top, state = model.core(inp, state)
            z = model.decoder(top)
            preds.append(z)
        slow = model.denorm(torch.cat(preds, dim=1))
    torch.testing.assert_close(fast, slow, atol=1e-6, rtol=1e-5)
