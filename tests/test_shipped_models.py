"""The trained models that ship in models/ are what the default configuration loads, and
together they carry a hand-written scene: detection, target and destination."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import torch

from orchestrator.checkpoints import average_checkpoints
from orchestrator.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SAYPICK = ROOT / ".venv" / "bin" / "saypick"
DEMO = ROOT / "examples" / "scenarios" / "demo.yaml"


def test_the_default_configuration_uses_the_shipped_models() -> None:
    config = load_config()
    assert config.plugins["detector"].name == "ssd-objectness"
    assert config.plugins["grounder"].name == "listener"
    # and every listener the ensemble reads ships beside them
    ensemble = load_config(ROOT / "config" / "ensemble.yaml").plugins["grounder"]
    members = [ROOT / path for path in ensemble.options["checkpoint"]]
    assert len(members) == 3
    shipped = [ROOT / "models" / name for name in ("detector.pt", "grounder.pt", "grounder-a.pt")]
    for model in [*shipped, *members]:
        assert model.is_file() and model.stat().st_size < 20 * 1024 * 1024


def test_the_default_listener_is_the_average_its_docs_name() -> None:
    """models/grounder.pt is `saypick train average models/grounder-a.pt
    models/grounder-d.pt --weights 0.7 0.3` (docs/grounder.md): both ship, so anyone can
    make it again, and a retrained member cannot silently leave it stale."""
    made = average_checkpoints([ROOT / "models" / "grounder-a.pt",
                                ROOT / "models" / "grounder-d.pt"], [0.7, 0.3])
    shipped = torch.load(ROOT / "models" / "grounder.pt", map_location="cpu",
                         weights_only=False)
    assert shipped["vocab"] == made["vocab"] and shipped["config"] == made["config"]
    assert [m["weight"] for m in shipped["averaged_from"]] == [0.7, 0.3]
    assert set(shipped["model"]) == set(made["model"])
    for name, weight in made["model"].items():  # to float rounding, whatever the CPU
        assert torch.allclose(shipped["model"][name], weight, rtol=0, atol=1e-6), name


def test_the_shipped_models_pick_the_demo_objects(tmp_path: Path) -> None:
    """End to end on a hand-written scene: the default config's trained detector and
    listener, through the real `saypick eval`."""
    out = tmp_path / "eval.json"
    done = subprocess.run([str(SAYPICK), "eval", str(DEMO), "--json", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert result["n_instructions"] >= 3
    assert result["detection_ap50"] >= 0.9
    assert result["destination_top1"] >= 0.99
    assert result["target_top1_with_clarification"] >= 0.66
