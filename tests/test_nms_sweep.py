"""bench/nms_sweep.py: its ranking at the shipped NMS settings is the one `saypick eval`
scores, so its other rows measure what the option would change, and the truth's pair
check beside it finds the objects the drop loses."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAYPICK = ROOT / ".venv" / "bin" / "saypick"
SWEEP = ROOT / "bench" / "nms_sweep.py"
SCENES = ROOT / "examples" / "scenarios"


def test_the_default_row_is_the_ap50_saypick_eval_measures(tmp_path: Path) -> None:
    out_json = tmp_path / "eval.json"
    evaluated = subprocess.run([str(SAYPICK), "eval", "--quiet", str(SCENES), "--json",
                                str(out_json)], capture_output=True, text=True, cwd=ROOT,
                               timeout=300)
    assert evaluated.returncode == 0, evaluated.stderr
    swept = subprocess.run([sys.executable, str(SWEEP), str(SCENES), "--demote", "0.5",
                            "--drop", "0.4", "0.6", "0.65"], capture_output=True, text=True,
                           cwd=ROOT, timeout=300)
    assert swept.returncode == 0, swept.stderr
    rows = re.findall(r"^\s+(\S+)\s+(\S+)\s+(\S+)%\s+(\S+)\s+(\S+)%\s+(\S+)%(.*)$",
                      swept.stdout, re.MULTILINE)
    # a drop under the demotion is what the plugin refuses: no row for it
    assert [(demote, drop) for demote, drop, *_ in rows] == [("0.50", "0.60"), ("0.50", "0.65")]
    default = [row for row in rows if "(default)" in row[6]]
    assert len(default) == 1
    ap = json.loads(out_json.read_text())["detection_ap50"]
    assert float(default[0][2]) == pytest.approx(100 * ap, abs=0.01)
    assert ap < 1.0  # the example piles are not all found first: a figure that can move
    # a box on a pile's second object is dropped for the box on the first: the truth,
    # sparing it, finds that object too
    assert float(default[0][5]) > float(default[0][2])


def test_an_overlap_outside_0_to_1_is_refused_by_name() -> None:
    done = subprocess.run([sys.executable, str(SWEEP), str(SCENES), "--drop", "1.5"],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 2
    assert "--drop 1.5: an overlap is between 0 and 1" in done.stderr
