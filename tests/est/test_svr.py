"""SVR baseline: learns a synthetic drag law; hits a pure parabola's impact."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from oipp_est.baselines.newton import parabola_impact as ballistic_impact
from oipp_est.baselines.svr import AxisModel, SVRConfig, SVRPredictor
from oipp_est.ekf import EKFConfig, observe
from oipp_est.impact import path_impact
from oipp_est.types import GRAVITY, Dataset
from tests.synth import PLANE, drag_throw, parabola, parabola_impact, random_velocity

SMALL = SVRConfig(c_exponents=(9, 11), gamma_exponents=(11, 13), max_samples=600, max_val_samples=300)


def _throws(kd, rng, n_throws=12):
    flights = [drag_throw(kd, v0=random_velocity(rng)) for _ in range(n_throws)]
    return [(flight.trajectory(throw_id=i), flight.v) for i, flight in enumerate(flights)]


def test_svr_learns_a_drag_law(rng):
    kd = 0.3
    data = _throws(kd, rng)
    train = Dataset(tuple(tr for tr, _ in data[:10]))
    val = Dataset(tuple(tr for tr, _ in data[10:]))
    model = SVRPredictor.fit(train, val, SMALL)
    tr, v = data[11]
    states = np.concatenate([tr.p, v], axis=1)[20:100]
    true_a = GRAVITY - kd * np.linalg.norm(v[20:100], axis=1, keepdims=True) * v[20:100]
    err = np.sqrt(np.mean((model.acceleration(states) - true_a) ** 2))
    drag = np.sqrt(np.mean((true_a - GRAVITY) ** 2))
    assert err < 0.25 * drag  # the drag is learned, not just gravity
    obs = observe(tr)
    truth = path_impact(tr.t, tr.p, PLANE)
    est = model.predict(obs, truth.index - 30, PLANE)
    assert np.linalg.norm(est.point - truth.point) < 0.03


def test_svr_on_pure_parabolas_hits_impact_within_1mm(rng):
    data = _throws(0.0, rng)
    model = SVRPredictor.fit(Dataset(tuple(tr for tr, _ in data)), None, SMALL)
    flight = parabola()
    obs = observe(flight.trajectory(), EKFConfig(init_drag=0.0))
    truth, t_hit = parabola_impact()
    for end in (90, 100):
        est = model.predict(obs, end, PLANE)
        assert np.linalg.norm(est.point - truth) < 1e-3
        assert abs(est.time_to_impact - (t_hit - flight.t[end])) < 0.01


def _reference_acceleration(model, state):
    """The per-axis RBF expansions through the sklearn scalers (the sklearn decision functions)."""
    X = model.x_scaler.transform(state)
    out = np.empty((state.shape[0], 3))
    for k, ax in enumerate(model.axes):
        d2 = (X**2).sum(1)[:, None] - 2.0 * X @ ax.support.T + (ax.support**2).sum(1)[None, :]
        out[:, k] = np.exp(-ax.gamma * np.maximum(d2, 0.0)) @ ax.alpha + ax.intercept
    return model.y_scaler.inverse_transform(out)


def _assert_single_equals_batched(model, s, plane=PLANE):
    points, tti = model._rollout(s[None], plane)
    point, t = model.rollout_single(s, plane)
    np.testing.assert_allclose(point, points[0], rtol=0, atol=1e-9)
    assert abs(t - tti[0]) <= 1e-9
    return point, t


@pytest.fixture(scope="module")
def drag_model():
    rng = np.random.default_rng(7)
    data = _throws(0.3, rng)
    model = SVRPredictor.fit(Dataset(tuple(tr for tr, _ in data[:10])), None, SMALL)
    return model, [observe(tr) for tr, _ in data[10:]]


def test_merged_field_equals_the_per_axis_expansions(drag_model):
    model, obs = drag_model
    states = np.concatenate([o.states[:, :6] for o in obs])
    assert model.field.support.shape[0] < sum(ax.support.shape[0] for ax in model.axes)  # shared vectors
    np.testing.assert_allclose(model.acceleration(states), _reference_acceleration(model, states), rtol=0,
                               atol=1e-12)
    # axes of different gamma: each group keeps its own vectors
    axes = [AxisModel(ax.support, ax.alpha, ax.intercept, ax.gamma * f, ax.C)
            for ax, f in zip(model.axes, (1.0, 0.5, 1.0), strict=True)]
    mixed = SVRPredictor(model.x_scaler, model.y_scaler, axes, model.config)
    np.testing.assert_allclose(mixed.acceleration(states), _reference_acceleration(mixed, states), rtol=0,
                               atol=1e-12)
    for s in states[::10]:
        _assert_single_equals_batched(mixed, s)


def test_single_rollout_equals_batched_over_every_tick(drag_model):
    model, obs = drag_model
    n_below = 0
    for o in obs:
        for s in o.states[:, :6]:
            _, t = _assert_single_equals_batched(model, s)
            n_below += t == 0.0
    assert n_below > 0
    point, t = _assert_single_equals_batched(model, np.array([1.0, 2.0, 0.2, 1.0, 0.0, -1.0]))
    assert np.allclose(point, [1.0, 2.0, PLANE]) and t == 0.0
    est = model.predict_state(obs[0].states[30, :6], PLANE)
    ref = model.predict(obs[0], 30, PLANE)
    np.testing.assert_allclose(est.point, ref.point, rtol=0, atol=1e-9)
    assert est.time_to_impact == pytest.approx(ref.time_to_impact, abs=1e-9)


def test_single_rollout_past_the_horizon(drag_model):
    model, obs = drag_model
    s = obs[0].states[30, :6]
    full, t = _assert_single_equals_batched(model, s)
    parabola_point, _ = ballistic_impact(s[None, :3], s[None, 3:], PLANE)
    assert np.linalg.norm(full - parabola_point[0]) > 1e-3  # the field is not the parabola
    steps = int(np.ceil(t / model.config.step))  # the crossing is in step number `steps` (1-based)
    for extra, expected in ((-1.5, parabola_point[0]), (-0.5, full)):  # just short of it, just long enough
        short = SVRPredictor(model.x_scaler, model.y_scaler, model.axes,
                             replace(model.config, horizon=(steps + extra) * model.config.step))
        point, _ = _assert_single_equals_batched(short, s)
        np.testing.assert_allclose(point, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [40, 10**6])
def test_subsampled_samples_equal_subsampling_all_samples(rng, n):
    """Filtering only the throws that hold a drawn sample gives the same rows and leaves the
    generator in the same state as filtering every throw and then drawing."""
    from oipp_est.baselines.svr import _subsample, subsampled_training_samples, training_samples

    ds = Dataset([tr for tr, _ in _throws(0.02, rng, n_throws=6)], "drag")
    cfg, ekf = SVRConfig(), EKFConfig()
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    full = _subsample(*training_samples(ds, cfg, ekf), n, r1)
    lazy = subsampled_training_samples(ds, n, r2, cfg, ekf)
    assert np.array_equal(full[0], lazy[0]) and np.array_equal(full[1], lazy[1])
    assert r1.bit_generator.state == r2.bit_generator.state


def test_blocked_kernel_does_not_depend_on_the_block_size(drag_model, monkeypatch):
    from oipp_est.baselines import svr

    model, obs = drag_model
    states = np.concatenate([o.states[:, :6] for o in obs])[:-3]
    full = model.acceleration(states)
    m = model.field.support.shape[0]
    assert states.shape[0] % 7 and states.shape[0] > 7  # 7 rows: several blocks and a partial one
    for entries in (1, m * 7, 10**9):  # blocks of one row, of 7 rows, one block
        monkeypatch.setattr(svr, "BLOCK_ENTRIES", entries)
        np.testing.assert_allclose(model.acceleration(states), full, rtol=0, atol=1e-12)
    assert model.acceleration(np.zeros((0, 6))).shape == (0, 3)


def _fit_data(rng):
    data = _throws(0.3, rng, n_throws=8)
    return Dataset(tuple(tr for tr, _ in data[:6])), Dataset(tuple(tr for tr, _ in data[6:]))


def test_a_saved_fit_is_the_fit_to_the_bit(rng, tmp_path):
    from oipp_est.baselines.svr import SVRPredictor, fit_key

    train, val = _fit_data(rng)
    model = SVRPredictor.fit(train, val, SMALL)
    assert model.key == fit_key(train, val, SMALL, None)
    back = SVRPredictor.load(model.save(tmp_path / "fit.json"))
    assert back.key == model.key and back.config == model.config
    for a, b in zip(model.axes, back.axes, strict=True):
        assert np.array_equal(a.support, b.support) and np.array_equal(a.alpha, b.alpha)
        assert (a.intercept, a.gamma, a.C) == (b.intercept, b.gamma, b.C)
    states = np.concatenate([observe(tr).states[:, :6] for tr in val])
    assert np.array_equal(back.acceleration(states), model.acceleration(states))
    assert np.array_equal(back.x_scaler.transform(states), model.x_scaler.transform(states))


def test_a_known_fit_is_read_for_its_equivalent_keys_too(rng, tmp_path, monkeypatch):
    """Throws listed as equivalent (the same throws made on another processor) read the file;
    others are fitted."""
    from oipp_est.baselines import svr

    train, val = _fit_data(rng)
    model = svr.SVRPredictor.fit(train, val, SMALL)
    other = Dataset(tuple(tr if i else replace(tr, p=tr.p + 1e-12) for i, tr in enumerate(train)))
    third = Dataset(tuple(tr if i else replace(tr, p=tr.p - 1e-12) for i, tr in enumerate(train)))
    saved = model.to_dict() | {"equivalent_keys": [svr.fit_key(other, val, SMALL, None)]}
    path = tmp_path / "fit.json"
    path.write_text(json.dumps(saved))
    monkeypatch.setattr(svr, "KNOWN_FITS", [path])

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted although the fit is known")

    monkeypatch.setattr(svr.SVR, "fit", no_fit)
    again = svr.SVRPredictor.fit(other, val, SMALL)
    assert again.key == model.key and np.array_equal(again.field.alpha, model.field.alpha)
    with pytest.raises(AssertionError, match="fitted although"):
        svr.SVRPredictor.fit(third, val, SMALL)


def test_a_known_fit_is_read_instead_of_fitted_only_for_its_own_inputs(rng, tmp_path, monkeypatch):
    from oipp_est.baselines import svr

    train, val = _fit_data(rng)
    model = svr.SVRPredictor.fit(train, val, SMALL)
    monkeypatch.setattr(svr, "KNOWN_FITS", [model.save(tmp_path / "fit.json")])

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted although the fit is known")

    monkeypatch.setattr(svr.SVR, "fit", no_fit)
    again = svr.SVRPredictor.fit(train, val, SMALL)
    assert again.key == model.key and np.array_equal(again.field.alpha, model.field.alpha)
    # any other input is another key: fitted (here: refused by the stand-in)
    moved = Dataset(tuple(tr if i else replace(tr, p=tr.p + 1e-9) for i, tr in enumerate(train)))
    for args in ((moved, val, SMALL), (train, None, SMALL), (train, val, replace(SMALL, seed=1)),
                 (train, val, SMALL, EKFConfig(pos_std=0.003))):
        assert svr.fit_key(*args[:3], args[3] if len(args) > 3 else None) != model.key
        with pytest.raises(AssertionError, match="fitted although"):
            svr.SVRPredictor.fit(*args)
