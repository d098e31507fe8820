"""Platform stalls: the probe, its record, and deadline misses attributed to them."""

from __future__ import annotations

import json
import math
import time

import pytest

from oipp_ctrl.cli import main
from oipp_ctrl.cli.replay import _stall_summary
from oipp_ctrl.runtime import stalls
from oipp_ctrl.runtime.realtime import RealtimeError
from oipp_ctrl.runtime.replay import ThrowReplay
from oipp_ctrl.runtime.stalls import StallRecord, probe, stall_probes


def test_the_probe_records_exactly_the_sleeps_that_ended_late(monkeypatch):
    real_sleep, calls = time.sleep, []

    def sleep(s):  # the fourth sleep is held up 30 ms, as by a paused machine
        calls.append(s)
        real_sleep(s + (0.03 if len(calls) == 4 else 0.0))

    monkeypatch.setattr(stalls.time, "sleep", sleep)
    found, n = probe(lambda: len(calls) >= 8, period=0.002, late=0.01)
    assert n == 8
    assert len(found) == 1
    start, end = found[0]
    assert 0.032 <= end - start < 0.2


def test_machine_wide_stalls_are_those_of_every_core_at_once():
    rec = StallRecord({0: [(1.0, 1.05), (2.0, 2.004)], 1: [(1.02, 1.08), (3.0, 3.01)]}, seconds=10.0)
    assert rec.all() == [(1.0, 1.05), (1.02, 1.08), (2.0, 2.004), (3.0, 3.01)]
    assert rec.machine_wide() == [(1.02, 1.05)]
    assert rec.overlapping(1.06, 1.07) and rec.overlapping(2.9, 3.0001) and not rec.overlapping(2.01, 2.9)
    s = rec.summary()
    assert (s["stalls"], s["per_core"], s["machine_wide"]) == (4, {"0": 2, "1": 2}, 1)
    assert s["max_ms"] == pytest.approx(60.0) and s["machine_wide_max_ms"] == pytest.approx(30.0)
    assert s["total_ms"] == pytest.approx(50 + 4 + 60 + 10)


def test_late_samples_are_grouped_into_runs_and_matched_with_stalls():
    nan = math.nan
    # (due, published, answered): samples 1-2 late in a row (2 never answered), 4 late alone
    timeline = [(0.0, 0.0, 0.002), (1.0, 1.03, 1.04), (2.0, 2.0, nan), (3.0, 3.0, 3.001), (4.0, 4.0, 4.02)]
    run = ThrowReplay(0.1, timeline, late=0, injected={})
    assert run.latency_ms == pytest.approx([2.0, 10.0, 1.0, 20.0])
    assert run.unanswered == 1
    assert run.late_runs(0.0083) == [(1.0, 2.0083, 2), (4.0, 4.02, 1)]
    # a stall before the first late sample was published (it held the sender) counts for its run
    rec = StallRecord({0: [(1.001, 1.029)]}, seconds=5.0)
    summary = _stall_summary([run], rec, 8.3)
    assert (summary["miss_runs"], summary["miss_runs_during_stalls"], summary["deadline_misses_during_stalls"]) \
        == (2, 1, 2)
    assert _stall_summary([run], None, 8.3) is None


def test_probes_run_on_each_core_and_report_when_the_block_ends():
    with stall_probes(None, cores=[0], period=0.002) as rec:
        assert rec.cores == {}
        time.sleep(0.2)
    assert set(rec.cores) == {0} and rec.seconds >= 0.2
    assert all(b > a for a, b in rec.cores[0])


def test_a_probe_that_cannot_start_says_why():
    with pytest.raises(RealtimeError, match="stall probe on core 0 did not start: real-time priority 100 outside"):
        with stall_probes(100, cores=[0]):
            pass


def test_bench_stalls_writes_the_machine_floor(tmp_path):
    out = tmp_path / "stalls.json"
    assert main(["bench", "stalls", "--seconds", "0.3", "--period", "0.002", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert {"cores", "seconds", "stalls", "per_core", "max_ms", "total_ms", "machine_wide", "per_minute",
            "config"} <= set(res)
    assert res["seconds"] >= 0.3 and res["config"] == {"priority": None, "period": 0.002, "late": stalls.LATE}
