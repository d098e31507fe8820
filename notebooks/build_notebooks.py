"""Write the project's notebooks from their cell sources.

``python notebooks/build_notebooks.py [--execute]``: keeping the sources here keeps the
notebooks reviewable as plain Python; ``--execute`` runs them (nbclient) so that the committed
files show their tables and plots. The tests execute every ``.ipynb`` again.
"""

import sys
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = """\
import os
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

warnings.simplefilter("ignore")
DATA = Path(os.environ.get("OIPP_SHARED_DATA", Path.cwd().resolve().parent.parent / "shared" / "data"))
REAL = DATA / "oipp-real"
print("real recordings:", REAL if REAL.is_dir() else "absent, using the simulator")"""

ESTIMATORS = [
    new_markdown_cell("""# Comparing estimators: EKF-physics, Newton and learned predictors

The drag-plus-lift EKF (`oipp_est.ekf`) filters each throw causally; `ekf-physics` rolls its
estimate forward to the catching plane, `newton` fits a gravity-known parabola with RANSAC
(Forrai et al., ICRA 2023); `oipp-nae` and `residual` are the shipped learned checkpoints
(trained on the simulator only, so on real recordings this is a sim-to-real test). All are
evaluated on the same queries: impact error (IE) against steps to impact k. The real OIPP
recordings are used when `../shared/data` is present, the built-in simulator otherwise.
Small on purpose: a few objects, test throws only."""),
    new_code_cell(SETUP),
    new_code_cell("""\
from oipp_est.data.loaders import load
from oipp_est.data.split import make_split, subset

if REAL.is_dir():
    ds = load(REAL, "oipp-csv", plane_height=0.63).dataset.select(["ball", "carpet", "boomerang"])
else:
    from oipp_est.world.builtin import load_builtin
    ds = load_builtin(throws_per_object=10).select(["ball", "carpet", "boomerang"])
split = make_split(ds, seen=ds.objects, unseen=(), seed=0)
test = subset(ds, split, "test")
print(len(test), "test throws of", test.objects)"""),
    new_code_cell("""\
from oipp_ctrl.registry import make_predictor
from oipp_est.evaluation import EvalConfig, evaluate, table

config = EvalConfig(plane_height=0.63, ks=(1, 5, 10, 20, 30, 40, 50, 60))
# learned models: the shipped checkpoints, trained on the simulator only
predictors = {name: make_predictor(name) for name in ("newton", "ekf-physics", "oipp-nae", "residual")}
result = evaluate(predictors, {"seen": list(test)}, config)
print(table(result))"""),
    new_code_cell("""\
fig, ax = plt.subplots(figsize=(6, 3.5))
for name, entry in result["predictors"].items():
    ks = sorted(int(k) for k in entry["seen"])
    ax.plot(ks, [entry["seen"][str(k)] for k in ks], marker="o", label=name)
ax.set_xlabel("steps to impact k (1/120 s)")
ax.set_ylabel("mean IE (m)")
ax.invert_xaxis()
ax.legend()
ax.set_title("Impact error against steps to impact")
plt.show()"""),
    new_markdown_cell("""## Inside the filter: velocity and innovation consistency on one throw

Finite differences of the raw positions turn the recordings' timing glitches into velocity
jumps; the EKF's velocity stays smooth. The NIS of each update is compared with the 95 %
chi-square bound for 3 degrees of freedom."""),
    new_code_cell("""\
from scipy.stats import chi2

from oipp_est.ekf import EKFConfig, run_filter

tr = test[0]
run = run_filter(tr.t, tr.p, EKFConfig.preset("real" if REAL.is_dir() else "sim"))
states, _ = run.outputs()
fd = np.diff(tr.p, axis=0) / np.diff(tr.t)[:, None]
fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
a1.plot(tr.t[1:], fd[:, 2], ".", ms=3, label="finite difference")
a1.plot(tr.t, states[:, 5], label="EKF")
a1.set_xlabel("t (s)"); a1.set_ylabel("v_z (m/s)"); a1.legend(); a1.set_title(tr.label)
a2.plot(tr.t, run.nis, ".", ms=3)
a2.axhline(chi2.ppf(0.95, 3), color="k", ls="--", label="95 % chi2(3)")
a2.set_yscale("log"); a2.set_xlabel("t (s)"); a2.set_ylabel("NIS"); a2.legend()
plt.show()
print("share of updates inside the 95 % bound:", np.nanmean(run.nis < chi2.ppf(0.95, 3)).round(3))"""),
]

CONTROLLERS = [
    new_markdown_cell("""# Comparing controllers: PID, P and MPC under two protocols

The closed loop of `oipp_ctrl.catching`: EKF -> predictor -> controller -> planar base. The
*paper* protocol (start within 0.3 m of the impact, speed norm 2.5 m/s, nothing else) and the
*quadruped* protocol (start within 1.0 m, acceleration limit 4 m/s^2, 30 ms latency). The
controllers: the authors' PID gains (`pid-paper`), the PID tuned per protocol (`pid`,
`oipp sweep --config tune_pid`), a tuned plain P (`p`) and the OSQP MPC (`mpc`). The predictions of
every tick are computed once per throw and reused by every controller and trial. Small on
purpose: three objects, their test throws, 8 trials per object."""),
    new_code_cell(SETUP),
    new_code_cell("""\
from oipp_ctrl.catching import (CatchConfig, bound_rates, oracle_predictions, predict_cases, prepare_case,
                                run_controller, success_rates, trial_starts)
from oipp_ctrl.protocol import load_protocol
from oipp_ctrl.registry import make_controller, make_predictor
from oipp_ctrl.robot import RobotConfig
from oipp_est.data.loaders import load
from oipp_est.data.split import make_split, subset
from oipp_est.ekf import EKFConfig, observe_many

%matplotlib inline
# (oipp_ctrl's report module selects the Agg backend for the CLI; the notebook shows its plots inline)
if REAL.is_dir():
    ds = load(REAL, "oipp-csv", plane_height=0.63).dataset.select(["ball", "carpet", "boomerang"])
    ekf = EKFConfig.preset("real")
else:
    from oipp_est.world.builtin import load_builtin
    ds = load_builtin(throws_per_object=10).select(["ball", "carpet", "boomerang"])
    ekf = EKFConfig.preset("sim")
split = make_split(ds, seen=ds.objects, unseen=(), seed=0)
test = [tr for tr in subset(ds, split, "test") if tr.copy_id == 0]
cases = [c for c in (prepare_case(tr, "seen", CatchConfig()) for tr in test) if c is not None]
trajs = [tr for tr in test if prepare_case(tr, "seen", CatchConfig()) is not None]
observations = observe_many(trajs, ekf)
predictions = {"oracle": [oracle_predictions(c) for c in cases],
               "ekf-physics": predict_cases(make_predictor("ekf-physics", ekf=ekf), cases, observations, 0.63)}
print(len(cases), "test throws of", sorted({c.object_name for c in cases}))"""),
    new_code_cell("""\
CONTROLLER_NAMES = ("pid-paper", "pid", "p", "mpc")
results, paths = {}, {}
for protocol in ("paper", "quadruped"):
    spec = load_protocol(protocol)
    robot = RobotConfig(**{**spec["robot"], "accel_limit": spec["robot"]["accel_limit"] or None})
    catch = {k: v for k, v in spec["catch"].items() if k != "objects_per_group"}
    config = CatchConfig(**{**catch, "trials_per_object": 8})
    starts = trial_starts(cases, config)
    results[protocol] = {"bound": bound_rates(cases, starts, robot, config.radii)["seen"]}
    for pred in predictions:
        for ctrl in CONTROLLER_NAMES:
            out = run_controller(cases, predictions[pred], starts,
                                 lambda c=ctrl, s=spec, r=robot: make_controller(c, r, s), robot)
            results[protocol][f"{pred}/{ctrl}"] = success_rates(cases, out["miss"], config.radii)["seen"]
            paths[(protocol, pred, ctrl)] = out["paths"][0]
for protocol, rows in results.items():
    print(protocol, "protocol: success at r = 0.05 / 0.10 / 0.15 / 0.20")
    for key, rates in rows.items():
        print(f"  {key:22s}", " ".join(f"{v:.2f}" for v in rates.values()))"""),
    new_markdown_cell("""## The base against the impact estimates over time (first test throw)

Distance of the EKF-physics estimate (dashed) and of each base to the true impact point;
the vertical line is the impact. Under the quadruped protocol the PIDs arrive late or
overshoot (the acceleration limit and the delay), the MPC plans its braking. The full tables
(9 predictors, 100 trials per object) are in `docs/results/`."""),
    new_code_cell("""\
case = cases[0]
est = np.linalg.norm(predictions["ekf-physics"][0].points - case.impact, axis=1)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
for ax, protocol in zip(axes, ("paper", "quadruped")):
    ax.plot(case.t_ticks, est, "k--", lw=1, label="EKF-physics estimate")
    for ctrl in CONTROLLER_NAMES:
        path = paths[(protocol, "ekf-physics", ctrl)]
        t = np.append(case.t_ticks, case.t_ticks[-1] + 1 / 120)
        ax.plot(t, np.linalg.norm(path - case.impact, axis=1), label=f"base: {ctrl}")
    ax.axvline(case.t_impact, color="k", lw=0.8)
    ax.set_yscale("symlog", linthresh=0.05)
    ax.set_title(f"{protocol} protocol, {case.label}")
    ax.set_xlabel("time after the first tick (s)")
axes[0].set_ylabel("distance to the true impact (m)")
axes[1].legend(fontsize=7)
plt.show()"""),
    new_markdown_cell("## Success rate against basket radius"),
    new_code_cell("""\
radii = CatchConfig().radii
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
for ax, (protocol, rows) in zip(axes, results.items()):
    for key, rates in rows.items():
        style = "k:" if key == "bound" else ("-" if key.startswith("ekf") else "--")
        ax.plot(radii, list(rates.values()), style, marker="o", ms=3, label=key)
    ax.set_title(f"{protocol} protocol")
    ax.set_xlabel("basket radius r (m)")
axes[0].set_ylabel("success rate")
axes[1].legend(fontsize=6)
plt.show()"""),
]


def write(name: str, cells: list, execute: bool = False) -> Path:
    """Write one notebook with a python3 kernel spec, executed in place when asked."""
    nb = new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                            "language": "python"}})
    if execute:
        from nbclient import NotebookClient

        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}).execute()
    path = HERE / name
    nbformat.write(nb, path)
    return path


if __name__ == "__main__":
    run = "--execute" in sys.argv[1:]
    print(write("estimators.ipynb", ESTIMATORS, run))
    print(write("controllers.ipynb", CONTROLLERS, run))
