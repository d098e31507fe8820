"""``oipp replay`` into an ``oipp serve`` process on loopback: UDP and ROS 2, the JSON, faults."""

from __future__ import annotations

import json
import os
import socket

import numpy as np
import pytest

from oipp_ctrl.cli import main
from oipp_ctrl.runtime.replay import Faults, back_to_back
from oipp_est.data.store import save_dataset
from oipp_est.types import Dataset
from oipp_est.world.builtin import generate

KEYS = {"throws", "trials", "success", "offline_success", "latency_ms", "deadline_misses", "host_steal",
        "platform_stalls", "replay_major_faults", "dropped", "faults", "catcher", "config"}
RADII = ["0.05", "0.10", "0.15", "0.20"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory):
    """Six simulated throws in the project format."""
    ds = generate(1, seed=5)
    out = tmp_path_factory.mktemp("sim")
    save_dataset(Dataset(tuple(ds[i] for i in (0, 2, 4, 6, 8, 10)), "six"), out)
    return out


def run_replay(folder, tmp_path, *extra, predictor="ekf-physics", controller="pid"):
    out = tmp_path / "replay.json"
    args = ["replay", "--data", str(folder), "--format", "oipp", "--throws", "4", "--rate", "0",
            "--predictor", predictor, "--controller", controller, "--protocol", "quadruped", "--json", str(out), *extra]
    assert main(args) == 0
    return json.loads(out.read_text())


def udp_ports():
    return ["--catcher-port", str(free_port()), "--source-port", str(free_port())]


def test_udp_replay_matches_the_offline_loop(sim_folder, tmp_path):
    res = run_replay(sim_folder, tmp_path, *udp_ports())
    assert KEYS <= set(res)
    assert res["throws"] == res["trials"] == 4
    assert set(res["success"]) == set(res["offline_success"]) == set(RADII)
    assert res["success"] == res["offline_success"]
    assert res["max_miss_difference_m"] < 1e-9
    assert res["dropped"] == 0
    assert set(res["latency_ms"]) == {"median", "p99", "max"}
    assert res["catcher"]["throws"] == 4 and res["catcher"]["samples"] > 4 * 15
    assert res["config"]["transport"]["host"] == "127.0.0.1"
    assert res["replay_major_faults"] >= 0 and res["catcher"]["major_faults"] >= 0
    steal = res["host_steal"]  # None where the kernel does not report the host's share
    assert steal is None or (steal["seconds"] >= 0 and 0 <= steal["throws_with_misses"] <= 4)
    assert res["platform_stalls"] is None  # no probe asked for
    assert set(res["catcher"]["controller"]) == {"faults"}  # the PID counts its bad inputs only
    slowest = res["catcher"]["slowest"]  # the slowest samples, slowest first, with where their time went
    assert len(slowest) == 10
    assert slowest[0]["handling_ms"] == res["catcher"]["handling_ms"]["max"]
    assert [s["handling_ms"] for s in slowest] == sorted((s["handling_ms"] for s in slowest), reverse=True)
    for s in slowest:
        parts = s["queued_ms"] + s["step_ms"] + s["publish_ms"]
        assert s["handling_ms"] >= parts - 1e-9 and s["step_ms"] >= s["filter_ms"] + s["predict_ms"] + s["control_ms"]


def test_ros2_replay_matches_the_offline_loop(sim_folder, tmp_path):
    pytest.importorskip("cyclonedds", reason="the ROS 2 transport needs the optional 'ros2' extra")
    domain = 100 + os.getpid() % 100
    res = run_replay(sim_folder, tmp_path, "--transport", "ros2", "--domain-id", str(domain))
    assert res["throws"] == 4 and res["dropped"] == 0
    assert res["success"] == res["offline_success"]
    assert res["max_miss_difference_m"] < 1e-6  # stamps travel as whole nanoseconds


@pytest.mark.parametrize("watchdog", [True, False])
def test_replay_with_faults_counts_them_and_keeps_catching(sim_folder, tmp_path, watchdog):
    """Dropped frames are commanded by the catcher's watchdog (or, without it, bridged at the next sample)."""
    extra = ["--frame-timeout", "0.05"] if watchdog else []
    res = run_replay(sim_folder, tmp_path, *udp_ports(), "--faults", "dropout=0.1,outliers=0.05,burst=2", *extra)
    assert res["faults"]["dropped"] > 0 and res["faults"]["outliers"] > 0
    events = res["catcher"]["events"]
    assert events.get("gated", 0) > 0
    if watchdog:
        assert events.get("missed_frame", 0) == res["catcher"]["missed_frames"] > 0
        assert events.get("frame_gap", 0) == 0 and res["late_ticks"] == 0  # every dropped frame was commanded
    else:
        assert events.get("frame_gap", 0) > 0 and res["catcher"]["missed_frames"] == 0
    assert res["success"]["0.20"] >= res["offline_success"]["0.20"] - 0.5


def test_fault_spec_parsing_and_injection():
    f = Faults.parse("dropout=0.2,outliers=0.1,jitter=0.001,burst=3")
    assert (f.dropout, f.outliers, f.jitter, f.burst) == (0.2, 0.1, 0.001, 3)
    assert Faults.parse(None) == Faults()
    for bad in ("dropout", "drop=0.1", "dropout=x", "dropout=1.5", "burst=0"):
        with pytest.raises(ValueError, match="--faults"):
            Faults.parse(bad)
    traj = generate(1, seed=5)[0]
    stamps, pos, sent, counts = Faults(dropout=0.3, outliers=0.2, burst=2).apply(traj, np.random.default_rng(0))
    assert counts["dropped"] == int((~sent).sum()) > 0
    moved = np.linalg.norm(pos - traj.p, axis=1)
    assert counts["outliers"] == int((moved > 0).sum()) > 0
    assert moved[moved > 0].min() >= 1.0 - 1e-12 and moved.max() <= 5.0 + 1e-12
    np.testing.assert_array_equal(stamps, traj.t)


def test_back_to_back_puts_throws_on_one_clock():
    ds = generate(1, seed=5)
    shifted = back_to_back([ds[0], ds[1]], pause=0.5)
    assert shifted[0].t[0] == 0.0
    assert shifted[1].t[0] == pytest.approx(shifted[0].t[-1] + 0.5)
    np.testing.assert_allclose(np.diff(shifted[1].t), np.diff(ds[1].t), atol=1e-12)


def test_bench_tick_writes_the_documented_json(sim_folder, tmp_path):
    out = tmp_path / "tick.json"
    assert main(["bench", "tick", "--data", str(sim_folder), "--format", "oipp", "--predictors", "newton,ekf-physics",
                 "--controller", "pid", "--protocol", "paper", "--throws", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res) == {"newton", "ekf-physics"}
    for stats in res.values():
        assert {"median_ms", "p99_ms", "filter_ms", "predict_ms", "control_ms", "reference", "ratio"} <= set(stats)
        assert stats["ticks"] > 0 and stats["median_ms"] > 0 and stats["ratio"] > 0
    assert "machine" in json.loads(out.with_suffix(".config.json").read_text())


def test_the_solve_time_limit_reaches_the_mpc_and_nothing_else():
    import argparse

    from oipp_ctrl.cli.catcher_args import catcher_protocol
    from oipp_ctrl.protocol import controller_config

    args = argparse.Namespace(protocol="quadruped", controller="mpc", solve_time_limit=0.004)
    protocol = catcher_protocol(args)
    assert controller_config("mpc", protocol).time_limit == 0.004
    assert controller_config("mpc-hedge", protocol).time_limit == 0.004
    assert controller_config("mpc", catcher_protocol(argparse.Namespace(**{**vars(args), "solve_time_limit": None}))
                             ).time_limit is None
    for bad, match in (({"controller": "pid"}, "applies to the MPC controllers"),
                       ({"solve_time_limit": -1.0}, "must be > 0 s")):
        with pytest.raises(SystemExit, match=match):
            catcher_protocol(argparse.Namespace(**{**vars(args), **bad}))


def test_a_replay_with_a_flag_the_catcher_refuses_stops_before_it_starts(sim_folder, tmp_path, capsys):
    out = tmp_path / "replay.json"
    assert main(["replay", "--data", str(sim_folder), "--format", "oipp", "--throws", "1", "--rate", "0",
                 "--controller", "pid", "--solve-time-limit", "0.004", "--json", str(out), *udp_ports()]) == 2
    assert "--solve-time-limit applies to the MPC controllers" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("transport", ["udp", "ros2"])
def test_replay_with_adapt_learns_each_named_object_as_the_offline_reference(tmp_path, transport):
    """``--adapt``: two objects take turns, each one's throws in recording order and named on the
    transport before each throw, into a catcher that learns from every landed throw; its misses
    equal the offline reference's, corrected the same way. Each object's first throw is missed as
    without adaptation, its later ones otherwise."""
    from oipp_est.adaptation import AdaptationPrior

    ds = generate(3, seed=5)
    names = list(ds.objects[2:4])
    folder = tmp_path / "two"
    save_dataset(Dataset(tuple(ds.select(names)), "two"), folder)
    eye = np.broadcast_to(np.eye(3), (2, 3, 3))
    prior = AdaptationPrior((0.0, 0.3, float("inf")), np.array([0.15, 0.6]), np.ones(2, dtype=int), 0.04 * eye,
                            0.001 * eye, 0.01 * eye, np.ones(2), np.ones(2))
    path = tmp_path / "prior.json"
    path.write_text(json.dumps(prior.as_dict()))
    if transport == "ros2":
        pytest.importorskip("cyclonedds", reason="the ROS 2 transport needs the optional 'ros2' extra")
        link = ["--transport", "ros2", "--domain-id", str(100 + (os.getpid() + 7) % 100)]
    else:
        link = udp_ports()
    res = run_replay(folder, tmp_path, *link, "--adapt", str(path), "--throws", "6")
    labels = res["config"]["labels"]
    assert [lab.split("#")[0] for lab in labels] == [names[0], names[1]] * 3
    for name in names:
        own = [float(lab.split("#")[1]) for lab in labels if lab.startswith(name + "#")]
        assert own == sorted(own)
    assert res["catcher"]["object_names"] == [lab.split("#")[0] for lab in labels]
    assert res["catcher"]["throws"] == 6
    assert res["miss_m"] == pytest.approx(res["offline_miss_m"], abs=1e-9)
    plain = res["unadapted_offline_miss_m"]
    assert res["miss_m"][:2] == pytest.approx(plain[:2], abs=1e-12)  # nothing learned before each first
    assert all(abs(m - p) > 1e-4 for m, p in zip(res["miss_m"][2:], plain[2:], strict=True))
    assert set(res["unadapted_offline_success"]) == set(RADII)


def test_replay_with_adapt_refuses_a_bad_window_before_it_starts(sim_folder, tmp_path, capsys):
    from oipp_est.adaptation import AdaptationPrior

    eye = np.eye(3)[None]
    path = tmp_path / "prior.json"
    path.write_text(json.dumps(AdaptationPrior((0.0, float("inf")), np.array([0.3]), np.ones(1, dtype=int),
                                               0.04 * eye, 0.01 * eye, 0.02 * eye, np.ones(1), np.ones(1)).as_dict()))
    args = ["replay", "--data", str(sim_folder), "--format", "oipp", "--throws", "1", "--rate", "0",
            "--json", str(tmp_path / "r.json"), *udp_ports()]
    assert main([*args, "--adapt", str(path), "--adapt-window", "-1"]) == 2
    assert "--adapt-window must be >= 0" in capsys.readouterr().err
    assert main([*args, "--adapt", str(tmp_path / "nope.json")]) == 2
    assert "cannot read a JSON file" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()
