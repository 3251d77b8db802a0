"""bench/pair_check.py: it trains the pair check on generated scenes and measures AP50
without and with it on the held-out ones, and refuses a folder without scenes by name."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench" / "pair_check.py"


def test_it_trains_on_generated_scenes_and_measures_the_held_out_ones(
        generated_scenes: Path) -> None:
    done = subprocess.run([sys.executable, str(BENCH), "--data", str(generated_scenes),
                           "--epochs", "1"], capture_output=True, text=True, cwd=ROOT,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert re.search(r"^\d+ pairs to learn from \(\d+ on two objects\)", done.stdout, re.M)
    assert re.search(r"^epoch 1: loss [\d.]+; held-out pairs: precision", done.stdout, re.M)
    row = re.search(r"^AP50, held-out training scenes \(1\): without the check ([\d.]+)%, "
                    r"at 0.5 ([\d.]+)%", done.stdout, re.M)
    assert row is not None, done.stdout
    assert 0.0 <= float(row.group(1)) <= 100.0 and 0.0 <= float(row.group(2)) <= 100.0


def test_a_folder_without_scenes_is_refused_by_name(tmp_path: Path) -> None:
    (tmp_path / "train").mkdir()
    done = subprocess.run([sys.executable, str(BENCH), "--data", str(tmp_path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2
    assert f"{tmp_path / 'train'}: no scenes" in done.stderr
