"""One dependency direction: the core imports neither models nor sim, models imports no sim, sim imports no apps.

`fbfm_jax.apps` is the one place that wires `models` and `sim` into the core. Every import statement of every
module counts, function-local ones included (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _imports(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _modules(package: str, exclude: str | None = None):
    for path in sorted((ROOT / package).rglob("*.py")):
        if exclude is None or exclude not in path.relative_to(ROOT).parts:
            yield path


RULES = [
    ("fbfm_jax", "apps", ("models", "sim", "flax", "mujoco")),
    ("models", None, ("sim", "fbfm_jax.apps", "mujoco")),
    ("sim", None, ("models", "fbfm_jax.apps")),
]


@pytest.mark.parametrize(("package", "exclude", "forbidden"), RULES, ids=[r[0] for r in RULES])
def test_package_imports_only_downward(package, exclude, forbidden):
    offenders = []
    for path in _modules(package, exclude):
        bad = sorted(n for n in _imports(path) if any(n == f or n.startswith(f + ".") for f in forbidden))
        if bad:
            offenders.append(f"{path.relative_to(ROOT)}: {', '.join(bad)}")
    assert not offenders, "imports against the layering:\n" + "\n".join(offenders)


def test_the_check_sees_local_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from sim import registry\n    import models.wam\n")
    assert {"sim", "sim.registry", "models.wam"} <= _imports(probe)


def test_the_longest_first_order_names_files_that_exist():
    """tests/conftest.py starts the slowest files first; a renamed file would silently drop out of that order."""
    from tests.conftest import LONGEST_FIRST

    root = pathlib.Path(__file__).resolve().parents[1]
    assert len(set(LONGEST_FIRST)) == len(LONGEST_FIRST)
    assert [f for f in LONGEST_FIRST if not (root / f).is_file()] == []
