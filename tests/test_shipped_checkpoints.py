"""The shipped checkpoints agree with checkpoints/manifest.json (config, size, steps), so the manifest cannot drift."""

import json
import pathlib

import pytest
from flax import nnx

from models import checkpoint, wam
from models.config import WAMConfig

ROOT = pathlib.Path(__file__).resolve().parents[1] / "checkpoints"
MANIFEST = json.loads((ROOT / "manifest.json").read_text())


@pytest.mark.parametrize("name", sorted(MANIFEST["checkpoints"]))
def test_manifest_entry_matches_its_checkpoint(name):
    entry = MANIFEST["checkpoints"][name]
    ck = checkpoint.load(ROOT / name, task=entry["task"], arch=entry["arch"])
    # The manifest's config, read the way checkpoints are read (fields it predates take their defaults).
    assert ck.config == WAMConfig.from_dict(entry["model_config"])
    assert wam.param_count(nnx.merge(ck.graphdef, ck.params)) == entry["params"]
    if "stages" in entry:
        stages = entry["stages"]
        assert [s["stage"] for s in stages] == list(range(1, len(stages) + 1))
        assert sum(s["steps"] for s in stages) == entry["steps"]
        assert entry["final_val_loss"] == stages[-1]["final_val_loss"]
        assert all((ROOT / "train_logs" / f"{name[:-5]}_stage{s['stage']}_loss.csv").exists() for s in stages)
    assert entry["date"] >= max([s["date"] for s in entry.get("stages", [])], default="")
