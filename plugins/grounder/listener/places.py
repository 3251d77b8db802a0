"""Which of the four boxes a sentence says its target lies in, read outside the network.

"The second toy from the top sitting in the upper right tray" counts the toys of the
upper right tray, not every toy in the picture: a rank (ranks.py) or a relation
(relations.py) picks within the group the rest of the sentence names, and a box named as
where the target lies is part of that group. The network's scores for the rest of the
sentence lean towards that box but, within the group's window, let in look-alikes of
the other boxes, and each of those shifts the order the rank counts in.

`box_mentions` finds the boxes a sentence names ("the top left box", "the upper-right
tray", "the bin at the back on the left", "the left container at the front", "the crate
in the far right corner", "the northeast basket", "the top left" at the end), leaving
out places inside a box ("the bottom right corner of the box", "the upper part of the
top-right bin": the words before "of" are the place). `source_box` tells where the
target lies from them: a sentence that also names where the object goes names that box
too, and the destination head says which box that is, so a named box other than the
destination is the source. Sides are the camera picture's, as the boxes' codes are.
"""

from __future__ import annotations

from plugins.grounder.listener.text import tokenize

ROWS = {"top": "t", "upper": "t", "back": "t", "far": "t", "rear": "t",
        "bottom": "b", "lower": "b", "front": "b", "near": "b"}
COLUMNS = {"left": "l", "right": "r"}
COMPASS = {"northwest": "tl", "northeast": "tr", "southwest": "bl", "southeast": "br"}
CONTAINERS = frozenset({"box", "boxes", "bin", "bins", "tray", "trays", "crate", "crates",
                        "basket", "baskets", "container", "containers", "tote", "tub",
                        "compartment", "section", "quadrant"})
# after a row and side, these make them a place inside a box ("the bottom right corner
# of the tray", "the upper left part of the bin")
INSIDE = frozenset({"corner", "part", "half", "side", "edge", "end", "area", "region",
                    "bit", "section", "spot", "wall"})


def box_mentions(sentence: str) -> list[tuple[int, str]]:
    """The boxes the sentence names, as (token index, code: tl tr bl br), in order."""
    tokens = tokenize(sentence)
    found: list[tuple[int, str]] = []
    n = len(tokens)
    i = 0
    while i < n:
        word = tokens[i]
        code, end = None, i + 1
        if word in COMPASS:
            code = COMPASS[word]
        elif word in ROWS and i + 1 < n and tokens[i + 1] in COLUMNS:
            # "top left (box)", but not "the bottom right corner of ..."
            after = tokens[i + 2:i + 4]
            inside = bool(after) and after[0] in INSIDE and after[1:2] == ["of"]
            inside = inside or after[:1] == ["of"] or after[:1] == ["next"]  # right next to
            # "the one in the top right corner" is a corner of its box; "the crate in the
            # top right corner" is a box
            if after[:1] == ["corner"]:
                inside = not (i >= 3 and tokens[i - 3] in CONTAINERS
                              and tokens[i - 2:i] == ["in", "the"])
            # "far" and "near" only before a box or corner: "on the far left" is a side
            loose = word in ("far", "near") and not (after and (after[0] in CONTAINERS
                                                               or after[0] == "corner"))
            if not inside and not loose:
                code, end = _code(word, tokens[i + 1]), i + 2
        elif word in ROWS and i + 2 < n and tokens[i + 1] in CONTAINERS:
            # "the upper box on the right"
            if tokens[i + 2:i + 4] in (["on", "the"], ["at", "the"]) and i + 4 < n \
                    and tokens[i + 4] in COLUMNS:
                code, end = _code(word, tokens[i + 4]), i + 5
        elif word in COLUMNS and i + 1 < n and tokens[i + 1] in CONTAINERS:
            # "the left bin at the top"
            if tokens[i + 2:i + 4] in (["at", "the"], ["on", "the"]) and i + 4 < n \
                    and tokens[i + 4] in ROWS:
                code, end = _code(tokens[i + 4], word), i + 5
        elif word in CONTAINERS and tokens[i + 1:i + 3] == ["at", "the"] and i + 3 < n \
                and tokens[i + 3] in ROWS and tokens[i + 4:i + 6] == ["on", "the"] \
                and i + 6 < n and tokens[i + 6] in COLUMNS:
            # "the bin at the back on the left"
            code, end = _code(tokens[i + 3], tokens[i + 6]), i + 7
        if code is not None:
            found.append((i, code))
        i = end
    return found


def _code(row: str, column: str) -> str:
    return f"{ROWS[row]}{COLUMNS[column]}"


def source_box(sentence: str, destination: str | None) -> str | None:
    """The box the sentence says its target lies in, or None: the one box it names that
    is not `destination` (the box the object goes to, as the destination head reads
    this sentence; None for a sentence that names none). None when it names two
    other boxes, or none."""
    # the destination said twice ("into the top-right, top-right bin") is still only
    # where the object goes
    others = {code for _, code in box_mentions(sentence)} - {destination}
    return next(iter(others)) if len(others) == 1 else None
