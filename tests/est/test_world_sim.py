"""World simulator: sensor model, determinism, plane crossing, catalogue, built-in dataset, config."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from oipp_est.data.analysis import glitch_rate, pds
from oipp_est.impact import crossing_index
from oipp_est.world.builtin import generate, load_builtin
from oipp_est.world.catalogue import CATALOGUE, SEEN_OBJECTS, SIMILAR, UNSEEN_OBJECTS
from oipp_est.world.sampler import ThrowConfig
from oipp_est.world.sensor import SensorConfig, hermite_positions, measure
from oipp_est.world.settings import WorldConfigError, config_from_dict, load_world_config
from oipp_est.world.simulation import WorldConfig, measure_truth, simulate, simulate_truth

CONFIG_FILE = Path(__file__).resolve().parents[2] / "oipp_est" / "configs" / "world.toml"
CLEAN = replace(WorldConfig(), sensor=SensorConfig.clean())


def test_catalogue_has_fixed_lists_and_documented_similar_objects():
    assert len(SEEN_OBJECTS) == 15 and len(UNSEEN_OBJECTS) == 5
    assert set(SEEN_OBJECTS).isdisjoint(UNSEEN_OBJECTS)
    assert list(CATALOGUE) == list(SEEN_OBJECTS + UNSEEN_OBJECTS)
    assert set(SIMILAR) == set(UNSEEN_OBJECTS) and set(SIMILAR.values()) <= set(SEEN_OBJECTS)
    assert SIMILAR["pinwheel"] == "boomerang"
    for spec in CATALOGUE.values():
        assert spec.source and spec.mass > 0 and spec.area > 0
    kinds = {spec.kind for spec in CATALOGUE.values()}
    assert {"ballistic", "drag", "magnus", "disc", "glider", "plate", "rotor"} <= kinds


def test_every_object_reaches_the_catching_plane_descending_in_every_clean_throw():
    trajs = simulate(list(CATALOGUE), 25, 7, CLEAN)
    assert len(trajs) == 25 * len(CATALOGUE)
    for tr in trajs:
        j = crossing_index(tr.p_true[:, 2], 0.63)
        assert j is not None, tr.label
        assert (tr.p_true[j:, 2] <= 0.63).all(), tr.label
        assert tr.v_true[j, 2] < 0, tr.label
        assert 0.2 < tr.p_true[-1, 2] < 0.35, tr.label
        np.testing.assert_allclose(tr.p, tr.p_true, atol=1e-12)


def test_same_seed_same_data_and_objects_independent_of_their_company():
    a = simulate(["ball", "carpet"], 3, 11)
    b = simulate(["ball", "carpet"], 3, 11)
    c = simulate(["carpet"], 3, 11)
    d = simulate(["ball", "carpet"], 3, 12)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.p, y.p)
        np.testing.assert_array_equal(x.a_true, y.a_true)
    for x, y in zip(a[3:], c, strict=True):
        np.testing.assert_array_equal(x.p, y.p)
    assert not np.allclose(a[0].p[:5], d[0].p[:5])


def test_truth_acceleration_matches_finite_differences_of_truth_velocity():
    still = replace(CLEAN, throw=ThrowConfig(gust_std=0.0))  # an OU gust makes the acceleration rough
    tr = simulate(["soft_frisbee"], 2, 3, still)[0]
    dv = (tr.v_true[2:] - tr.v_true[:-2]) / (tr.t[2:] - tr.t[:-2])[:, None]
    np.testing.assert_allclose(dv, tr.a_true[1:-1], atol=0.05)
    dp = (tr.p_true[2:] - tr.p_true[:-2]) / (tr.t[2:] - tr.t[:-2])[:, None]
    np.testing.assert_allclose(dp, tr.v_true[1:-1], atol=1e-3)


def test_hermite_interpolation_is_exact_for_cubic_paths():
    tk = np.arange(11) * 0.01
    coef = np.array([[0.3, -1.0, 2.0], [1.0, 0.5, -0.2], [0.7, 0.1, 4.0], [-2.0, 3.0, 1.0]])
    p = np.stack([np.polyval(coef[:, i], tk) for i in range(3)], axis=1)
    v = np.stack([np.polyval(np.polyder(coef[:, i]), tk) for i in range(3)], axis=1)
    q = np.array([0.0123, 0.05, 0.0999])
    expected = np.stack([np.polyval(coef[:, i], q) for i in range(3)], axis=1)
    np.testing.assert_allclose(hermite_positions(p, v, 0.01, q), expected, atol=1e-12)


def test_sensor_noise_glitch_rate_dropouts_and_outliers():
    truth = simulate_truth(["sand_can"], 40, 5, CLEAN)
    noisy = measure_truth(truth, 1, SensorConfig(glitch_prob=0.0, noise_std=0.002))
    resid = np.concatenate([tr.p - tr.p_true for tr in noisy])
    assert resid.std() == pytest.approx(0.002, rel=0.05)
    glitchy = measure_truth(truth, 1, SensorConfig())
    rate = np.mean([glitch_rate(tr.p) for tr in glitchy])
    assert 0.2 < rate < 0.3
    assert np.mean([glitch_rate(tr.p) for tr in measure_truth(truth, 1, SensorConfig.clean())]) < 0.02
    p_half, v_half = truth.half_grid(0)
    n = int(truth.n_samples[0])
    t, p, kept = measure(p_half, v_half, n, np.random.default_rng(0), SensorConfig(dropout_prob=0.3))
    assert 0.5 * n < t.size < 0.9 * n and kept[0] == 0 and kept[-1] == n - 1
    np.testing.assert_allclose(t, kept / 120.0)
    _, p_out, _ = measure(p_half, v_half, n, np.random.default_rng(0),
                          SensorConfig(outlier_prob=0.2, noise_std=0.0, glitch_prob=0.0))
    jumps = np.linalg.norm(p_out - p_half[: 2 * n - 1 : 2], axis=1)
    assert 0.05 * n < np.sum(jumps >= 0.02) < 0.4 * n and np.all((jumps < 1e-9) | (jumps >= 0.02))


def test_sensor_config_rejects_bad_values():
    with pytest.raises(ValueError, match="glitch_prob"):
        SensorConfig(glitch_prob=1.5)
    with pytest.raises(ValueError, match="noise_std"):
        SensorConfig(noise_std=-1.0)


def test_simulated_pds_spans_the_real_range():
    ds = generate(8, 0)
    means = {name: np.mean([pds(tr) for tr in trs]) for name, trs in ds.by_object().items()}
    values = np.array(list(means.values()))
    assert values.min() <= 0.05 and values.max() >= 0.6
    assert np.sum(values > 0.25) >= 5


def test_load_builtin_is_deterministic_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("OIPP_CACHE", str(tmp_path))
    first = load_builtin(2, 3)
    assert len(list(tmp_path.glob("sim-*/manifest.json"))) == 1
    second = load_builtin(2, 3)
    fresh = load_builtin(2, 3, use_cache=False)
    assert first.name == "sim" and len(first) == 2 * len(CATALOGUE)
    assert first.objects == list(CATALOGUE)
    for a, b, c in zip(first, second, fresh, strict=True):
        assert (a.label, a.copy_id, a.source) == (b.label, 0, "sim") == (c.label, 0, "sim")
        assert a.has_truth and b.has_truth
        np.testing.assert_array_equal(a.p, b.p)
        np.testing.assert_array_equal(b.v_true, c.v_true)
    assert [tr.throw_id for tr in first.by_object()["ball"]] == [0, 1]


def test_shipped_toml_equals_the_defaults_and_bad_keys_are_named():
    assert load_world_config(CONFIG_FILE) == WorldConfig()
    assert load_world_config() == WorldConfig()  # the packaged file is the default
    with pytest.raises(WorldConfigError, match="noise"):
        config_from_dict({"sensor": {"noise": 0.1}})
    with pytest.raises(WorldConfigError, match="wind"):
        config_from_dict({"wind": {}})
    assert config_from_dict({"sensor": {"noise_std": 0.003}}).sensor.noise_std == 0.003
