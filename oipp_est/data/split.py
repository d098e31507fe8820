"""Seen/unseen object lists, per-object train/val/test splits by throw, and augmentation.

Per seen object the *throws* are split 80/10/10 first and augmented after,
so that all copies of one throw stay in one split (augmenting first leaks test throws into
training). Unseen objects are held out whole: every throw of theirs is a test throw.
Augmentation follows the paper (Sec. IV-A): 3 rigid copies per throw, horizontal translation
up to +-0.3 m on both horizontal axes and yaw up to +-10 deg about the vertical axis through
the first sample.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import Literal

import numpy as np

from oipp_est.types import DataError, Dataset, Split, Trajectory

OIPP_REAL_UNSEEN = ("boomerang", "rain_visor", "chip_star")
"""Unseen objects of the real OIPP recordings; each has a dynamically similar seen object:
boomerang ~ soft_frisbee / carpet (lifting), rain_visor ~ cardboard (light plate),
chip_star ~ sand_can / ball (dense, near-ballistic)."""

OIPP_REAL_SIMILAR = {"boomerang": ("soft_frisbee", "carpet"), "rain_visor": ("cardboard",),
                     "chip_star": ("sand_can", "ball")}
"""Unseen real object -> its dynamically similar seen objects, most similar first."""

OIPP_REAL_OBJECTS = ("ball", "basket", "big_sized_plane", "boomerang", "cardboard", "carpet", "chip_star",
                     "empty_bottle", "rain_visor", "sand_can", "soft_frisbee", "styrofoam")
"""The 12 objects of the real OIPP recordings (``../shared/data/oipp-real``)."""

FRACTIONS = (0.8, 0.1, 0.1)
"""Train / validation / test fractions of each seen object's throws."""


def choose_objects(objects: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """The documented (seen, unseen) lists for a dataset's objects, and a line saying why.

    Documented unseen objects: the simulator catalogue's ``UNSEEN_OBJECTS`` and the real OIPP
    recordings' :data:`OIPP_REAL_UNSEEN`. Those present are unseen, every other object is
    seen (undocumented names included, and named in the reason); without any of them every
    object is seen and the reason says so.
    """
    from oipp_est.world.catalogue import SEEN_OBJECTS, UNSEEN_OBJECTS

    names = list(dict.fromkeys(objects))
    present = set(names)
    lists = [(OIPP_REAL_UNSEEN, OIPP_REAL_OBJECTS, "the real OIPP recordings"),
             (UNSEEN_OBJECTS, SEEN_OBJECTS + UNSEEN_OBJECTS, "the simulator catalogue")]
    # the list that names most of the objects decides (the catalogue shares names with the recordings)
    lists.sort(key=lambda item: -len(present & set(item[1])))
    for documented, known, label in lists:
        unseen = tuple(o for o in documented if o in present)
        if unseen:
            seen = tuple(o for o in known if o in present and o not in unseen)
            extra = [o for o in names if o not in known]
            seen += tuple(extra)
            reason = f"documented split of {label}: unseen {', '.join(unseen)}"
            if extra:
                reason += f"; objects outside it counted as seen: {', '.join(extra)}"
            return seen, unseen, reason
    return tuple(names), (), (f"no documented unseen object among {', '.join(names)}: every object seen, "
                              "none unseen (pass --unseen to hold objects out)")


def default_split_objects(objects: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The documented (seen, unseen) lists of :func:`choose_objects`, without the reason."""
    seen, unseen, _ = choose_objects(objects)
    return seen, unseen


def describe_split(ds: Dataset, split: Split, seen: Sequence[str] | None, unseen: Sequence[str] | None) -> str:
    """One line saying which objects ``make_split(ds, seen, unseen)`` made seen and unseen, and why."""
    why = choose_objects(ds.objects)[2] if seen is None and unseen is None else "objects as named"
    return (f"split ({why}): seen {', '.join(split.seen) or 'none'}; "
            f"unseen {', '.join(split.unseen) or 'none'}")


def similar_seen_first(split: Split) -> tuple[str, ...]:
    """The seen objects, those dynamically similar to an unseen one first.

    Similar pairs come from the simulator's catalogue (``SIMILAR``) and
    :data:`OIPP_REAL_SIMILAR`; picking the first few seen objects of this order gives a
    seen group that resembles the unseen one (the catching tables use 5 + 5, paper Sec. IV-F).
    """
    from oipp_est.world.catalogue import SIMILAR

    partners = {u: (SIMILAR[u],) if u in SIMILAR else OIPP_REAL_SIMILAR.get(u, ()) for u in split.unseen}
    order: list[str] = []
    for rank in range(max((len(v) for v in partners.values()), default=0)):
        order += [v[rank] for v in partners.values() if rank < len(v) and v[rank] in split.seen]
    order = list(dict.fromkeys(order))
    return tuple(order + [o for o in split.seen if o not in order])


def make_split(ds: Dataset, seen: Sequence[str] | None = None, unseen: Sequence[str] | None = None,
               seed: int = 0, fractions: tuple[float, float, float] = FRACTIONS) -> Split:
    """Split each seen object's throws into train/val/test; unseen objects go wholly to test.

    Parameters
    ----------
    ds : Dataset
        Trajectories; copies of one throw (same object and throw_id) always share a part.
    seen, unseen : sequences of str or None
        Object lists. Both None: :func:`choose_objects`. Only ``seen`` given: no object is
        unseen. Only ``unseen`` given: every other object is seen. ``unseen=("all",)`` makes
        every object not in ``seen`` unseen.
    seed : int
        Seed of the throw shuffle. Each object's throws are shuffled by their own generator,
        seeded by ``seed`` and the object's name, so an object's train / val / test throws do
        not depend on the order in which objects are named nor on which other objects are in
        the split.
    fractions : (3,) float
        Train, validation and test fractions (sum 1).
    """
    if abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) < 0:
        raise ValueError(f"fractions must be non-negative and sum to 1, got {fractions}")
    if seen is None and unseen is None:
        seen, unseen = default_split_objects(ds.objects)
    elif unseen is None:
        unseen = ()
    elif seen is None:
        seen = tuple(o for o in ds.objects if o not in tuple(unseen))
    seen = tuple(seen)
    unseen = tuple(o for o in ds.objects if o not in seen) if tuple(unseen) == ("all",) else tuple(unseen)
    known = set(ds.objects)
    for role, names in (("seen", seen), ("unseen", unseen)):
        missing = [o for o in names if o not in known]
        if missing:
            raise DataError(f"{role} object(s) {missing} not in dataset {ds.name!r} (has {sorted(known)})")
    if set(seen) & set(unseen):
        raise DataError(f"objects both seen and unseen: {sorted(set(seen) & set(unseen))}")
    throws = {o: sorted({tr.throw_id for tr in trs}) for o, trs in ds.by_object().items()}
    train, val, test = {}, {}, {}
    for obj in seen:
        ids = np.array(throws[obj])
        np.random.default_rng([seed, zlib.crc32(obj.encode())]).shuffle(ids)
        n_train = int(round(fractions[0] * ids.size))
        n_val = int(round(fractions[1] * ids.size))
        train[obj] = tuple(sorted(int(i) for i in ids[:n_train]))
        val[obj] = tuple(sorted(int(i) for i in ids[n_train:n_train + n_val]))
        test[obj] = tuple(sorted(int(i) for i in ids[n_train + n_val:]))
    for obj in unseen:
        train[obj], val[obj], test[obj] = (), (), tuple(throws[obj])
    return Split(seen, unseen, train, val, test)


def subset(ds: Dataset, split: Split, part: Literal["train", "val", "test"],
           objects: Literal["seen", "unseen", "all"] = "all") -> Dataset:
    """The trajectories (all their copies) of one part of ``split``, for seen/unseen/all objects."""
    if part not in ("train", "val", "test"):
        raise ValueError(f"part must be 'train', 'val' or 'test', got {part!r}")
    names = {"seen": split.seen, "unseen": split.unseen, "all": split.seen + split.unseen}[objects]
    ids = getattr(split, part)
    keep = {(o, i) for o in names for i in ids.get(o, ())}
    return Dataset(tuple(tr for tr in ds if (tr.object_name, tr.throw_id) in keep), f"{ds.name}:{part}:{objects}")


def rigid_copy(traj: Trajectory, shift: np.ndarray, yaw: float, copy_id: int) -> Trajectory:
    """``traj`` turned by ``yaw`` (rad) about the vertical through its first sample, then
    shifted horizontally by ``shift`` (2,) m; truth states are moved with it."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pivot = traj.p[0].copy()
    offset = np.array([shift[0], shift[1], 0.0])

    def move(p: np.ndarray | None) -> np.ndarray | None:
        return None if p is None else (p - pivot) @ rot.T + pivot + offset

    def turn(v: np.ndarray | None) -> np.ndarray | None:
        return None if v is None else v @ rot.T

    return traj.evolve(p=move(traj.p), p_true=move(traj.p_true), v_true=turn(traj.v_true),
                       a_true=turn(traj.a_true), copy_id=copy_id)


def augment(ds: Dataset, copies: int = 3, rng: np.random.Generator | int = 0, max_shift: float = 0.3,
            max_yaw_deg: float = 10.0) -> Dataset:
    """Each original trajectory (copy_id 0) followed by ``copies`` rigid copies.

    Shift uniform in [-max_shift, max_shift] m on x and y, yaw uniform in
    [-max_yaw_deg, max_yaw_deg] degrees; ``rng`` is a Generator or a seed.
    """
    rng = np.random.default_rng(rng)
    out: list[Trajectory] = []
    for tr in ds:
        if tr.copy_id != 0:
            continue
        out.append(tr)
        for k in range(1, copies + 1):
            shift = rng.uniform(-max_shift, max_shift, size=2)
            yaw = np.deg2rad(rng.uniform(-max_yaw_deg, max_yaw_deg))
            out.append(rigid_copy(tr, shift, yaw, k))
    return Dataset(tuple(out), ds.name)
