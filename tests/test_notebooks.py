"""The notebooks and their jupytext twins agree, and git holds them without outputs.

(nbmake executes every notebook as part of the same pytest run.)
"""

import json
import pathlib

import jupytext
import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
EXPECTED = ["01_quickstart", "02_anatomy_of_the_guided_field", "03_gain_sweep", "04_state_tracking",
            "05_bring_your_own_model"]


def test_all_five_notebooks_exist():
    assert [p.stem for p in NOTEBOOKS] == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_twin_in_sync_and_outputs_stripped(path):
    nb = jupytext.read(path)
    twin = jupytext.read(path.with_suffix(".py"))
    src = lambda n: [(c.cell_type, c.source.strip()) for c in n.cells]  # noqa: E731
    assert src(nb) == src(twin), f"{path.name} and its .py twin differ: run `jupytext --sync {path}`"
    raw = json.loads(path.read_text())
    code = [c for c in raw["cells"] if c["cell_type"] == "code"]
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in code)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebooks_use_only_public_names(path):
    code = path.with_suffix(".py").read_text()
    for line in code.splitlines():
        if line.startswith(("import ", "from ")):
            assert "._" not in line and " _" not in line.split("import", 1)[-1], line
