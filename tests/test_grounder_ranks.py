"""Ordinals read as a rank along a side of the picture (plugins/grounder/listener/ranks.py)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from plugins.grounder.listener.ranks import (
    PLACE_COST,
    RANK_LEAD,
    REPLY_LEAD,
    RankPhrase,
    lead_with,
    pick_by_rank,
    rank_phrase,
    reply_scores,
)

ROOT = Path(__file__).resolve().parents[1]
SAYPICK = ROOT / ".venv" / "bin" / "saypick"


@pytest.mark.parametrize(("sentence", "rank", "side", "rest"), [
    ("pick the 2nd red can from the left and put it in the top left box", 2, "left",
     "pick the red can and put it in the top left box"),
    ("the third one counting from the right side", 3, "right", "the one"),
    ("get the third block frpm the bototm to the front-right bin", 3, "bottom",
     "get the block to the front right bin"),
    ("the last block from the top", -1, "top", "the block"),
    ("the second to last can from the left", -2, "left", "the can"),
    ("the first can on the left", 1, "left", "the can"),
    ("first yellow toy from left, in top box", 1, "left", "yellow toy in top box"),
    ("the middle one of the three cans", 0, "left", "the cans"),
    ("the second book from the bottom right next to the package", 2, "bottom",
     "the book right next to the package"),
    ("grab the left-most cup", 1, "left", "grab the cup"),
    ("the rightmost rightmost can", 1, "right", "the can"),  # said twice
    ("the bottom-most can", 1, "bottom", "the can"),
    ("the mug furthest to the right", 1, "right", "the mug"),
    ("grab the blue cup nearest the front", 1, "bottom", "grab the blue cup"),
    ("the can on the far left", 1, "left", "the can"),
    ("the purple can in the bottom right box, the upper one of the two", 1, "top",
     "the purple can in the bottom right box"),
    ("pick up the lower one in the left box", 1, "bottom", "pick up the one in the left box"),
    ("take the one on the far right in the lower left box", 1, "right",
     "take the one in the lower left box"),
])
def test_a_rank_is_read_with_its_side_and_the_sentence_left_without_it(
        sentence: str, rank: int, side: str, rest: str) -> None:
    assert rank_phrase(sentence) == RankPhrase(rank, side, rest)


@pytest.mark.parametrize("sentence", [
    "move the can to the top left box",  # a box's name
    "first take the cup from the left box",  # "from" a box, not from a side
    "first take the cup from the left",  # "first" orders the actions
    "the one at the top, like, of the bin",  # a place in a box, said with a filler
    "the one in the middle",  # mostly the middle of its box
    "the second can from the top right bin",
    "the cup left of the mug",  # relations
    "the one on top of the red box",
    "take the one on the left of the mug",
    "the cup closest to the mug",
    "the can at the back of the top left box",  # a place in a box
    "put the cup in the one on the left",  # where it goes
])
def test_box_names_relations_and_places_are_not_ranks(sentence: str) -> None:
    assert rank_phrase(sentence) is None


def _boxes(*xs_ys: tuple[float, float]) -> np.ndarray:
    return np.array([[x, y, 20.0, 20.0] for x, y in xs_ys], np.float32)


def test_the_pick_is_the_rank_among_the_candidates_the_rest_of_the_sentence_fits() -> None:
    # three cans in a row (scores near the best), a mug further left that scores low,
    # and a second box on the middle can
    boxes = _boxes((100, 50), (200, 52), (300, 48), (10, 50), (203, 50))
    rest = np.array([0.80, 0.75, 0.78, 0.30, 0.74])
    flat = np.zeros(5)  # the whole sentence read no better for any of them

    def pick(rank: int, side: str, scores: np.ndarray = flat) -> tuple[int, int] | None:
        return pick_by_rank(RankPhrase(rank, side, ""), rest, scores, boxes)

    assert [pick(1, "left"), pick(2, "left"), pick(3, "left")] == [(0, 0), (1, 1), (2, 2)]
    assert pick(-1, "left") == (2, 2) and pick(2, "right") == (1, 1)  # not the copy, 4
    assert pick(4, "left") is None  # only three
    # the network's reading of the whole sentence decides only past a place's cost
    assert pick(2, "left", np.array([0.0, 0.0, PLACE_COST * 0.9, 0.0, 0.0])) == (1, 1)
    assert pick(2, "left", np.array([0.0, 0.0, PLACE_COST * 1.1, 0.0, 0.0])) == (2, 1)
    column = _boxes((50, 300), (52, 100), (48, 200))
    same, none = np.full(3, 0.7), np.zeros(3)
    assert pick_by_rank(RankPhrase(1, "top", ""), same, none, column) == (1, 1)
    assert pick_by_rank(RankPhrase(1, "bottom", ""), same, none, column) == (0, 0)
    assert pick(0, "left") == (1, 1)  # the middle of three
    assert pick(-2, "left") == (1, 1)  # the second to last
    # a group of one has no order to read, two no middle: the network's reading stands
    assert pick_by_rank(RankPhrase(0, "left", ""), np.array([0.9, 0.9]), np.zeros(2),
                        _boxes((0, 0), (100, 0))) is None
    assert pick_by_rank(RankPhrase(1, "left", ""), np.array([0.9, 0.2]), np.zeros(2),
                        _boxes((0, 0), (100, 0))) is None


def test_the_pick_leads_any_reading_it_disagrees_with_by_less_than_the_asking_margin(
        ) -> None:
    scores = np.array([0.9, 0.5, 0.85, 0.1])
    assert np.array_equal(lead_with(scores, 0, 0), scores.astype(np.float32))  # agreed
    led = lead_with(scores, 2, 2)  # the network's best is another
    assert int(led.argmax()) == 2 and RANK_LEAD < 0.05
    assert led[2] - led[0] == pytest.approx(RANK_LEAD)
    led = lead_with(scores, 0, 3)  # the one standing at the rank is another
    assert int(led.argmax()) == 0 and led[0] - led[3] == pytest.approx(RANK_LEAD)
    assert led[1] == pytest.approx(0.5)  # the rest as the network read them


def test_a_reply_ranks_the_candidates_asked_about_not_all_that_one_fits() -> None:
    # three cans in a row the instruction fitted (the robot asked about them), a mug
    # left of them and a ball among them that it did not fit
    boxes = _boxes((100, 50), (200, 52), (300, 48), (10, 50), (150, 200))
    earlier = np.array([0.80, 0.79, 0.78, 0.30, 0.35], np.float32)
    rest = np.full(5, 0.5, np.float32)  # "no, the one" fits everything alike
    reply = np.full(5, 0.4, np.float32)
    phrase = rank_phrase("no, the second one from the left")
    assert phrase is not None and phrase.rest == "no the one"
    # over everything "the one" fits, the second from the left is the first can
    assert pick_by_rank(phrase, rest, reply, boxes) == (0, 0)
    replied = reply_scores(phrase, earlier, rest, reply, boxes)
    assert replied is not None
    total = earlier + replied
    assert int(total.argmax()) == 1  # the middle can
    # the answer settles the question: no other candidate within the asking margin
    assert total[1] - np.delete(total, 1).max() == pytest.approx(REPLY_LEAD)
    assert REPLY_LEAD > 0.05
    # a hesitation names nothing more, even where hesitations are kept in the text
    hesitant = rank_phrase("um, no, the second one from the left")
    assert hesitant is not None and "um" in hesitant.rest
    # (were "um" read as naming more, the group would be what it fits: the mug and ball)
    um_fits = np.array([0.1, 0.1, 0.1, 0.9, 0.9], np.float32)
    total = earlier + reply_scores(hesitant, earlier, um_fits, reply, boxes)
    assert int(total.argmax()) == 1
    # a reply that names a thing of its own counts among all such things
    can = rank_phrase("the second can from the left")
    assert can is not None and reply_scores(can, earlier, rest, reply, boxes) is None
    # "one" with more named: the group is what both fit ("in the left box": the first two)
    named = rank_phrase("the one on the right in the left box")
    assert named is not None and named.rest == "the one in the left box"
    in_left = np.array([0.5, 0.5, 0.3, 0.5, 0.5], np.float32)
    total = earlier + reply_scores(named, earlier, in_left, reply, boxes)
    assert int(total.argmax()) == 1
    # asked about one only, or fewer than the rank: the reply as the network reads it,
    # not ranked over the whole picture
    lone = np.array([0.8, 0.2, 0.2, 0.2, 0.2], np.float32)
    assert np.array_equal(reply_scores(phrase, lone, rest, reply, boxes), reply)


SCENE = {
    "format": 1, "name": "ranks", "seed": 3,
    "objects": [
        {"id": f"can_{i}", "shape": "cylinder", "size": [0.03, 0.1], "color": "red",
         "box": "bl", "at": [u, 0.0]} for i, u in enumerate((-0.3, 0.0, 0.3))
    ] + [
        {"id": "cup_low", "shape": "cylinder", "size": [0.035, 0.08], "color": "blue",
         "box": "tr", "at": [0.0, -0.3]},
        {"id": "cup_high", "shape": "cylinder", "size": [0.035, 0.08], "color": "blue",
         "box": "tr", "at": [0.0, 0.3]},
        {"id": "ball", "shape": "sphere", "size": [0.035], "color": "yellow", "box": "tl",
         "at": [0.0, 0.0]},
    ],
    "instructions": [
        {"text": "pick up the second red can from the left and put it in the top left box",
         "target": "can_1", "destination": "tl"},
        {"text": "move the rightmost red can to the bottom right box", "target": "can_2",
         "destination": "br"},
        {"text": "take the blue cup in the top right box, the upper one of the two, and "
                 "put it in the lower left box", "target": "cup_high", "destination": "bl"},
        {"text": "grab the blue cup nearest the front and put it in the top left box",
         "target": "cup_low", "destination": "tl"},
        # ambiguous on purpose: the reply's "one" is one of the red cans asked about,
        # not the rightmost thing in the picture (a blue cup)
        {"text": "put the red can in the top left box", "target": "can_2",
         "destination": "tl", "answers": ["the one on the right"]},
    ],
}


def test_the_shipped_listener_picks_by_rank_in_a_rendered_scene(tmp_path: Path) -> None:
    """Through the real `saypick eval`: the shipped detector and listener, the default
    configuration."""
    scenario, out = tmp_path / "ranks.yaml", tmp_path / "eval.json"
    scenario.write_text(yaml.safe_dump(SCENE))
    done = subprocess.run([str(SAYPICK), "eval", str(scenario), "--json", str(out),
                           "--quiet"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    records = json.loads(out.read_text())["records"]
    assert [r["correct"] for r in records[:4]] == [True] * 4
    asked = records[4]
    assert asked["judged_ambiguous"] and asked["correct_after_clarification"]
