"""Data model, loaders, project format, splits, augmentation and PDS."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from oipp_est.data.analysis import glitch_rate, inserted_frames, parabola_residuals, pds, tumble_fit
from oipp_est.data.loaders import load, y_up_to_z_up
from oipp_est.data.split import augment, describe_split, make_split, rigid_copy, subset
from oipp_est.data.store import load_dataset, save_dataset
from oipp_est.impact import path_impact, steps_to_impact
from oipp_est.types import DT, DataError, Dataset, Trajectory
from tests.synth import drag_throw, parabola

V_RELEASE = (3.0, 0.5, 3.0)
"""Release velocity of this file's parabolas (from 1.5 m): the closed forms below use it."""


def make_traj(obj="ball", throw=0, n=120) -> Trajectory:
    """This file's trajectory: the parabola of ``n`` samples with its truth."""
    return parabola(n, v0=V_RELEASE).trajectory(obj, throw, truth=True, source="test")


def write_csv(path, t, p_yup, header=False):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = (["t,x,y,z"] if header else []) + [f"{a},{b},{c},{d}" for a, (b, c, d) in zip(t, p_yup, strict=True)]
    path.write_text("\n".join(lines) + "\n")


def yup(p):
    """Inverse of the loader's conversion: z-up (x, y, z) -> y-up (x, z, -y)."""
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)


# --- impact -------------------------------------------------------------------------------

def test_impact_interpolation_matches_closed_form_parabola():
    t, p, *_ = parabola(200, v0=V_RELEASE)
    h = 0.63
    imp = path_impact(t, p, h)
    # closed form: 1.5 + 3 t - 4.905 t^2 = h, descending root
    a, b, c = -0.5 * 9.81, 3.0, 1.5 - h
    t_hit = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert imp.time == pytest.approx(t_hit, abs=2e-4)  # linear interpolation of a smooth curve
    assert imp.point[:2] == pytest.approx([3.0 * t_hit, 0.5 * t_hit], abs=1e-3)
    assert imp.point[2] == h
    assert p[imp.index, 2] <= h < p[imp.index - 1, 2]
    assert steps_to_impact(imp, imp.index - 10) == 10


def test_impact_ignores_ascending_crossing_and_reports_none():
    t, p, *_ = parabola(200, p0=(0, 0, 0.3), v0=V_RELEASE)
    imp = path_impact(t, p, 0.63)
    assert p[imp.index - 1, 2] > p[imp.index, 2]  # the descending one, not the rise at the start
    assert path_impact(t[:30], p[:30], 0.63) is None


# --- types --------------------------------------------------------------------------------

def test_trajectory_rejects_bad_shapes_and_times():
    t, p, *_ = parabola(120, v0=V_RELEASE)
    with pytest.raises(DataError, match="shape"):
        Trajectory(t, p[:, :2], "ball", 0)
    t2 = t.copy()
    t2[5] = t2[4]
    with pytest.raises(DataError, match="index 5"):
        Trajectory(t2, p, "ball", 0)
    p2 = p.copy()
    p2[7, 1] = np.nan
    with pytest.raises(DataError, match="index 7"):
        Trajectory(t, p2, "ball", 0)


# --- OIPP CSV loader ----------------------------------------------------------------------

def test_csv_loader_converts_y_up_and_accepts_header(tmp_path):
    t, p, *_ = parabola(120, v0=V_RELEASE)
    write_csv(tmp_path / "ball" / "ball_0.csv", t, yup(p))
    write_csv(tmp_path / "ball" / "ball_1.csv", t, yup(p), header=True)
    res = load(tmp_path, "oipp-csv", plane_height=0.63)
    assert len(res.dataset) == 2 and not res.excluded
    for tr in res.dataset:
        np.testing.assert_allclose(tr.p, p, atol=1e-12)
    assert [tr.throw_id for tr in res.dataset] == [0, 1]


def test_y_up_conversion_is_right_handed():
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(y_up_to_z_up(p), [[1.0, -3.0, 2.0]])
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    ez = np.array([0, 0, 1.0])
    m = np.stack([y_up_to_z_up(e[None])[0] for e in (ex, ey, ez)], axis=1)
    assert np.linalg.det(m) == pytest.approx(1.0)  # a rotation, not a reflection


@pytest.mark.parametrize(("row", "match"), [
    ("0.1,1.0,2.0", "row 3: expected 4 columns"),
    ("0.1,1.0,abc,2.0", "row 3: non-numeric"),
    ("0.1,1.0,nan,2.0", "row 3: NaN"),
    ("0.0,1.0,2.0,2.0", "row 3: non-monotonic"),
    ("0.0166666666666667,1.0,2.0,2.0", "row 3: duplicated"),
])
def test_csv_loader_names_file_and_row(tmp_path, row, match):
    t, p, *_ = parabola(120, v0=V_RELEASE)
    write_csv(tmp_path / "ball" / "ball_0.csv", t, yup(p))
    f = tmp_path / "ball" / "ball_0.csv"
    lines = f.read_text().splitlines()
    lines[3] = row
    lines[2] = "0.0166666666666667," + lines[2].split(",", 1)[1]
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=match) as info:
        load(tmp_path, "oipp-csv")
    assert "ball_0.csv" in str(info.value)


def test_csv_loader_rejects_short_file_and_reports_gaps_and_exclusions(tmp_path):
    t, p, *_ = parabola(120, v0=V_RELEASE)
    write_csv(tmp_path / "can" / "can_0.csv", t[:10], yup(p[:10]))
    with pytest.raises(DataError, match="fewer than one history"):
        load(tmp_path, "oipp-csv")
    (tmp_path / "can" / "can_0.csv").unlink()
    keep = np.r_[0:40, 42:120]  # two missing frames -> one gap
    write_csv(tmp_path / "can" / "can_0.csv", t[keep], yup(p[keep]))
    write_csv(tmp_path / "can" / "can_1.csv", t[:40], yup(p[:40]))  # never reaches the plane
    with pytest.warns(UserWarning, match=r"excluded can#1\.0"):
        res = load(tmp_path, "oipp-csv", plane_height=0.63)
    assert [tr.throw_id for tr in res.dataset] == [0]
    assert res.excluded[0][0] == "can#1.0"
    assert len(res.gaps) == 1 and res.gaps[0].index == 40 and res.gaps[0].step == pytest.approx(3 * DT)


# --- NAE npz loader -----------------------------------------------------------------------

def test_nae_loader_and_its_errors(tmp_path):
    t, p, *_ = parabola(120, v0=V_RELEASE)
    folder = tmp_path / "trimmed_Bottle_2"
    folder.mkdir()
    np.savez(folder / "trimmed_Bottle_0.npz", time_step=(t + 5.0).astype(np.float32),
             position=yup(p).astype(np.float32), frame_num=np.arange(t.size))
    res = load(tmp_path, "nae-npz")
    tr = res.dataset[0]
    assert tr.object_name == "Bottle" and tr.throw_id == 0 and tr.t[0] == 0.0
    np.testing.assert_allclose(tr.p, p, atol=1e-5)
    np.savez(folder / "trimmed_Bottle_1.npz", time_step=t, pos=p)
    with pytest.raises(DataError, match=r"trimmed_Bottle_1.npz: missing field 'position'"):
        load(tmp_path, "nae-npz")
    bad = yup(p)
    bad[9, 0] = np.nan
    np.savez(folder / "trimmed_Bottle_1.npz", time_step=t, position=bad)
    with pytest.raises(DataError, match="row 9"):
        load(tmp_path, "nae-npz")


def test_unknown_format_and_missing_folder(tmp_path):
    with pytest.raises(DataError, match="unknown format"):
        load(tmp_path, "hdf5")
    with pytest.raises(DataError, match="not a folder"):
        load(tmp_path / "nope", "oipp-csv")


# --- project format -----------------------------------------------------------------------

def test_project_format_round_trips_exactly_and_deterministically(tmp_path):
    ds = augment(Dataset((make_traj("ball", 0), make_traj("ball", 1), make_traj("disc", 0, n=90))), rng=3)
    save_dataset(ds, tmp_path / "a", meta={"seed": 3})
    save_dataset(ds, tmp_path / "b", meta={"seed": 3})
    back = load_dataset(tmp_path / "a")
    assert len(back) == len(ds)
    for x, y in zip(ds, back, strict=True):
        assert (x.object_name, x.throw_id, x.copy_id, x.source) == (y.object_name, y.throw_id, y.copy_id, y.source)
        for key in ("t", "p", "p_true", "v_true", "a_true"):
            np.testing.assert_array_equal(getattr(x, key), getattr(y, key))
    for f in ("manifest.json", "ball.npz", "disc.npz"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    res = load(tmp_path / "a", "oipp")
    assert len(res.dataset) == len(ds)


def test_project_format_rejects_corruption(tmp_path):
    save_dataset(Dataset((make_traj(),)), tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["objects"]["ball"]["trajectories"][0][2] = 119
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="manifest says 119"):
        load_dataset(tmp_path)
    manifest["version"] = 99
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="version 99"):
        load_dataset(tmp_path)


# --- splits and augmentation --------------------------------------------------------------

def test_augmentation_is_rigid_motion(rng):
    tr = make_traj()
    cp = rigid_copy(tr, np.array([0.2, -0.3]), np.deg2rad(8.0), 1)
    speed = np.linalg.norm(np.diff(tr.p, axis=0), axis=1)
    np.testing.assert_allclose(np.linalg.norm(np.diff(cp.p, axis=0), axis=1), speed, atol=1e-12)
    np.testing.assert_allclose(cp.p[:, 2], tr.p[:, 2], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(cp.v_true, axis=1), np.linalg.norm(tr.v_true, axis=1))
    np.testing.assert_allclose(cp.p[0, :2] - tr.p[0, :2], [0.2, -0.3])  # pivot is the first sample
    heading = np.arctan2(*(cp.p[-1, :2] - cp.p[0, :2])[::-1]) - np.arctan2(*(tr.p[-1, :2] - tr.p[0, :2])[::-1])
    assert heading == pytest.approx(np.deg2rad(8.0))
    ds = augment(Dataset((tr,)), copies=3, rng=rng)
    assert [c.copy_id for c in ds] == [0, 1, 2, 3]
    for c in ds.trajectories[1:]:
        shift = c.p[0, :2] - tr.p[0, :2]
        assert np.all(np.abs(shift) <= 0.3)
        assert not np.allclose(c.p, tr.p)


def test_split_is_disjoint_by_throw_and_copies_follow_their_throw():
    originals = [make_traj(o, i) for o in ("a", "b", "c") for i in range(20)]
    ds = augment(Dataset(tuple(originals)), rng=1)
    split = make_split(ds, seen=("a", "b"), unseen=("c",), seed=4)
    parts = {part: subset(ds, split, part) for part in ("train", "val", "test")}
    owner: dict[tuple[str, int], str] = {}
    for part, sub in parts.items():
        for tr in sub:
            key = (tr.object_name, tr.throw_id)
            assert owner.setdefault(key, part) == part, f"{key} in {owner[key]} and {part}"
    assert sum(len(s) for s in parts.values()) == len(ds)
    assert len(split.train["a"]) == 16 and len(split.val["a"]) == 2 and len(split.test["a"]) == 2
    assert split.test["c"] == tuple(range(20)) and not split.train["c"]
    assert {tr.copy_id for tr in parts["train"]} == {0, 1, 2, 3}
    assert make_split(ds, ("a", "b"), ("c",), seed=4) == split
    assert make_split(ds, ("a", "b"), ("c",), seed=5) != split
    with pytest.raises(DataError, match="not in dataset"):
        make_split(ds, seen=("a", "zzz"), unseen=())
    assert make_split(ds, seen=("a",), unseen=("all",)).unseen == ("b", "c")
    assert make_split(ds, seen=("a",), unseen=()).unseen == ()
    assert make_split(ds, seen=("a",)).unseen == ()
    assert make_split(ds, unseen=("c",)).seen == ("a", "b")


def test_split_does_not_depend_on_the_order_or_the_company_of_objects():
    ds = Dataset(tuple(make_traj(o, i) for o in ("a", "b", "c") for i in range(20)))
    ab = make_split(ds, ("a", "b"), ("c",), seed=2)
    ba = make_split(ds, ("b", "a"), ("c",), seed=2)
    for part in ("train", "val", "test"):
        assert getattr(ab, part)["a"] == getattr(ba, part)["a"]
        assert getattr(ab, part)["b"] == getattr(ba, part)["b"]
    alone = make_split(ds, ("b",), ("a", "c"), seed=2)
    assert alone.train["b"] == ab.train["b"] and alone.test["b"] == ab.test["b"]
    assert set(ab.seen).isdisjoint(ab.unseen) and ab.train["c"] == () and ab.test["c"] == tuple(range(20))


def test_default_split_says_what_it_chose():
    real = Dataset(tuple(make_traj(o, i) for o in ("ball", "boomerang", "mystery") for i in range(10)))
    split = make_split(real)
    assert split.unseen == ("boomerang",) and split.seen == ("ball", "mystery")
    line = describe_split(real, split, None, None)
    assert "real OIPP" in line and "mystery" in line and "unseen boomerang" in line
    other = Dataset(tuple(make_traj(o, i) for o in ("x", "y") for i in range(10)))
    split = make_split(other)
    assert split.unseen == () and "every object seen" in describe_split(other, split, None, None)
    assert "as named" in describe_split(other, make_split(other, ("x",)), ("x",), None)


# --- PDS ----------------------------------------------------------------------------------

def test_pds_zero_for_exact_parabola_and_hand_value_for_perturbed():
    tr = make_traj()
    assert pds(tr) == pytest.approx(0.0, abs=1e-12)
    # three samples, exact parabola plus a bump of d on the middle sample's x
    t = np.array([0.0, 0.1, 0.2])
    _, p, *_ = parabola(3, v0=V_RELEASE, dt=0.1)
    d = 0.01
    p[1, 0] += d
    # least squares v0x shifts by t1 d / (t1^2 + t2^2) = 0.1 d / 0.05 = 2 d
    # residuals on x: sample 1: d - 0.1*2d = 0.8 d; sample 2: -0.2*2d = -0.4 d
    res = parabola_residuals(t, p)
    np.testing.assert_allclose(res[:, 0], [0.0, 0.8 * d, -0.4 * d], atol=1e-12)
    assert pds(Trajectory(t, p, "x", 0)) == pytest.approx((0.8 * d + 0.4 * d) / 2)


def test_glitch_rate_counts_off_stamp_samples():
    _, p, *_ = parabola(121, p0=(0, 0, 10), v0=(4.0, 0.0, 0.0))
    assert glitch_rate(p) == pytest.approx(0.0)
    g = p.copy()
    g[50] = 0.5 * (p[49] + p[50])  # sample taken half a step early: steps 1, 0.5, 1.5, 1
    # 120 steps give 119 comparisons; 0.5 vs 1, 1.5 vs 0.5 and 1 vs 1.5 all differ by > 25 %
    assert glitch_rate(g) == pytest.approx(3 / 119)


def _resampled_capture(rate=110.0, every=12, n=130):
    """A straight 4 m/s flight captured at ``rate`` Hz, a midpoint frame inserted after every
    ``every`` captured frames (what stamping a slow capture at 120 Hz looks like), and where."""
    frames = 4.0 * np.arange(n)[:, None] / rate * np.array([[1.0, 0.0, 0.0]])
    rows, inserted = [], []
    for i in range(n):
        rows.append(frames[i])
        if i % every == every - 1 and i + 1 < n:
            inserted.append(len(rows))
            rows.append(0.5 * (frames[i] + frames[i + 1]))
    return np.array(rows), np.array(inserted)


def test_inserted_frames_found_exactly_where_a_slow_capture_was_padded():
    p, where = _resampled_capture()
    np.testing.assert_array_equal(np.flatnonzero(inserted_frames(p)), where)
    p += np.random.default_rng(0).normal(0.0, 5e-4, p.shape)  # 0.5 mm noise on 3.6 cm steps
    np.testing.assert_array_equal(np.flatnonzero(inserted_frames(p)), where)


def test_inserted_frames_not_seen_in_clean_or_jittered_sampling():
    _, p, *_ = parabola(121, p0=(0, 0, 10), v0=(4.0, 0.0, 3.0))
    assert not inserted_frames(p).any()
    g = p.copy()
    g[50] = 0.7 * p[50] + 0.3 * p[49]  # taken 0.3 step early: steps 0.7, 1.3, not two halves
    assert not inserted_frames(g).any()


def _tumbling(radius=0.06, hz=2.5, n=110, noise=0.0, seed=0):
    """A dense body's parabola with its marker on a circle of ``radius`` about the centre, turning
    at ``hz`` in the vertical plane of the throw."""
    t, p, *_ = parabola(n, p0=(0, 0, 1.5), v0=(4.0, 0.0, 3.0))
    w = 2 * np.pi * hz * t
    p = p + radius * np.column_stack([np.cos(w + 0.4), np.zeros_like(w), np.sin(w + 0.4)])
    return t, p + np.random.default_rng(seed).normal(0.0, noise, p.shape)


def test_tumble_fit_recovers_the_marker_circle():
    t, p = _tumbling(noise=1e-3)
    fit = tumble_fit(t, p)
    assert fit.radius == pytest.approx(0.06, abs=2e-3)
    assert fit.frequency == pytest.approx(2.5, abs=0.05)
    assert fit.ratio < 0.05


def test_tumble_fit_sees_no_rotation_on_a_plain_or_drag_bent_flight():
    t, p = _tumbling(radius=0.0, noise=1e-3)
    fit = tumble_fit(t, p)
    assert fit.radius < 1e-3 and fit.ratio > 0.8
    bent = drag_throw(0.1, n=110)  # quadratic drag: the free acceleration takes most of the bend
    assert tumble_fit(bent.t, bent.p).radius < 0.01


def test_tumble_fit_needs_a_flight_that_spans_the_cycles():
    t, p = _tumbling(n=20)  # 0.16 s: only frequencies of 9.5 Hz and more span 1.5 cycles
    fit = tumble_fit(t, p)
    assert np.isfinite(fit.frequency) and fit.frequency >= 1.5 / t[-1]
    slow = tumble_fit(t[:20], p[:20], frequencies=np.array([1.0, 2.0]))
    assert np.isnan(slow.frequency) and slow.radius == 0.0 and slow.ratio == 1.0
    with pytest.raises(ValueError, match="at least 8 samples"):
        tumble_fit(t[:7], p[:7])


# --- the real recordings ------------------------------------------------------------------

REAL_PDS = {"ball": 0.092, "basket": 0.205, "big_sized_plane": 0.594, "boomerang": 0.566, "cardboard": 0.132,
            "carpet": 0.405, "chip_star": 0.123, "empty_bottle": 0.080, "rain_visor": 0.133, "sand_can": 0.073,
            "soft_frisbee": 0.256, "styrofoam": 0.144}


@pytest.mark.real
def test_real_oipp_recordings_load_and_match_reference_pds(oipp_real):
    res = load(oipp_real, "oipp-csv")
    groups = res.dataset.by_object()
    assert set(groups) == set(REAL_PDS)
    for obj, ref in REAL_PDS.items():
        assert len(groups[obj]) == 100
        assert np.mean([pds(tr) for tr in groups[obj]]) == pytest.approx(ref, rel=0.03), obj
    tr = groups["ball"][0]
    assert tr.p[0, 2] > 1.4 and tr.t[0] == 0.0  # y-up heights became z
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        crossed = load(oipp_real, "oipp-csv", plane_height=0.63)
    assert 0 < len(crossed.excluded) < 20
    assert any(label.startswith("empty_bottle") for label, _ in crossed.excluded)


@pytest.mark.real
def test_real_nae_recordings_are_near_parabolic(nae_real):
    res = load(nae_real, "nae-npz")
    groups = res.dataset.by_object()
    assert {o: len(v) for o, v in groups.items()} == {"Bamboo": 168, "Bottle": 115, "Green": 139}
    for obj, ref in {"Bamboo": 0.081, "Bottle": 0.052, "Green": 0.160}.items():
        assert np.mean([pds(tr) for tr in groups[obj]]) == pytest.approx(ref, rel=0.03)


def test_similar_seen_objects_come_first():
    from oipp_est.data.split import similar_seen_first
    from oipp_est.types import Split
    from oipp_est.world.catalogue import SEEN_OBJECTS, SIMILAR, UNSEEN_OBJECTS

    sim = similar_seen_first(Split(SEEN_OBJECTS, UNSEEN_OBJECTS))
    assert set(sim[:5]) == {SIMILAR[u] for u in UNSEEN_OBJECTS} and sorted(sim) == sorted(SEEN_OBJECTS)
    seen = tuple(o for o in REAL_PDS if o not in ("boomerang", "rain_visor", "chip_star"))
    real = similar_seen_first(Split(seen, ("boomerang", "rain_visor", "chip_star")))
    assert real[:5] == ("soft_frisbee", "cardboard", "sand_can", "carpet", "ball")


# --- loaders: bad files are named, never silently accepted ----------------------------------

def _one_csv(tmp_path, n=120):
    t, p, *_ = parabola(n, v0=V_RELEASE)
    f = tmp_path / "ball" / "ball_0.csv"
    write_csv(f, t, yup(p))
    return f, t, p


def test_csv_loader_keeps_the_first_sample_after_a_utf8_bom(tmp_path):
    f, t, p = _one_csv(tmp_path)
    f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())
    tr = load(tmp_path, "oipp-csv").dataset[0]
    assert tr.n == t.size
    np.testing.assert_allclose(tr.p, p, atol=1e-12)


@pytest.mark.parametrize(("content", "match"), [
    (lambda text: text.encode("utf-16"), "not UTF-8 text"),
    (lambda text: text.encode("utf-16-le"), "NUL byte"),
    (lambda text: bytes(range(256)) * 4, "not UTF-8 text"),
])
def test_csv_loader_names_binary_and_utf16_files(tmp_path, content, match):
    f, _, _ = _one_csv(tmp_path)
    f.write_bytes(content(f.read_text()))
    with pytest.raises(DataError, match=match) as info:
        load(tmp_path, "oipp-csv")
    assert str(f) in str(info.value)


def test_loaders_name_a_folder_named_like_a_recording(tmp_path):
    _one_csv(tmp_path)
    (tmp_path / "ball" / "ball_1.csv").mkdir()
    with pytest.raises(DataError, match=r"ball_1\.csv: not a file"):
        load(tmp_path, "oipp-csv")
    (tmp_path / "trimmed_Bottle_1" / "trimmed_Bottle_0.npz").mkdir(parents=True)
    with pytest.raises(DataError, match=r"trimmed_Bottle_0\.npz: not a file"):
        load(tmp_path, "nae-npz")


@pytest.mark.parametrize(("row", "line", "match"), [
    (0, "0.0,1.0,abc,2.0", "row 0: non-numeric"),  # a damaged first sample is no header
    (4, "0.0333333333333333,1.0,2.0,2.0,7.0", "row 4: expected 4 columns t,x,y,z, got 5"),
    (5, "0.0416666666666667,1e9,1.5,0.1", r"row 5: coordinate beyond 100 m in \[1000000000.0"),
    (6, "0.05,0.1,inf,0.1", "row 6: NaN or infinite position"),
])
def test_csv_loader_rejects_bad_rows_naming_file_and_row(tmp_path, row, line, match):
    f, _, _ = _one_csv(tmp_path)
    lines = f.read_text().splitlines()
    lines[row] = line
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=match) as info:
        load(tmp_path, "oipp-csv")
    assert str(f) in str(info.value)


def test_csv_loader_rejects_times_in_milliseconds_and_implausible_durations(tmp_path):
    t, p, *_ = parabola(120, v0=V_RELEASE)
    f = tmp_path / "ball" / "ball_0.csv"
    write_csv(f, t * 1000.0, yup(p))
    with pytest.raises(DataError, match=r"ball_0\.csv: median time step 8\.33333, outside 0\.001-0\.1 s"):
        load(tmp_path, "oipp-csv")
    late = t.copy()
    late[60:] += 400.0  # one step of 400 s in a recording in seconds
    write_csv(f, late, yup(p))
    longest = r"ball_0\.csv: lasts 400\.99\d* s, more than 10 s \(longest step 400\.008 s before row 60\)"
    with pytest.raises(DataError, match=longest):
        load(tmp_path, "oipp-csv")


def _nae_folder(tmp_path):
    folder = tmp_path / "trimmed_Bottle_1"
    folder.mkdir()
    return folder / "trimmed_Bottle_0.npz"


@pytest.mark.parametrize(("write", "match"), [
    (lambda f, t, p: f.write_bytes(b""), "unreadable npz"),
    (lambda f, t, p: (np.savez(f, time_step=t, position=p), f.write_bytes(f.read_bytes()[:300])), "unreadable npz"),
    (lambda f, t, p: np.save(f.with_suffix(".npy"), p) or f.write_bytes(f.with_suffix(".npy").read_bytes()),
     "a single .npy array"),
    (lambda f, t, p: np.savez(f, time_step=t, position=p + 0.5j), "field 'position' has dtype complex128"),
    (lambda f, t, p: np.savez(f, time_step=t > 0, position=p), "field 'time_step' has dtype bool"),
    (lambda f, t, p: np.savez(f, time_step=np.stack([t, t], 1), position=p), r"'time_step' has shape \(120, 2\)"),
    (lambda f, t, p: np.savez(f, time_step=t * 1000, position=p), "median time step 8.33333"),
    (lambda f, t, p: np.savez(f, time_step=t, position=p * 1000), "row 0: coordinate beyond 100 m"),
])
def test_nae_loader_names_file_and_field_of_bad_archives(tmp_path, write, match):
    t, p, *_ = parabola(120, v0=V_RELEASE)
    f = _nae_folder(tmp_path)
    write(f, t, yup(p))
    with pytest.raises(DataError, match=match) as info:
        load(tmp_path, "nae-npz")
    assert str(f) in str(info.value)


def test_loading_a_folder_format_without_a_folder_is_a_data_error():
    with pytest.raises(DataError, match="format 'oipp-csv' needs a dataset folder"):
        load(None, "oipp-csv")


# --- project format: the manifest and the arrays are checked --------------------------------

def _mutate(path, change):
    manifest = json.loads((path / "manifest.json").read_text())
    manifest = change(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


def _set(keys, value):
    def change(manifest):
        node = manifest
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
        return manifest
    return change


@pytest.mark.parametrize(("change", "match"), [
    (lambda m: [m], r"field \(top level\): expected a JSON object"),
    (_set(["objects"], ["ball"]), "field objects: expected an object"),
    (_set(["objects", "ball"], "ball.npz"), r'field objects\["ball"\]: expected an object'),
    (lambda m: (m["objects"]["ball"].pop("file"), m)[1], r'field objects\["ball"\]: missing \'file\''),
    (_set(["objects", "ball", "file"], 3), r'field objects\["ball"\]\["file"\]: expected a file name, got 3'),
    (_set(["objects", "ball", "trajectories"], {"0": 1}), r'\["trajectories"\]: expected a list of rows'),
    (_set(["objects", "ball", "trajectories", 0], [0, 0, 120]), r'\["trajectories"\]\[0\]: expected \[throw_id'),
    (_set(["objects", "ball", "trajectories", 0, 2], "120"), r'\["trajectories"\]\[0\]\[2\]: expected n \(int\)'),
    (_set(["objects", "ball", "trajectories", 0, 0], 1.5), r'\["trajectories"\]\[0\]\[0\]: expected throw_id'),
    (_set(["objects", "ball", "trajectories", 0, 1], True), r'\["trajectories"\]\[0\]\[1\]: expected copy_id'),
    (_set(["objects", "ball", "trajectories", 0, 3], None), r'\["trajectories"\]\[0\]\[3\]: expected source'),
    (_set(["objects", "ball", "trajectories", 0, 2], -5), r"\[2\]: n = -5, a trajectory needs at least 2"),
    (_set(["objects", "ball", "sha256"], 7), r'\["sha256"\]: expected a hex digest'),
    (_set(["name"], ["x"]), "field name: expected a string"),
    (_set(["meta"], 1), "field meta: expected an object"),
    (lambda m: (m.pop("objects"), m)[1], "missing field 'objects'"),
])
def test_project_format_names_the_manifest_field_of_the_wrong_shape(tmp_path, change, match):
    save_dataset(Dataset((make_traj(),)), tmp_path)
    _mutate(tmp_path, change)
    with pytest.raises(DataError, match=match) as info:
        load_dataset(tmp_path)
    assert str(tmp_path / "manifest.json") in str(info.value)


@pytest.mark.parametrize("file", ["../../etc/passwd", "/etc/passwd", "sub/ball.npz", "..", ""])
def test_project_format_refuses_files_outside_its_folder(tmp_path, file):
    save_dataset(Dataset((make_traj(),)), tmp_path)
    _mutate(tmp_path, _set(["objects", "ball", "file"], file))
    with pytest.raises(DataError, match="is not a file name inside"):
        load_dataset(tmp_path)


def test_project_format_detects_edited_arrays_and_reads_folders_without_checksums(tmp_path):
    from oipp_est.data.store import _write_npz

    tr = make_traj()
    save_dataset(Dataset((tr,)), tmp_path)
    p = tr.p.copy()
    p[40, 2] += 0.25
    _write_npz(tmp_path / "ball.npz", {"t": tr.t, "p": p, "p_true": tr.p_true, "v_true": tr.v_true,
                                       "a_true": tr.a_true})
    with pytest.raises(DataError, match=r"ball\.npz: arrays do not match the sha256"):
        load_dataset(tmp_path)
    _mutate(tmp_path, lambda m: (m["objects"]["ball"].pop("sha256"), m)[1])
    assert load_dataset(tmp_path)[0].p[40, 2] == p[40, 2]  # written before checksums existed: read as it is
    with pytest.raises(DataError, match=r"field objects\[\"ball\"\]: missing 'sha256'"):
        load_dataset(tmp_path, require_checksums=True)


def test_project_format_checks_its_samples_and_dtypes(tmp_path):
    from oipp_est.data.store import _write_npz

    tr = make_traj()
    save_dataset(Dataset((tr, make_traj(throw=1))), tmp_path / "far")
    far = np.concatenate([tr.p, tr.p])
    far[130, 0] = 1e9
    _write_npz(tmp_path / "far" / "ball.npz", {"t": np.concatenate([tr.t, tr.t]), "p": far})
    _mutate(tmp_path / "far", lambda m: (m["objects"]["ball"].pop("sha256"), m)[1])
    with pytest.raises(DataError, match=r"ball\.npz: row 130: coordinate beyond 100 m"):
        load_dataset(tmp_path / "far")
    save_dataset(Dataset((tr,)), tmp_path / "complex")
    _write_npz(tmp_path / "complex" / "ball.npz", {"t": tr.t, "p": tr.p + 0j})
    _mutate(tmp_path / "complex", lambda m: (m["objects"]["ball"].pop("sha256"), m)[1])
    with pytest.raises(DataError, match="field 'p' has dtype complex128"):
        load_dataset(tmp_path / "complex")
    (tmp_path / "complex" / "ball.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataError, match=r"ball\.npz: unreadable"):
        load_dataset(tmp_path / "complex")


# --- the simulator's cache is verified and rebuilt ------------------------------------------

def _poison_values(folder):
    from oipp_est.data.store import _write_npz

    with np.load(folder / "ball.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["p"][3, 2] = 7.0
    _write_npz(folder / "ball.npz", arrays)


@pytest.mark.parametrize("poison", [
    lambda f: _poison_values(f),
    lambda f: _mutate(f, _set(["objects"], [1, 2])),
    lambda f: _mutate(f, _set(["objects", "ball", "trajectories", 0], "x")),
    lambda f: _mutate(f, _set(["meta", "seed"], 99)),
    lambda f: _mutate(f, lambda m: (m["objects"]["ball"].pop("sha256"), m)[1]),
    lambda f: (f / "manifest.json").write_text("{not json"),
    lambda f: (f / "manifest.json").unlink(),
    lambda f: (f / "carpet.npz").write_bytes(b""),
])
def test_builtin_cache_is_verified_and_rebuilt_with_a_note(tmp_path, monkeypatch, capsys, poison):
    from oipp_est.world.builtin import load_builtin

    monkeypatch.setenv("OIPP_CACHE", str(tmp_path))
    fresh = load_builtin(2, 3, use_cache=False)
    load_builtin(2, 3)
    (folder,) = tmp_path.glob("sim-*")
    assert "rebuilding" not in capsys.readouterr().err
    poison(folder)
    for _ in range(2):  # rebuilt once, then read from the repaired cache
        back = load_builtin(2, 3)
        assert [tr.label for tr in back] == [tr.label for tr in fresh]
        for a, b in zip(back, fresh, strict=True):
            np.testing.assert_array_equal(a.p, b.p)
    err = capsys.readouterr().err
    assert err.count(f"oipp: note: rebuilding the simulator cache {folder}") == 1


@pytest.mark.real
def test_real_recordings_keep_their_throws_and_exclusions(oipp_real, nae_real):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        oipp = load(oipp_real, "oipp-csv", plane_height=0.63)
        nae = load(nae_real, "nae-npz", plane_height=1.5)
    assert (len(oipp.dataset), len(oipp.excluded), len(oipp.gaps)) == (1195, 5, 0)
    assert (len(nae.dataset), len(nae.excluded), len(nae.gaps)) == (315, 107, 0)
