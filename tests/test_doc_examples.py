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
