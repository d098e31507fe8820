"""Monte Carlo NEES / NIS / whiteness on throws drawn from the filter's own model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from oipp_est.consistency import chi2_band, consistency_report, simulate_model
from oipp_est.ekf import EKFConfig
from oipp_est.ekf_batch import run_filter_batch

RUNS = 100
STEPS = 100
CFG = EKFConfig(pos_std=0.003, timing_std=0.002, accel_std=1.0, drag_rw_std=0.05, lift_rw_std=0.05)
X0 = np.array([0.0, 0.0, 1.5, 3.0, 0.5, 3.0, 0.05, 0.0, 0.0, 0.0])
P0 = np.diag(np.r_[[0.01] * 3, [0.3] * 3, [0.03], [0.05] * 3] ** 2)


@pytest.fixture(scope="module")
def simulated():
    return simulate_model(X0, P0, STEPS, RUNS, CFG, np.random.default_rng(7))


def _report(simulated, cfg):
    t, x_true, z = simulated
    runs = run_filter_batch([t] * RUNS, list(z), cfg, priors=[(X0, P0)] * RUNS)
    return consistency_report(x_true, runs)


def test_chi2_band_matches_design_value():
    lo, hi = chi2_band(6, 100)
    assert lo == pytest.approx(5.34, abs=0.01) and hi == pytest.approx(6.70, abs=0.01)


def test_tuned_filter_is_consistent(simulated):
    rep = _report(simulated, CFG)
    assert rep.nees_inside >= 0.9 and rep.nis_inside >= 0.9
    assert abs(rep.autocorrelation) <= rep.autocorrelation_bound
    assert rep.passed


def test_mistuned_filter_fails(simulated):
    small_q = dataclasses.replace(CFG, accel_std=CFG.accel_std / 10, drag_rw_std=CFG.drag_rw_std / 10,
                                  lift_rw_std=CFG.lift_rw_std / 10)  # Q 100x too small
    rep = _report(simulated, small_q)
    assert not rep.passed
    assert rep.nees_inside < 0.9
