"""The trained models that ship in models/ are what the default configuration loads, and
together they carry a hand-written scene: detection, target and destination."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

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
    for model in [ROOT / "models" / "detector.pt", ROOT / "models" / "grounder.pt", *members]:
        assert model.is_file() and model.stat().st_size < 20 * 1024 * 1024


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
