"""Progress bars: on for a terminal, quiet otherwise, forced either way by the environment."""

from __future__ import annotations

from oipp_est import progress as prog


def test_bars_follow_the_terminal_unless_forced(monkeypatch, capsys):
    monkeypatch.delenv(prog.ENV, raising=False)
    assert prog._disable(True) is None  # tqdm: on only when stderr is a terminal
    assert prog._disable(False) is True
    monkeypatch.setenv(prog.ENV, "1")
    assert prog._disable(True) is False and prog._disable(False) is True  # the caller's "off" wins
    with prog.progress(total=3, desc="phase", unit="step") as bar:
        bar.update(3)
    assert "phase: 100%" in capsys.readouterr().err
    monkeypatch.setenv(prog.ENV, "0")
    assert prog._disable(True) is True
    for _ in prog.progress(range(3), desc="quiet"):
        pass
    assert capsys.readouterr().err == ""
