"""`saypick data generate`: real pybullet scenes, their files, and the truth of their words."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cli import main
from orchestrator.scenario import load_scenario
from orchestrator.types import BOX_CODES
from plugins.robot.pybullet import PyBulletRobot
from plugins.robot.pybullet.workcell import BinLayout
from training.generate import generate, image_boxes
from training.instructions import ORDINALS, SHAPE_AFTER, SHAPE_BEFORE
from training.scenes import is_zeroshot, sample_scene

SIZE = 256  # small images keep the tests quick; the layout of the files is the same
TRAIN_SCENES = 3


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data")
    code = main(["data", "generate", "--out", str(out), "--split", "train", "--scenes",
                 str(TRAIN_SCENES), "--seed", "7", "--image-size", str(SIZE), "--quiet"])
    assert code == 0
    generate(out, "zeroshot", 2, seed=7, image_size=SIZE, progress=False)
    return out


def _scenes(data: Path, split: str) -> list[tuple[Path, dict]]:
    files = sorted((data / split).glob(f"{split}-*.yaml"))
    return [(f, json.loads(f.with_name(f.name[:-5] + ".json").read_text())) for f in files]


def test_every_file_loads_and_every_visible_object_has_three_valid_instructions(data: Path):
    scenes = _scenes(data, "train")
    assert len(scenes) == TRAIN_SCENES
    for path, record in scenes:
        scenario = load_scenario(path)
        assert 10 <= len(scenario.objects) <= 30
        assert (path.parent / record["image"]).exists() and (path.parent / record["depth"]).exists()
        settled = {o["id"]: o for o in record["objects"]}
        targetable = [o for o in record["objects"] if o["targetable"]]
        assert len(targetable) >= 0.8 * len(scenario.objects)  # few are hidden or fell out
        for obj in targetable:
            assert sum(i.target == obj["id"] for i in scenario.instructions) >= 3, obj["id"]
        for instruction in scenario.instructions:
            assert settled[instruction.target]["targetable"]
            assert instruction.destination in BOX_CODES
            assert instruction.destination != settled[instruction.target]["box"]
        with np.load(path.parent / record["depth"]) as depth:
            assert depth["depth"].shape == (SIZE, SIZE)
            assert 1.0 < float(np.median(depth["depth"])) < 1.6  # the camera is 1.45 m up


def test_rebuilding_a_file_gives_the_recorded_scene_and_boxes(data: Path):
    robot = PyBulletRobot({"image_width": SIZE, "image_height": SIZE})
    try:
        for path, record in _scenes(data, "train")[:2]:
            robot.robot_load_scenario(load_scenario(path))
            frame = robot.robot_capture()
            boxes = image_boxes(frame.truth.labels, frame.truth.object_ids)
            positions = {s.id: s.position for s in robot.robot_objects()}
            for obj in record["objects"]:
                assert boxes[obj["id"]]["bbox"] == obj["bbox"], obj["id"]
                assert boxes[obj["id"]]["visible_px"] == obj["visible_px"]
                np.testing.assert_allclose(positions[obj["id"]], obj["position"], atol=2e-4)
            # the boxes are the tight boxes of each object's segmentation pixels
            labels = frame.truth.labels
            index = max(range(len(record["objects"])),
                        key=lambda i: record["objects"][i]["visible_px"])
            x, y, w, h = record["objects"][index]["bbox"]
            ys, xs = np.nonzero(labels == index)
            assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x, y, x + w, y + h)
    finally:
        robot.robot_close()


def test_zeroshot_kinds_appear_only_in_the_zeroshot_split(data: Path):
    for split in ("train", "val"):
        for index in range(150):
            sampled = sample_scene(split, 3, index)
            assert not [o.id for o in sampled.scenario.objects
                        if is_zeroshot(sampled.kinds[o.id], o.shape)]
    for _, record in _scenes(data, "train"):
        assert not any(o["zeroshot"] for o in record["objects"])
    for _, record in _scenes(data, "zeroshot"):
        unseen = [o for o in record["objects"] if is_zeroshot(o["kind"], o["shape"])]
        assert len(unseen) >= 4 and all(o["zeroshot"] for o in unseen)


def test_the_same_seed_writes_the_same_bytes_scene_by_scene(data: Path, tmp_path: Path):
    generate(tmp_path, "train", 1, seed=7, image_size=SIZE, start=1, progress=False)
    name = "train-7-00001"
    for suffix in (".yaml", ".png", ".depth.npz", ".json"):
        assert (tmp_path / "train" / f"{name}{suffix}").read_bytes() == (
            data / "train" / f"{name}{suffix}").read_bytes(), suffix


def test_ambiguous_instructions_have_answers_and_unique_ones_none(data: Path):
    total = ambiguous = 0
    for path, record in _scenes(data, "train") + _scenes(data, "zeroshot"):
        scenario = load_scenario(path)
        assert len(scenario.instructions) == len(record["instructions"])
        for spec, meta in zip(scenario.instructions, record["instructions"], strict=True):
            assert spec.text == meta["text"] and spec.target == meta["target"]
            total += 1
            if meta["ambiguous"]:
                ambiguous += 1
                assert spec.answers and all(a.strip() != "the one" for a in spec.answers)
                assert spec.target in meta["candidates"] and len(meta["candidates"]) >= 2
            else:
                assert spec.answers == () and meta["candidates"] == [spec.target]
    assert 0.12 <= ambiguous / total <= 0.38


def test_position_relation_and_ordinal_words_are_true_of_the_settled_scene(data: Path):
    layout = BinLayout()
    checked = {"box": 0, "region": 0, "relation": 0, "ordinal": 0}
    for _, record in _scenes(data, "train") + _scenes(data, "zeroshot"):
        objects = {o["id"]: o for o in record["objects"]}
        for meta in record["instructions"]:
            text = meta["text"].lower()
            target = objects[meta["target"]]
            x, y, z = target["position"]
            for fact in meta["facts"]:
                if fact["type"] == "box":
                    assert target["box"] == fact["box"]
                    checked["box"] += 1
                elif fact["type"] == "region" and fact["region"] in ("left", "right"):
                    cx, _ = layout.center(target["box"])
                    u = (x - cx) / layout.inner_x
                    assert u < -0.2 if fact["region"] == "left" else u > 0.2
                    checked["region"] += 1
                elif fact["type"] == "relation" and meta["noise"] is None:
                    anchor = objects[fact["anchor"]]
                    rel = fact["relation"]
                    if rel == "left_of":
                        assert "left" in text and x < anchor["position"][0] - 0.03
                    elif rel == "right_of":
                        assert "right" in text and x > anchor["position"][0] + 0.03
                    elif rel == "on_top_of":
                        assert " on " in text or "top of" in text
                        assert z > anchor["position"][2]
                    elif rel == "under":
                        assert z < anchor["position"][2]
                    checked["relation"] += 1
                elif fact["type"] == "ordinal" and fact["from"] in ("left", "right"):
                    among = sorted(fact["among"], key=lambda i: objects[i]["position"][0],
                                   reverse=fact["from"] == "right")
                    assert among.index(meta["target"]) + 1 == fact["rank"]
                    word = ORDINALS[fact["rank"] - 1]
                    extreme = "leftmost" if fact["from"] == "left" else "rightmost"
                    if meta["noise"] is None:
                        assert word in text or (fact["rank"] == 1 and extreme in text)
                    checked["ordinal"] += 1
    assert all(n > 0 for n in checked.values()), checked


def test_shape_words_are_true_of_the_settled_objects(data: Path):
    """"the long box", "the bottle lying on its side": checked against the object's own
    sides and how its body is turned as it settled, which the file records."""
    checked = 0
    for _, record in _scenes(data, "train") + _scenes(data, "zeroshot"):
        objects = {o["id"]: o for o in record["objects"]}
        for meta in record["instructions"]:
            for fact in meta["facts"]:
                if fact["type"] != "shape":
                    continue
                target = objects[meta["target"]]
                order = sorted(range(3), key=lambda i: -target["sides"][i])
                first, second, third = (target["sides"][i] for i in order)
                long_up = target["axis_up"][order[0]]
                thin_up = target["axis_up"][order[2]]
                # the recorded turn is the body's: the physics engine's own bounding box
                # of the settled body is exactly as tall as those sides turned that way
                lo, hi = target["aabb"]
                turned = sum(s * u for s, u in zip(target["sides"], target["axis_up"],
                                                   strict=True))
                assert abs((hi[2] - lo[2]) - turned) < 2e-3, meta["text"]
                shape = fact["shape"]
                if shape == "upright":  # the long axis within about 25 degrees of vertical
                    assert first >= 1.6 * second and long_up >= 0.9, meta["text"]
                elif shape == "long":
                    assert first >= 2.0 * second and long_up <= 0.5, meta["text"]
                elif shape == "lying":  # a rod on its side, never a box on its largest face
                    assert long_up <= 0.34 and third >= 0.5 * second, meta["text"]
                    assert target["shape"] != "box" or thin_up <= 0.34, meta["text"]
                else:
                    assert third <= 0.3 * second and thin_up >= 0.9, meta["text"]
                if meta["noise"] is None:
                    words_said = re.findall(r"[a-z']+", meta["text"].lower())
                    text = " " + " ".join(words_said) + " "
                    words = SHAPE_BEFORE[shape] + SHAPE_AFTER[shape]
                    assert any(f" {w} " in text for w in words), meta["text"]
                checked += 1
    assert checked > 0


def test_the_generator_never_writes_the_words_kept_for_measuring_unseen_phrasing(data: Path):
    """bench/restyle.py measures words no training sentence holds; the generator's word
    lists must stay clear of them, or that figure stops meaning what the README says."""
    import re
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from restyle import SYNONYMS

    from training.instructions import COLOR_WORDS, NOUN_KINDS

    held_out = set(SYNONYMS.values())
    listed = {w for words in COLOR_WORDS.values() for phrase in words for w in phrase.split()}
    listed |= {w for phrase in NOUN_KINDS for w in phrase.split()}
    assert not listed & held_out
    for split in ("train", "zeroshot"):
        for path, _ in _scenes(data, split):
            for instruction in load_scenario(path).instructions:
                for text in (instruction.text, *instruction.answers):
                    words = set(re.findall(r"[a-z]+", text.lower()))
                    assert not words & held_out, text
