"""`saypick train average`: one checkpoint from the weighted mean of several."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from orchestrator import cli
from orchestrator.checkpoints import average_checkpoints, load_resume_state, resume_path
from orchestrator.errors import TrainingError
from orchestrator.types import BBox, CameraFrame, CameraModel, Detection
from plugins.detector.ssd.detect import LoadedDetector
from plugins.grounder.listener import ListenerGrounder

ROOT = Path(__file__).resolve().parents[1]
LISTENER = ROOT / "models" / "grounder-a.pt"
FINE_TUNED = ROOT / "models" / "grounder-d.pt"  # LISTENER given eight epochs on new scenes
DETECTOR = ROOT / "models" / "detector.pt"


def _scene(generated_scenes: Path) -> tuple[CameraFrame, list[Detection]]:
    folder = generated_scenes / "train"
    record = json.loads(sorted(folder.glob("train-*.json"))[0].read_text())
    rgb = cv2.cvtColor(cv2.imread(str(folder / f"{record['name']}.png")), cv2.COLOR_BGR2RGB)
    depth = np.load(folder / f"{record['name']}.depth.npz")["depth"].astype(np.float32)
    cam = record["camera"]
    camera = CameraModel(rgb.shape[1], rgb.shape[0], tuple(cam["view_matrix"]),
                         tuple(cam["projection_matrix"]), cam["near"], cam["far"])
    boxes = [Detection(BBox(*o["bbox"]), 1.0) for o in record["objects"]
             if o.get("bbox") and o["visible_px"] >= 30]
    return CameraFrame(rgb, depth, camera), boxes


def test_an_averaged_listener_holds_its_members_mean_word_by_word_and_grounds(
        generated_scenes: Path, tmp_path: Path) -> None:
    out = tmp_path / "soup.pt"
    assert cli.main(["train", "average", str(LISTENER), str(FINE_TUNED),
                     "--weights", "1", "3", "--out", str(out)]) == 0
    soup = torch.load(out, weights_only=False)
    a, b = (torch.load(p, weights_only=False) for p in (LISTENER, FINE_TUNED))
    name = "cnn.layers.0.0.weight"
    assert torch.allclose(soup["model"][name], 0.25 * a["model"][name] + 0.75 * b["model"][name])
    # the vocabularies differ (each run adds the misspellings of its own data): words
    # are matched by word, and a word one member never learnt takes the other's vector
    assert set(soup["vocab"]) == set(a["vocab"]) | set(b["vocab"]) != set(a["vocab"])
    words = "text.words.weight"

    def row(data: dict, word: str) -> torch.Tensor:
        return data["model"][words][data["vocab"].index(word)]

    assert torch.allclose(row(soup, "duck"), 0.25 * row(a, "duck") + 0.75 * row(b, "duck"))
    only_b = next(w for w in b["vocab"] if w not in a["vocab"])
    assert torch.allclose(row(soup, only_b), row(b, only_b))
    assert soup["config"]["vocab_size"] == len(soup["vocab"])
    assert [m["weight"] for m in soup["averaged_from"]] == [0.25, 0.75]
    assert "optimizer" not in soup

    frame, boxes = _scene(generated_scenes)
    sentence = ["put the duck in the top left box"]
    grounded = ListenerGrounder({"checkpoint": str(out)}).grounder_ground(
        sentences=sentence, frame=frame, detections=boxes)
    alone = ListenerGrounder({"checkpoint": str(LISTENER)}).grounder_ground(
        sentences=sentence, frame=frame, detections=boxes)
    assert len(grounded.object_scores) == len(boxes)
    assert not np.allclose(grounded.object_scores, alone.object_scores)


def test_a_detector_averaged_with_itself_finds_the_same_boxes(generated_scenes: Path,
                                                              tmp_path: Path) -> None:
    out = tmp_path / "detector.pt"
    assert cli.main(["train", "average", str(DETECTOR), str(DETECTOR),
                     "--weights", "0.3", "0.7", "--out", str(out)]) == 0
    frame, _ = _scene(generated_scenes)
    found = LoadedDetector.from_checkpoint(out).detect(frame.rgb, depth=frame.depth)
    shipped = LoadedDetector.from_checkpoint(DETECTOR).detect(frame.rgb, depth=frame.depth)
    assert found and len(found) == len(shipped)
    for (box, score), (box0, score0) in zip(found, shipped, strict=True):
        assert np.allclose(box, box0, atol=1e-3) and abs(score - score0) < 1e-4


@pytest.mark.parametrize(("paths", "weights", "message"), [
    ([LISTENER, DETECTOR], None, "kind 'ssd-objectness', but .* 'listener'"),
    ([LISTENER, ROOT / "models" / "grounder-b.pt"], None, "differs .* in crop"),
    ([LISTENER], None, "two checkpoints or more"),
    ([LISTENER, FINE_TUNED], [1.0], "1 weights for 2 checkpoints"),
    ([LISTENER, FINE_TUNED], [1.0, 0.0], "must be above 0"),
    ([LISTENER, Path("nothing.pt")], None, "nothing.pt: not a readable checkpoint"),
    ([LISTENER, ROOT / "README.md"], None, "README.md: not a file torch saved"),
])
def test_only_checkpoints_of_one_network_average(paths: list[Path], weights: list[float] | None,
                                                 message: str) -> None:
    with pytest.raises(TrainingError, match=message):
        average_checkpoints([str(p) for p in paths], weights)


def test_an_unreadable_optimizer_state_stops_a_resume_with_a_clear_error(tmp_path: Path
                                                                        ) -> None:
    """A training checkpoint's optimizer state lives beside it; a broken one names itself
    and the way out instead of ending the run in a traceback."""
    out = tmp_path / "grounder.pt"
    resume_path(out).write_bytes(b"\x00 half a save")
    with pytest.raises(TrainingError, match=r"grounder.resume.pt: not a file torch saved.*"
                                            r"delete it to resume"):
        load_resume_state(out, 3)
    torch.save({"epoch": 3}, resume_path(out))
    with pytest.raises(TrainingError, match="not an optimizer state"):
        load_resume_state(out, 3)
    torch.save({"epoch": 3, "optimizer": {"state": {}}}, resume_path(out))
    assert load_resume_state(out, 3) == {"state": {}}
    assert load_resume_state(out, 4) is None  # another epoch's state: a fresh optimizer
