"""Training: data preparation (split, augmentation, causal EKF), the loop, early stopping, resume.

Data: the seen objects' *train* throws, augmented (``augment_copies`` rigid copies each),
run through the causal EKF (``oipp_est.ekf.observe_many``; :func:`default_observe` runs the
format's preset, the one ``oipp evaluate`` uses for it, or a given config); validation on the
seen objects' *val* throws (not augmented). The split (objects and throw ids) and the filter
config (as a dict of its fields, :class:`FilterObserve`) are stored in the checkpoint, and the
checkpoint's predictor filters with that config.

Loop: Adam; each epoch draws ``windows_per_epoch`` random training windows (all of them when
0) and cuts them into batches of ``batch_size``. With ``bucket_by_k`` the drawn windows are
sorted by steps to impact before batching (batches shuffled afterwards), so that a rollout
batch costs its own longest K rather than the global one. After each epoch the mean impact
error (m) of a fixed random sample of ``val_windows`` validation windows is measured with the
prediction code itself; the learning rate is multiplied by ``lr_factor`` after ``lr_patience``
epochs without improvement (``ReduceLROnPlateau``), the best weights are kept and training
stops after ``patience`` epochs without improvement or after ``max_epochs``: both count
epochs, so the same config, data and seed give the same checkpoint, byte for byte, at any
load, and, on the portable kernels of :mod:`oipp_learn.kernels`, on any x86-64 machine with
the same library releases. ``max_minutes`` (0 = none, the shipped configs) is only a safety stop:
when it ends a run, the run is reported as cut short by the clock (``stop_reason``
``"safety time cap"``, a warning), since its result then depends on the machine's speed.

Outputs beside the checkpoint ``CKPT``: ``CKPT`` (best weights, no optimiser state),
``CKPT.state.pt`` (resume state: last weights, optimiser, history, best weights), the loss curves
``CKPT.png`` and the run's config ``CKPT.json``.
"""

from __future__ import annotations

import copy
import hashlib
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from oipp_est.data.formats import PAPER_PLANE_HEIGHT, ekf_config
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.forecast import answers_with_residuals
from oipp_est.outputs import write_json
from oipp_est.progress import progress as progress_bar
from oipp_est.types import DataError, Dataset, ImpactBatch, Observation, Split, Trajectory
from oipp_learn.checkpoint import filter_config_dict, filter_config_of, load_checkpoint, save_checkpoint
from oipp_learn.fusion import FUSION_NAME, RECOMMENDED, fit_queries, fit_table, inner_groups, inner_split
from oipp_learn.kernels import not_portable_message, training_kernels
from oipp_learn.losses import LossConfig, TorchBatch, compute_loss
from oipp_learn.models import ImpactNet, build_model
from oipp_learn.predictor import LearnedPredictor, predict_windows
from oipp_learn.windows import Normalizer, ThrowBank, WindowConfig

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""Where the named run configs live (``train_cpu.toml``, ``train_paper.toml``)."""

ObserveFn = Callable[[Sequence[Trajectory]], list[Observation]]


@dataclass(frozen=True)
class TrainConfig:
    """Run configuration of one training (defaults = the ``cpu`` config)."""

    history: int = 15
    """History window length L, samples."""
    plane_height: float = PAPER_PLANE_HEIGHT
    """Catching plane height h, m."""
    max_future: int = 200
    """Longest stored future and longest rollout, steps."""
    batch_size: int = 64
    """Windows per optimiser step."""
    lr: float = 2e-3
    """Adam learning rate of DPE and OIPP-* models (and residual)."""
    lr_nae: float = 2e-3
    """Adam learning rate of the NAE baseline."""
    max_epochs: int = 60
    """Most epochs (the normal end of a run that does not stop early)."""
    windows_per_epoch: int = 2048
    """Training windows drawn per epoch; 0 = every window once."""
    val_windows: int = 256
    """Validation windows scored after each epoch (fixed random sample); 0 = all."""
    patience: int = 25
    """Epochs without validation improvement before stopping."""
    max_minutes: float = 0.0
    """Safety stop on the wall clock of one invocation, minutes; 0 = none (see module docstring)."""
    augment_copies: int = 3
    """Rigid copies per training throw (paper: 3)."""
    norm_windows: int = 8192
    """Training windows used to fit the normalisation statistics."""
    nae_horizon: int = 40
    """Fixed horizon of the NAE baseline's autoregressive loss, steps."""
    tti_weight: float = 1.0
    """Weight of the DPE-type time-to-impact term."""
    bucket_by_k: bool = True
    """Sort each epoch's windows by K before batching (rollout cost), see module docstring."""
    threads: int = 1
    """torch intra-op threads; 0 leaves torch's default."""
    grad_clip: float = 1.0
    """Largest global gradient norm per step (normalised-loss units); 0 = no clipping."""
    lr_factor: float = 0.5
    """Learning-rate factor after ``lr_patience`` epochs without validation gain; 1 = constant."""
    lr_patience: int = 5
    """Epochs without validation improvement before the learning rate is reduced."""
    fusion_net: str = "dpe"
    """Network of the ``oipp-fusion`` model (its early member)."""
    fusion_groups: int = 3
    """Groups of seen objects of the fusion's inner leave-objects-out fit."""
    fusion_late: str = "ekf-drift"
    """Late member of the fusion: ``"ekf-drift"`` (EKF-physics with the side drift of
    :mod:`oipp_est.drift` fitted on the training throws), ``"ekf-physics"`` or a model name
    (e.g. ``"residual"``), trained alongside."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_epochs", "history", "max_future"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.lr_nae <= 0:
            raise ValueError("TrainConfig learning rates must be > 0")

    @classmethod
    def from_toml(cls, path: str | Path) -> TrainConfig:
        """Read a TOML file of field names (:func:`oipp_est.config.load_config`): an unknown key or a
        value of the wrong type raises :class:`oipp_est.config.ConfigError` naming file and key."""
        from oipp_est.config import load_config

        return load_config(cls, path)

    @classmethod
    def named(cls, name_or_path: str) -> TrainConfig:
        """``"cpu"`` / ``"paper"`` (``oipp_learn/configs/train_<name>.toml``) or a TOML path."""
        if name_or_path in ("cpu", "paper"):
            return cls.from_toml(CONFIG_DIR / f"train_{name_or_path}.toml")
        return cls.from_toml(name_or_path)

    def read_by(self, model: str) -> dict:
        """The fields (as :func:`dataclasses.asdict`) that training ``model`` reads: every one
        but the fusion's own (:data:`FUSION_FIELDS`), which only ``oipp-fusion`` reads."""
        return fields_read_by(asdict(self), model)

    def window(self) -> WindowConfig:
        """The window geometry of this run."""
        return WindowConfig(self.history, self.plane_height, self.max_future)

    def losses(self) -> LossConfig:
        """The loss weights of this run."""
        return LossConfig(self.nae_horizon, self.tti_weight)


@dataclass
class PreparedData:
    """Training and validation windows of one dataset and split, and how they were made."""

    train: ThrowBank
    val: ThrowBank
    split: Split
    source: dict
    dataset: Dataset | None = None
    """The whole dataset (the fusion model prepares inner splits of it)."""
    observe: ObserveFn | None = None
    """The filter that made the states."""
    observe_key: str = ""
    cache_dir: Path | None = None
    filter_config: EKFConfig | None = None
    """The EKF config of ``observe`` (stored in the checkpoint); None: states from another source."""


FUSION_FIELDS = ("fusion_net", "fusion_groups", "fusion_late")
"""Fields of :class:`TrainConfig` that only the fusion model's training reads."""


FORMER_DEFAULTS = {"fusion_late": "ekf-physics"}
"""Fields whose default has changed, with the value of a run written before the field existed."""


def stored_config(stored: Mapping | None) -> dict:
    """A checkpoint's stored training config with every field: one it lacks was added later, and
    the run had its default then (:data:`FORMER_DEFAULTS`) or, for the others, now."""
    return asdict(TrainConfig()) | FORMER_DEFAULTS | dict(stored or {})


def fields_read_by(config: Mapping, model: str) -> dict:
    """The entries of a stored training config that training ``model`` reads (see
    :meth:`TrainConfig.read_by`): a network is the same whatever fusion it might be part of."""
    fusion = model in (FUSION_NAME, RECOMMENDED)
    return {k: v for k, v in config.items() if fusion or k not in FUSION_FIELDS}


def split_to_dict(split: Split) -> dict:
    """A :class:`Split` as plain lists (checkpoint / JSON)."""
    return {
        "seen": list(split.seen),
        "unseen": list(split.unseen),
        **{part: {o: list(ids) for o, ids in getattr(split, part).items()} for part in ("train", "val", "test")},
    }


@dataclass(frozen=True)
class FilterObserve:
    """The causal EKF of ``oipp_est.ekf`` with one configuration, as an observe function.

    :func:`prepare_data` reads ``config`` from it, so the checkpoint stores the filter.
    """

    config: EKFConfig = field(default_factory=EKFConfig)
    chunk: int = 1024
    """Throws filtered per batched call (progress is shown per chunk; each throw is filtered on its own)."""

    def __call__(self, trajs: Sequence[Trajectory]) -> list[Observation]:
        trajs = list(trajs)
        out: list[Observation] = []
        with progress_bar(total=len(trajs), desc="filter training throws", unit="throw") as bar:
            for lo in range(0, len(trajs), self.chunk):
                out += observe_many(trajs[lo : lo + self.chunk], self.config)
                bar.update(len(trajs[lo : lo + self.chunk]))
        return out


def default_observe(fmt: str, config: EKFConfig | None = None) -> tuple[FilterObserve, str]:
    """The causal EKF of ``oipp_est.ekf`` for ``fmt``'s throws (the format's preset,
    :func:`oipp_est.data.formats.ekf_config`: ``sim`` for the simulator, ``real`` for the
    recordings; ``config`` instead where given), and the text that names it (cache key,
    ``data["ekf"]`` of the checkpoint: ``default`` for the format's preset, else ``custom``).

    The format's preset is what ``oipp evaluate``, ``oipp cv`` and the catching simulation
    filter that format's throws with, so the learned models see at prediction time the same
    kind of states they were trained on. The checkpoint stores the filter and its predictor
    filters with it.
    """
    own = ekf_config(fmt)
    config = own if config is None else config
    label = "default" if config == own else "custom"
    return FilterObserve(config), f"{label} ({fmt} data): {config!r}"


def cached_observe(trajs: Sequence[Trajectory], observe: ObserveFn, key: str, cache_dir: Path | None) -> list:
    """``observe(trajs)``, with the states cached as one npz under ``cache_dir`` (when given)."""
    if cache_dir is None:
        return observe(trajs)
    labels = "|".join(f"{tr.label}:{tr.n}:{tr.p[-1].round(6).tolist()}" for tr in trajs)
    digest = hashlib.sha1((key + labels).encode()).hexdigest()[:16]
    file = Path(cache_dir) / f"ekf-{digest}.npz"
    if file.is_file():
        with np.load(file) as data:
            return [Observation(tr.t, tr.p, data[f"s{i}"], None, tr.object_name) for i, tr in enumerate(trajs)]
    obs = observe(trajs)
    file.parent.mkdir(parents=True, exist_ok=True)
    np.savez(file, **{f"s{i}": o.states for i, o in enumerate(obs)})
    return obs


def prepare_data(
    ds: Dataset,
    split: Split,
    cfg: TrainConfig,
    seed: int,
    observe: ObserveFn,
    observe_key: str = "",
    cache_dir: Path | None = None,
    filter_config: EKFConfig | None = None,
) -> PreparedData:
    """Windows of the augmented seen-train throws and of the seen-val throws.

    ``filter_config`` is the EKF config that ``observe`` runs, stored in the checkpoint (default:
    ``observe.config`` for a :class:`FilterObserve`, as :func:`default_observe` returns, else None).
    """
    from oipp_est.data.split import augment, subset

    if filter_config is None and isinstance(observe, FilterObserve):
        filter_config = observe.config

    train_ds = augment(subset(ds, split, "train", "seen"), cfg.augment_copies, np.random.default_rng(seed))
    val_ds = subset(ds, split, "val", "seen")
    if len(train_ds) == 0 or len(val_ds) == 0:
        raise DataError(f"split of {ds.name!r} leaves {len(train_ds)} train / {len(val_ds)} val throws")
    window = cfg.window()
    key = f"{ds.name}|{observe_key}|"
    train = ThrowBank(cached_observe(train_ds.trajectories, observe, key, cache_dir), train_ds.trajectories, window)
    val = ThrowBank(cached_observe(val_ds.trajectories, observe, key, cache_dir), val_ds.trajectories, window)
    source = {"dataset": ds.name, "ekf": observe_key, "excluded": train.excluded + val.excluded}
    return PreparedData(train, val, split, source, ds, observe, observe_key, cache_dir, filter_config)


def epoch_batches(ids: np.ndarray, k: np.ndarray, batch_size: int, bucket: bool, rng: np.random.Generator) -> list:
    """Cut window ids into batches; with ``bucket`` sorted by K first, batch order shuffled."""
    if bucket:
        ids = ids[np.argsort(k[ids], kind="stable")]
    batches = [ids[i : i + batch_size] for i in range(0, ids.size, batch_size)]
    order = rng.permutation(len(batches))
    return [batches[i] for i in order]


def validation_ie(model: ImpactNet, bank: ThrowBank, ids: np.ndarray, max_future: int) -> float:
    """Mean impact error (m) of the windows ``ids`` of ``bank``."""
    b = bank.gather(ids, future=1)
    points, _, _ = predict_windows(model, b.hist, b.plane, max_future)
    return float(np.linalg.norm(points[:, :2] - b.impact[:, :2], axis=1).mean())


def plot_history(history: list[dict], path: Path, title: str) -> None:
    """Loss terms per epoch and the validation error, as a PNG (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    epochs = [h["epoch"] for h in history]
    for term in history[0]["terms"]:
        ax1.plot(epochs, [h["terms"][term] for h in history], label=term)
    ax1.plot(epochs, [h["loss"] for h in history], "k", lw=2, label="total")
    ax1.set(xlabel="epoch", ylabel="training loss (normalised units)", yscale="log", title=title)
    ax1.legend()
    ax2.plot(epochs, [h["val_ie"] for h in history], "C3")
    ax2.set(xlabel="epoch", ylabel="validation mean IE (m)", yscale="log", title="validation")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train_model(
    data: PreparedData,
    model_name: str,
    cfg: TrainConfig,
    out: str | Path,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Train ``model_name`` on ``data``; write the checkpoint ``out`` and its companions.

    Returns the run summary (also written as ``out.json``). ``"oipp-fusion"`` (alias
    ``"recommended"``) is trained by :func:`_train_fusion`.

    An existing run at ``out`` is continued with ``resume`` (which refuses another seed,
    split or model than the stored ones; a run that already ended stays as it is) and started
    again only with ``overwrite``; otherwise :class:`FileExistsError`. The resume state is
    written to a temporary file and renamed, so a kill never leaves a torn state.

    The run is on portable kernels (:mod:`oipp_learn.kernels`: oneDNN off; MKL and ATen as the
    environment set them, recorded as the summary's ``kernels``, with a warning where they
    make the checkpoint depend on the processor), or on the processor's own where
    ``OIPP_KERNELS=native`` asks for them (recorded, no warning).
    """
    with training_kernels() as kernels:
        if kernels["requested"] == "portable" and not kernels["portable"]:
            warnings.warn(not_portable_message(kernels), RuntimeWarning, stacklevel=2)
        if model_name in (FUSION_NAME, RECOMMENDED):
            return _train_fusion(data, cfg, out, seed, resume, progress, overwrite, kernels)
        return _train_network(data, model_name, cfg, out, seed, resume, progress, overwrite, kernels)


def _train_network(data: PreparedData, model_name: str, cfg: TrainConfig, out: str | Path, seed: int, resume: bool,
                   progress: bool, overwrite: bool, kernels: dict) -> dict:
    """:func:`train_model` of one network; ``kernels``: :func:`oipp_learn.kernels.kernel_report` of the run."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    side = out.with_name(out.name + ".state.pt")
    if not resume and not overwrite and (side.exists() or out.exists()):
        raise FileExistsError(f"{out}: a training run exists here; pass --resume to continue it "
                              "or --overwrite to start again")
    stored_filter = filter_config_dict(data.filter_config)
    identity = {"run_model": model_name, "run_seed": seed, "run_split": split_to_dict(data.split),
                "run_filter_config": stored_filter}
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(seed)
    train, val = data.train, data.val
    n_train = len(train.windows)
    norm = Normalizer.fit(train.gather(rng.choice(n_train, min(cfg.norm_windows, n_train), replace=False)))
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = build_model(model_name, norm)
    lr = cfg.lr_nae if model.spec.head == "nae" else cfg.lr
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=cfg.lr_factor, patience=cfg.lr_patience)
    history: list[dict] = []
    best, best_state, bad, start_epoch = float("inf"), copy.deepcopy(model.state_dict()), 0, 0
    if resume:
        if not side.is_file():
            raise FileNotFoundError(f"--resume: no resume state {side}")
        state = torch.load(side, map_location="cpu", weights_only=True)
        for key, value in identity.items():
            if key in state and state[key] != value:
                shown = "another split" if key == "run_split" else f"{key.removeprefix('run_')} {state[key]!r}"
                raise ValueError(f"--resume: {side} holds a run with {shown}, not this one's; "
                                 "resume with the same settings or pass --overwrite")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        history, best, bad = list(state["history"]), float(state["best"]), int(state["bad"])
        best_state, start_epoch = state["best_state"], int(state["epoch"]) + 1
        if state.get("stop_reason") == "early stopping" and bad >= cfg.patience:
            start_epoch = cfg.max_epochs  # the run had ended: nothing left to train
    n_val = len(val.windows)
    val_rng = np.random.default_rng([seed, 1])
    val_ids = np.sort(val_rng.choice(n_val, n_val if cfg.val_windows <= 0 else min(cfg.val_windows, n_val),
                                     replace=False))
    k_all = train.steps_to_impact()
    loss_cfg = cfg.losses()
    t0 = time.monotonic()
    bar = progress_bar(range(start_epoch, cfg.max_epochs), desc=model_name, enabled=progress)
    stop_reason = "max_epochs"
    if resume and start_epoch >= cfg.max_epochs:
        stop_reason = state.get("stop_reason") or "max_epochs"
    for epoch in bar:
        erng = np.random.default_rng([seed, 2, epoch])
        n = n_train if cfg.windows_per_epoch <= 0 else min(cfg.windows_per_epoch, n_train)
        ids = erng.choice(n_train, n, replace=False)
        model.train()
        sums: dict[str, float] = {}
        batches = epoch_batches(ids, k_all, cfg.batch_size, cfg.bucket_by_k, erng)
        for bi in batches:
            loss, parts = compute_loss(model, TorchBatch.of(train.gather(bi)), loss_cfg)
            opt.zero_grad()
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            for term, v in parts.items():
                sums[term] = sums.get(term, 0.0) + v / len(batches)
        model.eval()
        val_ie = validation_ie(model, val, val_ids, cfg.max_future)
        history.append({"epoch": epoch, "loss": sum(sums.values()), "terms": sums, "val_ie": val_ie,
                        "lr": opt.param_groups[0]["lr"]})
        if cfg.lr_factor < 1.0:
            sched.step(val_ie)
        if val_ie < best:
            best, best_state, bad = val_ie, copy.deepcopy(model.state_dict()), 0
        else:
            bad += 1
        bar.set_postfix(loss=f"{history[-1]['loss']:.4f}", val_ie=f"{val_ie:.3f}", best=f"{best:.3f}")
        stopping = bad >= cfg.patience
        tmp = side.with_name(side.name + ".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "history": history, "best": best, "bad": bad, "best_state": best_state, "epoch": epoch,
                    "stop_reason": "early stopping" if stopping else None, **identity}, tmp)
        tmp.replace(side)
        if stopping:
            stop_reason = "early stopping"
            break
        if cfg.max_minutes > 0 and time.monotonic() - t0 > 60 * cfg.max_minutes:
            stop_reason = "safety time cap"
            warnings.warn(f"{model_name}: stopped by the {cfg.max_minutes} min safety cap after {epoch + 1} epochs; "
                          "the checkpoint depends on this machine's speed", RuntimeWarning, stacklevel=2)
            break
    model.load_state_dict(best_state)
    summary = {
        "model": model_name,
        "seed": seed,
        "train_config": asdict(cfg),
        "filter_config": stored_filter,
        "source": data.source,
        "n_train_throws": train.n_throws,
        "n_train_windows": n_train,
        "n_val_windows": int(val_ids.size),
        "epochs": len(history),
        "stop_reason": stop_reason,
        "minutes": (time.monotonic() - t0) / 60,
        "best_val_ie": best,
        "kernels": kernels,
    }
    save_checkpoint(out, model, cfg.window(), filter_config=data.filter_config, train_config=asdict(cfg),
                    split=split_to_dict(data.split), data=data.source, history=history, epoch=len(history),
                    best_val_ie=best, seed=seed)
    if history:
        plot_history(history, out.with_suffix(".png"), f"{model_name} ({stop_reason})")
    write_json(out.with_suffix(".json"), summary, default=str)
    return summary


def _train_fusion(data: PreparedData, cfg: TrainConfig, out: str | Path, seed: int, resume: bool, progress: bool,
                  overwrite: bool, kernels: dict) -> dict:
    """Train ``oipp-fusion`` (:mod:`oipp_learn.fusion`): inner leave-objects-out members, the
    blend fitted on their out-of-object answers, then the members on every seen object.

    The early member is the network ``cfg.fusion_net``; the late one EKF-physics, EKF-drift (its
    side drift fitted, like the networks, on the training throws of the objects each run sees:
    the inner groups' fits never read the held-out group) or, with ``cfg.fusion_late`` a model
    name, that network (trained the same way). Writes ``out`` (the
    fusion checkpoint), ``out.json`` and the members' own runs under ``<out stem>.members/``
    (``inner<g>.pt``, ``late_inner<g>.pt``, ``net.pt``, ``late.pt``, each resumable).
    ``kernels``: the :func:`~oipp_learn.kernels.kernel_report` of the run, for its summary.
    """
    from oipp_est.baselines.physics import DRIFT_NAME, PhysicsConfig, PhysicsPredictor
    from oipp_est.data.split import subset

    if data.dataset is None or data.observe is None:
        raise ValueError("oipp-fusion needs the dataset and the filter: prepare the data with prepare_data")
    out = Path(out)
    members = out.with_name(out.stem + ".members")
    if out.exists() and not (resume or overwrite):
        raise FileExistsError(f"{out}: a training run exists here; pass --resume to continue it "
                              "or --overwrite to start again")
    t0 = time.monotonic()
    learned_late = cfg.fusion_late not in ("ekf-physics", DRIFT_NAME)

    def member(part: PreparedData, name: str, file: str) -> tuple[LearnedPredictor, dict]:
        path = members / file
        started = path.with_name(path.name + ".state.pt").exists()
        run = train_model(part, name, cfg, path, seed=seed, resume=resume and started, progress=progress,
                          overwrite=overwrite)
        model, window, payload = load_checkpoint(path)
        return LearnedPredictor(model, window, filter_config=filter_config_of(payload, path)), payload | {"run": run}

    physics_config = PhysicsConfig(ekf=data.filter_config or EKFConfig())

    def physics(split: Split) -> PhysicsPredictor:
        if cfg.fusion_late != DRIFT_NAME:
            return PhysicsPredictor(physics_config)
        return PhysicsPredictor.with_side_drift(subset(data.dataset, split, "train", "seen"), physics_config)

    groups = inner_groups(data.split.seen, cfg.fusion_groups, seed)
    nets, lates, truths, ttis, residuals, objects, inner = [], [], [], [], [], [], []
    for g, held in enumerate(groups):
        part = prepare_data(data.dataset, inner_split(data.split, held), cfg, seed, data.observe, data.observe_key,
                            data.cache_dir, data.filter_config)
        net, info = member(part, cfg.fusion_net, f"inner{g}.pt")
        late = member(part, cfg.fusion_late, f"late_inner{g}.pt")[0] if learned_late else physics(part.split)
        inner.append({"held_out": list(held), "epochs": info["run"]["epochs"],
                      "best_val_ie": info["run"]["best_val_ie"]}
                     | ({"side_drift": late.config.side_drift} if cfg.fusion_late == DRIFT_NAME else {}))
        trajs = [tr for p in ("train", "val") for tr in subset(data.dataset, data.split, p, "seen")
                 if tr.object_name in held and tr.copy_id == 0]
        obs = cached_observe(trajs, data.observe, f"{data.dataset.name}|{data.observe_key}|", data.cache_dir)
        queries, truth, tti = fit_queries(trajs, obs, cfg.plane_height, cfg.history)
        nets.append(net.predict_many(queries, cfg.plane_height))
        late_answers, residual = answers_with_residuals(late, queries, cfg.plane_height, data.filter_config)
        lates.append(late_answers)
        truths.append(truth)
        ttis.append(tti)
        residuals.append(residual)
        objects.extend(o.object_name for o, _ in queries)
    net_all, late_all = (ImpactBatch(np.concatenate([b.points for b in batch]),
                                     np.concatenate([b.time_to_impact for b in batch])) for batch in (nets, lates))
    table = fit_table(net_all, late_all, np.concatenate(truths), np.concatenate(ttis),
                      residual=np.concatenate(residuals), groups=np.array(objects))
    net, payload = member(data, cfg.fusion_net, "net.pt")
    late_payload, side_drift = None, None
    if cfg.fusion_late == DRIFT_NAME:
        side_drift = physics(data.split).config.side_drift
    if learned_late:
        late_payload = {k: v for k, v in member(data, cfg.fusion_late, "late.pt")[1].items()
                        if k in ("model", "spec", "state_dict", "normalizer", "window")}
    meta = {k: payload[k] for k in ("filter_config", "train_config", "split", "data", "history", "epoch",
                                    "best_val_ie", "seed")}
    n_fit = int(sum(len(t) for t in ttis))
    save_checkpoint(out, net.model, net.window, name=FUSION_NAME, fusion=table.as_dict(), fusion_late=late_payload,
                    fusion_side_drift=side_drift,
                    fusion_fit={"groups": inner, "queries": n_fit, "net": cfg.fusion_net, "late": cfg.fusion_late},
                    **meta)
    summary = {
        "model": FUSION_NAME, "net": cfg.fusion_net, "late": cfg.fusion_late, "seed": seed,
        "train_config": asdict(cfg), "filter_config": filter_config_dict(data.filter_config),
        "source": data.source, "inner": inner, "fit_queries": n_fit, "side_drift": side_drift,
        "table": table.as_dict(), "epochs": payload["run"]["epochs"], "stop_reason": payload["run"]["stop_reason"],
        "best_val_ie": payload["run"]["best_val_ie"], "minutes": (time.monotonic() - t0) / 60,
        "kernels": kernels,
    }
    write_json(out.with_suffix(".json"), summary, default=str)
    return summary
