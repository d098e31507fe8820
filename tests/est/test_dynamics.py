"""Flight model: closed forms and Jacobians against central finite differences."""

from __future__ import annotations

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.types import DT, GRAVITY


def _fd(f, x, eps=1e-6):
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def _state(rng):
    return np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 4, 3), [0.3], rng.normal(0, 0.2, 3)])


def test_acceleration_closed_form():
    v = np.array([3.0, 0.0, 4.0])
    assert np.allclose(dyn.acceleration(v, 0.0, np.zeros(3)), GRAVITY)
    drag = dyn.acceleration(v, 0.2, np.zeros(3)) - GRAVITY
    assert np.allclose(drag, -0.2 * 5.0 * v)
    lift = dyn.acceleration(v, 0.0, np.array([0.0, 0.1, 0.0])) - GRAVITY
    assert np.allclose(lift, 5.0 * np.cross([0.0, 0.1, 0.0], v))
    assert abs(lift @ v) < 1e-12


def test_derivative_jacobian_matches_finite_differences(rng):
    for _ in range(5):
        x = _state(rng)
        assert np.allclose(dyn.derivative_jacobian(x), _fd(dyn.derivative, x), atol=1e-6)


def test_rk4_jacobian_matches_finite_differences(rng):
    for h in (DT, 0.05):
        x = _state(rng)
        nxt, F = dyn.rk4_step_jacobian(x, h)
        assert np.allclose(nxt, dyn.rk4_step(x, h))
        assert np.allclose(F, _fd(lambda y, h=h: dyn.rk4_step(y, h), x), atol=1e-7)


def test_output_jacobian_matches_finite_differences(rng):
    x = _state(rng)
    s, J = dyn.output_state(x)
    assert np.allclose(s[6:], dyn.acceleration(x[3:6], x[6], x[7:]))
    assert np.allclose(J, _fd(lambda y: dyn.output_state(y)[0], x), atol=1e-6)


def test_batched_matches_single(rng):
    xs = np.stack([_state(rng) for _ in range(4)])
    nxt, F = dyn.rk4_step_jacobian(xs, DT)
    for i in range(4):
        a, b = dyn.rk4_step_jacobian(xs[i], DT)
        assert np.allclose(nxt[i], a) and np.allclose(F[i], b)


def test_rk4_is_exact_on_the_ballistic_parabola():
    x = np.array([0.0, 0.0, 1.5, 3.0, 1.0, 4.0, 0.0, 0.0, 0.0, 0.0])
    t = 0.0
    for _ in range(60):
        x = dyn.rk4_step(x, DT)
        t += DT
    p = np.array([0.0, 0.0, 1.5]) + np.array([3.0, 1.0, 4.0]) * t + 0.5 * GRAVITY * t**2
    assert np.allclose(x[:3], p, atol=1e-12)


def test_at_rest_jacobian_is_finite():
    x = np.zeros(dyn.AUG_DIM)
    x[6] = 0.3
    assert np.isfinite(dyn.derivative_jacobian(x)).all()
