"""Loss terms against hand-computed tiny examples; masks ignore padding; plane crossing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oipp_learn.losses import (
    LossConfig,
    TorchBatch,
    compute_loss,
    impact_loss,
    masked_sequence_loss,
    plane_crossing,
    rollout_impact,
    sequence_loss,
)
from oipp_learn.models import build_model
from oipp_learn.windows import Normalizer, ThrowBank, WindowConfig
from tests.synth import drag_flight, truth_observe


def test_sequence_loss_by_hand():
    pred = torch.zeros(2, 2, 2)
    target = torch.tensor([[[1.0, 0.0], [1.0, 1.0]], [[0.0, 0.0], [0.0, 0.0]]])
    # per-window means: (1 + 2) / 2 = 1.5 and 0; batch mean 0.75
    assert float(sequence_loss(pred, target)) == pytest.approx(0.75)


def test_masked_loss_by_hand_and_padding_ignored():
    pred = torch.zeros(2, 3, 1)
    target = torch.tensor([[[1.0], [2.0], [3.0]], [[4.0], [5.0], [6.0]]])
    mask = torch.tensor([[True, True, False], [True, False, False]])
    # window 0: (1 + 4) / 2 = 2.5; window 1: 16 / 1 = 16; mean 9.25
    assert float(masked_sequence_loss(pred, target, mask)) == pytest.approx(9.25)
    padded = target.clone()
    padded[0, 2] = 100.0
    padded[1, 1:] = -50.0
    assert float(masked_sequence_loss(pred, padded, mask)) == pytest.approx(9.25)
    empty = torch.zeros(2, 3, dtype=torch.bool)
    assert float(masked_sequence_loss(pred, target, empty)) == 0.0
    only_first = torch.tensor([[True, True, False], [False, False, False]])
    assert float(masked_sequence_loss(pred, target, only_first)) == pytest.approx(2.5)


def test_plane_crossing_interpolates_and_differentiates():
    path = torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.5], [2.0, 0.0, -0.5], [3.0, 0.0, -2.0]]], requires_grad=True)
    point, steps, found = plane_crossing(path, torch.tensor([0.0]))
    assert bool(found[0])
    np.testing.assert_allclose(point.detach().numpy()[0], [1.5, 0.0, 0.0])
    assert float(steps[0].detach()) == pytest.approx(1.5)
    point[0, 0].backward()
    # d x_imp / d x_2 = w = 0.5, d x_imp / d x_1 = 1 - w = 0.5, x_3 has no effect
    np.testing.assert_allclose(path.grad[0, :, 0].numpy(), [0.0, 0.5, 0.5, 0.0])


def test_plane_crossing_ascending_path_is_not_found():
    path = torch.tensor([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [2.0, 1.0, 1.0]]])
    point, steps, found = plane_crossing(path, torch.tensor([0.5]))
    assert not bool(found[0])
    assert float(steps[0]) == 2.0
    np.testing.assert_allclose(point.numpy()[0], [2.0, 1.0, 0.5])


def test_plane_crossing_descending_start_below_the_plane_is_the_impact():
    # the filtered last sample lies 1 mm below the plane: the impact is the start, not the path's end
    path = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, -0.05], [0.2, 0.0, -0.1]]])
    point, steps, found = plane_crossing(path, torch.tensor([0.001]))
    assert bool(found[0]) and float(steps[0]) == 0.0
    np.testing.assert_allclose(point.numpy()[0], [0.0, 0.0, 0.001])


def _bank(history=5):
    rng = np.random.default_rng(3)
    trajs = [drag_flight(rng, "ball", i, 0.1) for i in range(3)]
    return ThrowBank(truth_observe(trajs), trajs, WindowConfig(history=history, max_future=120))


def test_impact_loss_by_hand():
    bank = _bank()
    model = build_model("oipp-nae", Normalizer.fit(bank.gather(np.arange(50))))
    model.impact_std.copy_(torch.tensor([2.0, 1.0, 1.0]))
    loss = impact_loss(model, torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), torch.zeros(2, 3))
    assert float(loss) == pytest.approx((1.0 + 1.0) / 2)


def test_oipp_nae_terms_match_their_definitions():
    bank = _bank()
    k_all = bank.steps_to_impact()
    ids = np.flatnonzero(k_all <= 12)[[0, 5, 11, 14]]  # K = 12, 7, 1 and a second throw
    wb = bank.gather(ids)
    b = TorchBatch.of(wb)
    torch.manual_seed(0)
    model = build_model("oipp-nae", Normalizer.fit(bank.gather(np.arange(len(bank.windows)))))
    _, parts = compute_loss(model, b, LossConfig())
    with torch.no_grad():
        z_hist = model.norm(b.hist)
        tf = sequence_loss(model.teacher(b.hist), torch.cat([z_hist[:, 1:], model.norm(b.future[:, :1])], 1))
        rec = sequence_loss(model.reconstruct(b.hist), z_hist)
        steps = int(b.k.max())
        pred = model.rollout(b.hist, steps)
        # alignment: steps 2..K of each window only (future index 1..K-1)
        per = []
        for w in range(len(ids)):
            k = int(b.k[w])
            if k < 2:
                continue
            d = ((model.norm(pred[w, 1:k]) - model.norm(b.future[w, 1:k])) ** 2).sum(-1).mean()
            per.append(float(d))
        imp = impact_loss(model, rollout_impact(pred, b), b.impact)
    assert parts["teacher"] == pytest.approx(float(tf), rel=1e-5)
    assert parts["recon"] == pytest.approx(float(rec), rel=1e-5)
    assert parts["align"] == pytest.approx(np.mean(per), rel=1e-5)
    assert parts["impact"] == pytest.approx(float(imp), rel=1e-5)


def test_dpe_terms_match_their_definitions():
    bank = _bank()
    b = TorchBatch.of(bank.gather(np.array([3, 50])))
    torch.manual_seed(0)
    model = build_model("dpe", Normalizer.fit(bank.gather(np.arange(len(bank.windows)))))
    _, parts = compute_loss(model, b, LossConfig(tti_weight=2.0))
    assert set(parts) == {"recon", "impact", "tti"}
    with torch.no_grad():
        point, tti = model.direct(b.hist)
        imp = impact_loss(model, point, b.impact)
        t = 2.0 * (((tti - b.tti) / model.tti_stats[1]) ** 2).mean()
    assert parts["impact"] == pytest.approx(float(imp), rel=1e-4)
    assert parts["tti"] == pytest.approx(float(t), rel=1e-4)


def test_nae_baseline_uses_fixed_horizon():
    bank = _bank()
    b = TorchBatch.of(bank.gather(np.array([0, 1])))
    model = build_model("nae", Normalizer.fit(bank.gather(np.arange(len(bank.windows)))))
    _, parts = compute_loss(model, b, LossConfig(nae_horizon=7))
    with torch.no_grad():
        pred = model.rollout(b.hist, 7)
        expect = sequence_loss(model.norm(pred), model.norm(b.future[:, :7]))
    assert set(parts) == {"recon", "teacher", "autoreg"}
    assert parts["autoreg"] == pytest.approx(float(expect), rel=1e-5)
