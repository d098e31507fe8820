"""The three drivers of the EKF core give the same filter: filterpy reference, batched, online.

Every throw below is filtered by :func:`oipp_est.ekf.run_filter` (filterpy, the reference),
by :func:`oipp_est.ekf_batch.run_filter_batch` (all throws of a preset in one call, so that
padding and masks are exercised), by :func:`oipp_est.ekf_online.run_online` and by
:class:`oipp_est.ekf_online.OnlineEKF` fed sample by sample; every field of each
``FilterRun`` and of each ``Posterior`` must equal the reference's to 1e-9. The NIS is
compared to 1e-9 plus 1e-12 relative: on a 5 m outlier it reaches ~1e7, where 1e-9 is below
one ulp.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig, initial_prior, run_filter
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.ekf_online import OnlineEKF, run_online
from oipp_est.types import DT
from tests.synth import drag_throw, parabola

ATOL = 1e-9
NIS_RTOL = 1e-12
FIELDS = ("x", "P", "x_prior", "P_prior", "F", "innovation", "S", "nis", "accepted")
PRESETS = ("real", "sim")
MISSING = [5, 12, 13, 60]
OUTLIERS = [30, 45]


def _throws() -> dict[str, tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]]:
    """name -> (t (N,) s, z (N, 3) m, explicit prior or None); each exercises one branch."""
    rng = np.random.default_rng(20)
    t, z = drag_throw(0.2, n=110).noisy(0.002, rng)
    out = {"clean": (t, z, None)}
    t_par, p_par, *_ = parabola(n=90)
    out["noiseless parabola"] = (t_par, p_par, None)
    out["lift"] = (*drag_throw(0.1, n=100, lift=(0.05, -0.1, 0.02)).noisy(0.002, rng), None)
    z_missing = z.copy()
    z_missing[MISSING] = np.nan
    out["missing frames"] = (t, z_missing, None)
    keep = np.r_[0:20, 24:50, 57 : t.size]  # gaps of 4 and 7 frames: several RK4 substeps
    out["gaps"] = (t[keep], z[keep], None)
    z_out = z.copy()
    z_out[OUTLIERS] += np.array([[0.0, 0.4, 0.0], [0.3, 0.0, -0.2]])
    out["outliers"] = (t, z_out, None)
    z_relock = z.copy()
    z_relock[50:70] += np.array([0.0, 5.0, 0.0])  # 5 m off for 20 samples: re-locked there and back
    out["5 m outlier run"] = (t, z_relock, None)
    z_jump = z.copy()
    z_jump[50:] += np.array([0.0, 1.0, 0.0])  # persists: re-locked once
    out["lasting jump"] = (t, z_jump, None)
    out["jittered stamps"] = (t + rng.uniform(-0.3, 0.3, t.size) * DT, z, None)
    z_mixed = z_missing.copy()
    z_mixed[40] += 0.5
    z_mixed[70:80] -= 5.0
    keep = np.r_[0:25, 31 : t.size]
    t_mixed = (t + rng.uniform(-0.2, 0.2, t.size) * DT)[keep]
    out["all glitches"] = (t_mixed, z_mixed[keep], None)
    for name in ("clean", "all glitches"):
        t_p, z_p, _ = out[name]
        x0, P0 = initial_prior(z_p[0], EKFConfig())
        x0[dyn.VEL] = [2.5, 0.3, 3.0]
        x0[dyn.DRAG] = 0.15
        x0[dyn.LIFT] = [0.01, -0.02, 0.0]
        out[f"{name}, explicit prior"] = (t_p, z_p, (x0, 0.3 * P0 + 1e-4 * np.eye(dyn.AUG_DIM)))
    return out


THROWS = _throws()


@cache
def _batch(preset: str) -> dict:
    """The throws of a preset by name, filtered in two batched calls: default priors, explicit priors."""
    cfg = EKFConfig.preset(preset)
    default = [n for n, (_, _, prior) in THROWS.items() if prior is None]
    explicit = [n for n, (_, _, prior) in THROWS.items() if prior is not None]
    runs = run_filter_batch([THROWS[n][0] for n in default], [THROWS[n][1] for n in default], cfg)
    runs += run_filter_batch(
        [THROWS[n][0] for n in explicit], [THROWS[n][1] for n in explicit], cfg, [THROWS[n][2] for n in explicit]
    )
    return dict(zip(default + explicit, runs, strict=True))


def _close(a, b, field: str) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    if a.dtype == bool or b.dtype == bool:
        return bool(np.array_equal(a, b))
    rtol = NIS_RTOL if field == "nis" else 0.0
    return bool(np.allclose(a, b, atol=ATOL, rtol=rtol, equal_nan=True))


def _check_branch(name: str, t: np.ndarray, ref, cfg: EKFConfig) -> None:
    """The throw takes the branch it is named after (so that equality there means something)."""
    relocked = ref.accepted & (ref.nis > cfg.gate)
    if name == "missing frames":
        assert np.isnan(ref.nis[MISSING]).all() and not ref.accepted[MISSING].any()
    if name == "outliers":
        assert not ref.accepted[OUTLIERS].any()
    if name == "5 m outlier run":
        k = cfg.max_rejects
        assert not ref.accepted[50 : 50 + k].any() and relocked[50 + k] and relocked[70 + k]
    if name == "lasting jump":
        assert relocked[50 + cfg.max_rejects]
    if name.startswith("all glitches"):
        assert relocked.any() and np.isnan(ref.nis).any() and np.diff(t).max() > 2 * cfg.dt
    if name == "gaps":
        assert np.diff(t).max() > 2 * cfg.dt and not np.allclose(ref.F[21], ref.F[20])
    if name == "jittered stamps":
        assert np.ptp(np.diff(t)) > 0.3 * DT


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("name", list(THROWS))
def test_reference_batch_and_online_filters_are_equal(preset, name):
    cfg = EKFConfig.preset(preset)
    t, z, prior = THROWS[name]
    ref = run_filter(t, z, cfg, prior=prior)
    _check_branch(name, t, ref, cfg)

    for driver, run in (("batch", _batch(preset)[name]), ("run_online", run_online(t, z, cfg, prior=prior))):
        for field in FIELDS:
            a, b = getattr(ref, field), getattr(run, field)
            assert _close(a, b, field), (driver, field, np.nanmax(np.abs(np.asarray(a, float) - np.asarray(b, float))))

    s_ref, cov_ref = ref.outputs()
    kf = OnlineEKF(cfg, prior)
    for k in range(t.size):
        post = kf.step(t[k], z[k])
        got = {
            "t": post.t,
            "s": post.s,
            "cov": post.cov,
            "x": post.x,
            "P": post.P,
            "innovation": post.innovation,
            "S": post.S,
            "nis": post.nis,
            "accepted": post.accepted,
            "x_prior": kf.x_prior,
            "P_prior": kf.P_prior,
            "F": kf.F,
        }
        want = {"t": t[k], "s": s_ref[k], "cov": cov_ref[k], **{f: getattr(ref, f)[k] for f in FIELDS}}
        for field, value in got.items():
            assert _close(want[field], value, field), ("step", k, field)
    assert kf.steps == t.size


def test_the_core_imports_no_other_filter_module():
    """The drivers import the core, never the other way round, and the reference not the batch."""
    root = Path(__file__).resolve().parents[2] / "oipp_est"

    def runtime_imports(module: str) -> set[str]:
        tree = ast.parse((root / f"{module}.py").read_text())
        found = set()
        for node in tree.body:  # module level only: ``if TYPE_CHECKING`` blocks are not imports at run time
            if isinstance(node, ast.ImportFrom) and node.module:
                found.add(node.module)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
        for node in ast.walk(tree):  # imports inside functions count too
            if isinstance(node, ast.FunctionDef):
                for sub in ast.walk(node):
                    if isinstance(sub, ast.ImportFrom) and sub.module:
                        found.add(sub.module)
        return found

    core = runtime_imports("ekf_core")
    assert not core & {"oipp_est.ekf", "oipp_est.ekf_batch", "oipp_est.ekf_online"}
    assert "oipp_est.ekf_batch" not in runtime_imports("ekf")
    assert "oipp_est.ekf_core" in runtime_imports("ekf")
