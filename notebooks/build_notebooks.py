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
