"""bench/restyle.py: the rewritten scenario files load, keep their scenes and ground truth,
and say the same things in words the instruction generator never uses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from orchestrator.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "scenarios" / "demo.yaml"


def test_restyled_files_keep_the_scene_and_each_style_rewrites_as_said(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "restyle.py"), str(DEMO),
                           "--out", str(tmp_path)], capture_output=True, text=True, check=True)
    assert "1 files" in done.stdout
    before, after = load_scenario(DEMO), load_scenario(tmp_path / DEMO.name)
    assert after.objects == before.objects
    assert [(i.target, i.destination) for i in after.instructions] == \
        [(i.target, i.destination) for i in before.instructions]
    assert any(a.text != b.text for a, b in zip(after.instructions, before.instructions,
                                                 strict=True))
    sys.path.insert(0, str(ROOT / "bench"))
    from restyle import in_digits, restyle, telegraph

    assert restyle("Can you put the red mug in the gray bin?") == \
        "Can you put the crimson tumbler in the slate bin?"  # destinations keep their words
    assert in_digits("the Second can from the left, not the first") == \
        "the 2nd can from the left, not the 1st"
    assert telegraph("Could you pick up the red can and put it in the top right box?") == \
        "red can, in top right box"


def test_spoken_files_say_the_same_words_in_order_with_hesitations(tmp_path: Path) -> None:
    subprocess.run([sys.executable, str(ROOT / "bench" / "restyle.py"), str(DEMO), "--out",
                    str(tmp_path), "--style", "spoken"], capture_output=True, text=True,
                   check=True)
    before, after = load_scenario(DEMO), load_scenario(tmp_path / DEMO.name)
    assert after.objects == before.objects
    sys.path.insert(0, str(ROOT / "bench"))
    from restyle import FILLERS, speak

    text = "pick up the yellow book in the bottom left box and put it in the top right box"
    said = speak(text)
    assert said == speak(text) != text  # seeded: the same rewording every time
    pieces = {piece for filler in FILLERS for piece in filler.split()}  # "you know,"
    words = [w for w in said.split() if w not in pieces]
    kept = [w for i, w in enumerate(words) if i == 0 or w != words[i - 1]]
    assert kept == text.split()  # nothing dropped or reordered, only added
    for spoken, written in zip(after.instructions, before.instructions, strict=True):
        assert (spoken.target, spoken.destination) == (written.target, written.destination)


def test_a_broken_file_is_named_and_nothing_is_written(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: 1\nname: bad\nobjects: []\ninstructions: []\ncolour: red\n")
    # a good file named first is not written either: all are checked before any
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "restyle.py"), str(DEMO),
                           str(bad), "--out", str(tmp_path / "out")], capture_output=True,
                          text=True)
    assert done.returncode == 2 and "bad.yaml" in done.stderr
    assert not (tmp_path / "out").exists()
