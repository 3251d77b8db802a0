"""Relations to a neighbour read outside the network (plugins/grounder/listener/relations.py)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from plugins.grounder.listener.inference import RELATION_WEIGHT
from plugins.grounder.listener.relations import (
    RelationPhrase,
    relation_cost,
    relation_fits,
    relation_phrase,
)

ROOT = Path(__file__).resolve().parents[1]
SAYPICK = ROOT / ".venv" / "bin" / "saypick"


@pytest.mark.parametrize(("sentence", "relation", "rest", "anchor"), [
    ("grab the gray tissue box next to the pink sponge and move it to the upper left box",
     "next_to", "grab the gray tissue box and move it to the upper left box", "the pink sponge"),
    ("pick up the blue ball beside the pink long box in the lower right box", "next_to",
     "pick up the blue ball in the lower right box", "the pink long box"),
    ("the red item by the pink and purple box has to go into the right box", "next_to",
     "the red item has to go into the right box", "the pink and purple box"),
    ("pick up the wood block just right of the can that is yellow and stash it in the bin",
     "right_of", "pick up the wood block and stash it in the bin", "the can that is yellow"),
    ("send the aluminium can stacked on the can into the bottom-left basket", "on_top_of",
     "send the aluminium can into the bottom left basket", "the can"),
    ("take the book under the red box to the bottom right bin", "under",
     "take the book to the bottom right bin", "the red box"),
    ("the cup to the left of the mug goes top right", "left_of", "the cup goes top right",
     "the mug"),
    # "in the X box" says where the target is unless a verb of placing comes before it
    ("the one in the bottom right box, by the pink sponge", "next_to",
     "the one in the bottom right box", "the pink sponge"),
    # a two-coloured neighbour's band is the neighbour's
    ("it's the one by the purple bottle with an orange label", "next_to", "it s the one",
     "the purple bottle with an orange label"),
    ("pick up the toy that's in the lower right container next to the cardboard box and "
     "drop it into the left basket", "next_to",
     "pick up the toy that s in the lower right container and drop it into the left basket",
     "the cardboard box"),
    # "stick" and "set" are the neighbour's nouns unless what a verb takes follows
    ("transfer the domino near the pink glue stick to the far box", "next_to",
     "transfer the domino to the far box", "the pink glue stick"),
    ("the mug near the yellowish stick needs to go in the left box", "next_to",
     "the mug needs to go in the left box", "the yellowish stick"),
    ("into the left box with the can next to the glue stick", "next_to",
     "into the left box with the can", "the glue stick"),
    ("grab the can next to the mug stick it in the left box", "next_to",
     "grab the can stick it in the left box", "the mug"),
    ("the box close to the pink box set inside the top-left tray", "next_to",
     "the box set inside the top left tray", "the pink box"),
])
def test_a_relation_is_read_with_its_neighbour_and_the_sentence_left_without_them(
        sentence: str, relation: str, rest: str, anchor: str) -> None:
    assert relation_phrase(sentence) == RelationPhrase(relation, rest, anchor)


@pytest.mark.parametrize("sentence", [
    "move the red can to the top left box",
    "put it next to the mug",  # where it goes, not which one
    "put the can in the box next to the red one",  # a box's neighbour
    "grab the duck near the top of the left box",  # a place in a box
    "pick the bottle by the left edge of the bin",
    "move the red can from the left box and set it in the box next to the mug",
    "the one at the back of the near tray on the left",  # which tray, not by what
    "the one at the right of the tray at the front",  # a side of a box the objects lie in
])
def test_destinations_and_places_are_not_relations(sentence: str) -> None:
    assert relation_phrase(sentence) is None


# five candidates, [x, y, w, h] px: two red cans far apart, a duck touching the first, a
# ball touching the second, and a box lying on the second can's neighbour
BOXES = np.array([[10, 100, 40, 40], [300, 100, 40, 40], [52, 100, 40, 40],
                  [342, 100, 40, 40], [200, 300, 60, 60]], np.float32)
TOPS = np.array([0.10, 0.10, 0.05, 0.07, 0.02], np.float32)


def test_the_group_member_beside_what_the_neighbours_words_fit_fits_best() -> None:
    rest = np.array([0.30, 0.29, 0.05, 0.04, 0.10], np.float32)  # "the red can"
    duck = np.array([0.05, 0.05, 0.35, 0.10, 0.05], np.float32)  # "the duck"
    ball = np.array([0.05, 0.05, 0.10, 0.35, 0.05], np.float32)  # "the ball"
    group, fit = relation_fits(RelationPhrase("next_to", "the red can", "the duck"),
                               rest, duck, BOXES, TOPS)
    assert group == [0, 1] and fit[0] > fit[1]
    group, fit = relation_fits(RelationPhrase("next_to", "the red can", "the ball"),
                               rest, ball, BOXES, TOPS)
    assert fit[1] > fit[0]
    # "left of the ball": the second can is, the first is far off on the ball's left side
    group, fit = relation_fits(RelationPhrase("left_of", "the red can", "the ball"),
                               rest, ball, BOXES, TOPS)
    assert fit[1] > fit[0]
    # one member only: the rest of the sentence already singles it out
    alone = np.array([0.30, 0.05, 0.05, 0.04, 0.10], np.float32)
    assert relation_fits(RelationPhrase("next_to", "the red can", "the duck"),
                         alone, duck, BOXES, TOPS) is None
    # the shortfall weighs beside the network's score, so a clear relation settles it
    assert RELATION_WEIGHT * (fit.max() - fit.min()) > 0.05


def test_on_top_of_and_under_compare_the_tops_of_overlapping_boxes() -> None:
    boxes = np.array([[100, 100, 80, 80], [110, 110, 40, 40], [300, 300, 40, 40]], np.float32)
    tops = np.array([0.03, 0.07, 0.07], np.float32)  # the small box lies on the big one
    on = relation_cost("on_top_of", boxes, tops)
    assert on[1, 0] < 0.5 and on[2, 0] >= 1.0 and on[0, 1] >= 1.0
    under = relation_cost("under", boxes, tops)
    assert under[0, 1] < 0.5 and under[1, 0] >= 1.0


SCENE = {
    "format": 1, "name": "relations", "seed": 5,
    "objects": [
        {"id": "can_duck", "shape": "cylinder", "size": [0.03, 0.1], "color": "red",
         "box": "bl", "at": [-0.3, 0.25]},
        {"id": "duck", "shape": "mesh:duck", "color": "yellow", "box": "bl",
         "at": [-0.05, 0.25]},
        {"id": "can_ball", "shape": "cylinder", "size": [0.03, 0.1], "color": "red",
         "box": "bl", "at": [0.3, -0.25]},
        {"id": "ball", "shape": "sphere", "size": [0.035], "color": "blue", "box": "bl",
         "at": [0.05, -0.25]},
    ],
    "instructions": [
        {"text": "pick up the red can next to the duck and put it in the top left box",
         "target": "can_duck", "destination": "tl"},
        {"text": "move the red can beside the blue ball to the top right box",
         "target": "can_ball", "destination": "tr"},
    ],
}


def test_the_shipped_listener_reads_a_neighbour_in_a_rendered_scene(tmp_path: Path) -> None:
    """Through the real `saypick eval`: the shipped detector and listener, the default
    configuration; two red cans told apart only by what stands beside each. (The network
    alone reads a scene this plain right too: this checks that the relation, read
    through the plugin's whole path, keeps both right; the clutter where reading it
    outside the network pays is measured in docs/grounder.md.)"""
    scenario, out = tmp_path / "relations.yaml", tmp_path / "eval.json"
    scenario.write_text(yaml.safe_dump(SCENE))
    done = subprocess.run([str(SAYPICK), "eval", str(scenario), "--json", str(out),
                           "--quiet"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    records = json.loads(out.read_text())["records"]
    assert [r["correct"] for r in records] == [True, True]
