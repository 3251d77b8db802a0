"""Which box a sentence says its target lies in (plugins/grounder/listener/places.py)."""

from __future__ import annotations

import pytest

from plugins.grounder.listener.places import box_mentions, source_box


@pytest.mark.parametrize(("phrase", "code"), [
    ("the top left box", "tl"),
    ("the upper-right tray", "tr"),
    ("the back left crate", "tl"),
    ("the lower right", "br"),
    ("the bin at the back on the left", "tl"),
    ("the left container at the front", "bl"),
    ("the upper box on the right", "tr"),
    ("the near bin on the right", "br"),
    ("the crate in the far right corner", "tr"),
    ("the northeast basket", "tr"),
    ("the southwest tray", "bl"),
])
def test_the_ways_of_naming_a_box_name_it(phrase: str, code: str) -> None:
    assert [c for _, c in box_mentions(f"take the can from {phrase}")] == [code]


@pytest.mark.parametrize("sentence", [
    "the one in the top right corner",  # a corner of the box it lies in
    "the one in the bottom left corner of the box",
    "the can on the far left",  # a side, for a rank
    "the second package from the bottom right next to the pink box",  # "right next to"
    "the upper left part of the bin",
    "the one at the back",
])
def test_places_inside_a_box_and_sides_name_no_box(sentence: str) -> None:
    assert box_mentions(sentence) == []


def test_a_place_in_a_box_is_not_the_box_it_is_in() -> None:
    assert [c for _, c in box_mentions("the one in the bottom right corner of the "
                                       "top-right box")] == ["tr"]


@pytest.mark.parametrize(("sentence", "destination", "source"), [
    ("the second toy from the top sitting in the upper right tray needs to go into the "
     "front-left", "bl", "tr"),
    ("grab the yellow tube from the top right box and put it in the lower right box",
     "br", "tr"),
    ("put the red can in the top left box", "tl", None),  # the destination only
    ("move the cup from the left bin at the top to the box to its right", "tr", "tl"),
    ("the one in the bottom right box, by the pink sponge", "tr", "br"),  # a reply
    ("put the mug in the box", "tl", None),  # no box named
    ("take the can in the top left box or the top right box", "bl", None),  # two others
    ("put the can into the top right top right box", "tr", None),  # said twice, as spoken
])
def test_the_source_is_the_one_box_named_that_is_not_the_destination(
        sentence: str, destination: str, source: str | None) -> None:
    assert source_box(sentence, destination) == source
