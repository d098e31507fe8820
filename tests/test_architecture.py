"""The package layering, read from the source: which package may import which.

``oipp_est`` (estimation) never imports ``oipp_learn`` or ``oipp_ctrl``; ``oipp_learn`` never
imports ``oipp_ctrl``; the simulated world (``oipp_est/world``) never imports the filter. Every
``import`` statement counts, the ones inside functions too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FILTER_MODULES = ("oipp_est.ekf", "oipp_est.ekf_core", "oipp_est.ekf_batch", "oipp_est.ekf_online")
"""The filter's modules (``oipp_est.ekf`` covers its submodules by prefix)."""

RULES = [
    ("oipp_est", ("oipp_learn", "oipp_ctrl")),
    ("oipp_learn", ("oipp_ctrl",)),
    ("oipp_est/world", FILTER_MODULES),
]
"""(folder, module prefixes that no file below it may import)."""


def imported_modules(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in a source file below ``root`` (relative imports resolved)."""
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            found.append((node.lineno, base))
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return found


def violations(folder: str, forbidden: tuple[str, ...], root: Path = ROOT) -> list[str]:
    """Each import below ``root/folder`` of a module in (or below) ``forbidden``, as ``file:line module``."""
    out = []
    for path in sorted((root / folder).rglob("*.py")):
        for line, module in imported_modules(path, root):
            if any(module == f or module.startswith(f + ".") for f in forbidden):
                out.append(f"{path.relative_to(root)}:{line} imports {module}")
    return out


@pytest.mark.parametrize(("folder", "forbidden"), RULES, ids=[r[0] for r in RULES])
def test_packages_import_only_downwards(folder, forbidden):
    assert violations(folder, forbidden) == []


def test_the_rule_check_catches_a_violation(tmp_path):
    """A planted import of the filter in the world, inside a function, is reported."""
    bad = tmp_path / "oipp_est" / "world" / "bad.py"
    bad.parent.mkdir(parents=True)
    bad.write_text("def f():\n    from oipp_est.ekf import observe\n    from ..ekf_online import OnlineEKF\n")
    assert violations("oipp_est/world", FILTER_MODULES, tmp_path) == [
        "oipp_est/world/bad.py:2 imports oipp_est.ekf",
        "oipp_est/world/bad.py:2 imports oipp_est.ekf.observe",
        "oipp_est/world/bad.py:3 imports oipp_est.ekf_online",
        "oipp_est/world/bad.py:3 imports oipp_est.ekf_online.OnlineEKF",
    ]
    other = tmp_path / "oipp_learn" / "x.py"
    other.parent.mkdir()
    other.write_text("import oipp_ctrl.registry\n")
    assert violations("oipp_learn", ("oipp_ctrl",), tmp_path) == ["oipp_learn/x.py:1 imports oipp_ctrl.registry"]
