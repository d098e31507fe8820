"""The Python examples of the docs run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "docs" / "runtime.md", ROOT / "README.md"]


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_the_runtime_example_is_there():
    assert any("catcher.step" in block for block in python_blocks(DOCS[0]))


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_python_examples_run(path, capsys):
    blocks = [b for b in python_blocks(path) if "catcher" in b.lower()]
    for block in blocks:
        scope: dict = {}
        exec(compile(block, str(path), "exec"), scope)  # noqa: S102 - the docs' own examples
        out = capsys.readouterr().out
        assert "done" in out, f"{path.name}: the example did not end its throw: {out!r}"


API = ROOT / "docs" / "api.md"


def test_the_api_page_covers_every_task():
    text = API.read_text()
    for task in ("Load a recording", "Predict the impact point", "Give any predictor a calibrated",
                 "Control one step", "Run a closed loop", "Plug in your own predictor", "Plug in your own controller",
                 "Find where prediction errors cost catches"):
        assert f"## {task}" in text
    assert len(python_blocks(API)) == 8


@pytest.mark.parametrize("index", range(8))
def test_api_examples_run(index, capsys):
    block = python_blocks(API)[index]
    assert len(block.strip().splitlines()) <= 40, "an API example stays short"
    exec(compile(block, f"{API}#{index}", "exec"), {})  # noqa: S102 - the docs' own examples
    assert capsys.readouterr().out.strip(), "every example prints its result"


@pytest.mark.parametrize("package", ["oipp_est", "oipp_learn", "oipp_ctrl"])
def test_every_public_name_resolves(package):
    import importlib

    module = importlib.import_module(package)
    assert module.__all__ and sorted(module.__all__) == sorted(dir(module))
    for name in module.__all__:
        assert getattr(module, name) is not None, f"{package}.{name}"
    with pytest.raises(AttributeError, match="no attribute"):
        module.not_a_public_name  # noqa: B018
