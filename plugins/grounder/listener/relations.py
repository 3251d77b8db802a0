"""Relations to a neighbour read outside the network: "the can next to the mug".

"The gray tissue box next to the pink sponge" names a group (the gray tissue boxes), a
neighbour (the pink sponge) and how the one meant stands to it. The network reads all
of it inside one fused vector and, with several of the group in the picture, often
takes the one beside the wrong neighbour (docs/grounder.md, "Relations, read outside
the network"). So, as ranks are (ranks.py):

1. `relation_phrase` splits the sentence into the sentence without the relation ("grab
   the gray tissue box and move it to the upper left box") and the neighbour's own
   words ("the pink sponge");
2. the network scores both; the candidates within `window` of the first's best are the
   group, and the second's scores say which candidate is the neighbour;
3. `relation_fits` says how well each member of the group stands in the relation to a
   candidate the neighbour's words fit (that candidate's fit less a cost for how far
   the pair is from the relation: the gap between the boxes for "next to", the wrong
   side for "left of", the wrong height for "on top of");
4. each member's score for the whole sentence loses what its fit falls short of the
   best member's (times RELATION_WEIGHT, inference.py): the network's reading still
   counts, so a member it is sure of can win over a slightly better-placed one, and
   where the two readings end close the robot asks.

Sides are the camera picture's, as for ranks; "on top of" and "under" compare the
heights of the two boxes' tops in the depth map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchestrator.scenario import PALETTE
from orchestrator.types import BBox
from plugins.grounder.listener.colours import colour_alias
from plugins.grounder.listener.ranks import DUPLICATE_IOU, RANK_WINDOW, group_of
from plugins.grounder.listener.text import tokenize

# the words of each relation, longest first where one holds another
PHRASES: tuple[tuple[tuple[str, ...], str], ...] = (
    (("right", "next", "to"), "next_to"),
    (("next", "to"), "next_to"),
    (("close", "to"), "next_to"),
    (("closest", "to"), "next_to"),
    (("nearest", "to"), "next_to"),
    (("adjacent", "to"), "next_to"),
    (("beside",), "next_to"),
    (("besides",), "next_to"),
    (("alongside",), "next_to"),
    (("near",), "next_to"),
    (("by",), "next_to"),
    (("touching",), "next_to"),
    (("to", "the", "left", "of"), "left_of"),
    (("on", "the", "left", "of"), "left_of"),
    (("just", "left", "of"), "left_of"),
    (("left", "of"), "left_of"),
    (("to", "the", "right", "of"), "right_of"),
    (("on", "the", "right", "of"), "right_of"),
    (("just", "right", "of"), "right_of"),
    (("right", "of"), "right_of"),
    (("sitting", "on", "top", "of"), "on_top_of"),
    (("on", "top", "of"), "on_top_of"),
    (("lying", "on"), "on_top_of"),
    (("stacked", "on"), "on_top_of"),
    (("resting", "on"), "on_top_of"),
    (("atop",), "on_top_of"),
    (("underneath",), "under"),
    (("under",), "under"),
    (("beneath",), "under"),
    (("below",), "under"),
)
# words that end the neighbour's phrase: "next to the mug in the left box", "... and
# put it", "... has to go", "... lying in the tray"
ANCHOR_ENDS = frozenset({
    "and", "then", "please", "into", "to", "onto", "in", "inside", "from", "at", "on",
    "so", "over", "which", "that", "it", "put", "move", "place", "drop", "take", "bring",
    "toss", "throw", "get", "grab", "pick", "carry", "transfer", "set", "stick", "pop",
    "has", "have", "goes", "go", "needs", "need", "is", "are", "s", "gets", "should",
    "must", "will", "could", "would", "lying", "sitting", "standing", "knocked",
    "if", "thanks", "thank", "ok", "okay", "transferred", "dropped", "moved", "placed",
    "relocated", "deposited", "tossed", "now", "for", "with"})
# verbs among those that are also nouns ("the glue stick", "the chess set"): they end the
# neighbour's phrase only before what a verb takes ("stick it in", "set inside the tray");
# "the glue stick to the left box" reads as the noun
NOUN_VERBS = frozenset({"stick", "set"})
VERB_OBJECTS = frozenset({"it", "them", "this", "that", "these", "those", "the", "a", "an",
                          "in", "into", "inside", "on", "onto", "at", "up", "down", "over",
                          "off", "out", "back", "away", "there", "here"})
# "near the top of the box", "by the left edge": a place in a box, not a neighbour
PLACES = frozenset({"top", "bottom", "front", "back", "rear", "edge", "side", "left",
                    "right", "middle", "center", "centre", "corner", "upper", "lower",
                    "far", "near", "end", "wall", "half"})
# right before the relation these make it where the object goes ("put it next to")
NOT_AFTER = frozenset({"it", "them", "put", "place", "drop", "move", "set"})
# before the noun phrase the relation follows, these make it the destination's ("into
# the box next to the red one"), not the target's
INTO = frozenset({"into", "to", "onto"})
# these do only after a verb of placing ("put the can in the box next to the red one"):
# elsewhere "in the left box" says where the target is ("the one in the left box, by the
# sponge", "grab the can in the box next to the mug")
IN = frozenset({"in", "inside"})
PLACING = frozenset({
    "put", "place", "drop", "stick", "toss", "throw", "move", "set", "leave", "bring",
    "transfer", "dump", "deposit", "shift", "carry", "relocate", "insert", "stuff", "pop",
    "slide", "lay", "stash", "store", "return", "go", "goes", "belongs", "chuck", "plop",
    "send", "park", "shove", "lob", "stack", "pack", "stow", "transferred", "dropped",
    "moved", "placed", "relocated", "deposited", "tossed"})
# the boxes the objects lie in are never a neighbour ("the one at the right of the
# tray"); "box" and "container" also name objects, so they are not among these
BIN_WORDS = frozenset({"bin", "bins", "tray", "trays", "crate", "crates", "basket",
                       "baskets"})
ARTICLES = frozenset({"the", "a", "an", "that", "this"})
# "the bottle with an orange label": the band or part of a two-coloured neighbour
BANDS = frozenset({"band", "bands", "stripe", "stripes", "label", "labels", "part", "parts",
                   "strip", "lid", "cap", "ring", "rings", "spot", "spots", "dot", "dots",
                   "trim", "writing", "pattern"})
GAP_SCALE = 100.0  # pixels: a gap this wide between two boxes costs one unit
NEARER = 0.2  # per unit of the distance between the middles, for "next to"
COST = 0.1  # score per unit of cost: a wrong side (one unit) weighs a training margin,
# before RELATION_WEIGHT (inference.py) doubles every shortfall


@dataclass(frozen=True)
class RelationPhrase:
    relation: str  # next_to | left_of | right_of | on_top_of | under
    rest: str  # the sentence without the relation and its neighbour
    anchor: str  # the neighbour's words, "the pink sponge"


def relation_phrase(sentence: str) -> RelationPhrase | None:
    """The first relation to a neighbour the sentence names for its target, or None."""
    tokens = tokenize(sentence)
    for i in range(1, len(tokens)):
        if tokens[i - 1] in NOT_AFTER or _destination_before(tokens, i):
            continue
        for words, relation in PHRASES:
            if tuple(tokens[i:i + len(words)]) != words:
                continue
            start = i + len(words)
            if words == ("near",) and tokens[i - 1] in ARTICLES:
                break  # "the near bin on the right": which bin, not by what
            end = start
            while end < len(tokens) and (tokens[end] not in ANCHOR_ENDS
                                         or _colour_pair_at(tokens, end)
                                         or _band_at(tokens, end)
                                         or _noun_at(tokens, start, end)):
                end += 1
            end = _past_its_colour(tokens, end)
            anchor = tokens[start:end]
            named = [w for w in anchor if w not in ARTICLES]
            rest = tokens[:i] + tokens[end:]
            if (named and named[0] not in PLACES and named[0] not in BIN_WORDS
                    and any(w not in ARTICLES for w in rest)):
                return RelationPhrase(relation, " ".join(rest), " ".join(anchor))
            break
    return None


def _colour_pair_at(tokens: list[str], i: int) -> bool:
    """tokens[i] is the "and" of a colour pair: "the pink and purple box"."""
    return tokens[i] == "and" and any(_is_colour(w) for w in tokens[i + 1:i + 3])


def _noun_at(tokens: list[str], start: int, i: int) -> bool:
    """tokens[i], a verb that is also a noun, is the neighbour's noun: after a word of
    the neighbour's and not before what a verb takes ("the purple glue stick and ...",
    "... next to the glue stick")."""
    return (tokens[i] in NOUN_VERBS and i > start and tokens[i - 1] not in ARTICLES
            and (i + 1 == len(tokens) or tokens[i + 1] not in VERB_OBJECTS))


def _band_at(tokens: list[str], i: int) -> bool:
    """tokens[i] is the "with" of a band the neighbour has: "with a (pink) stripe"."""
    return (tokens[i] == "with" and tokens[i + 1:i + 2] in (["a"], ["an"])
            and any(w in BANDS for w in tokens[i + 2:i + 5]))


def _past_its_colour(tokens: list[str], i: int) -> int:
    """Past "that is yellow" / "that's pink and white" at tokens[i], which describes the
    neighbour ("the can that is yellow"); else i."""
    if tokens[i:i + 1] not in (["that"], ["which"]) or tokens[i + 1:i + 2] not in (["is"], ["s"]):
        return i
    j = i + 2
    while j < len(tokens) and (_is_colour(tokens[j]) or _colour_pair_at(tokens, j)):
        j += 1
    return j if j > i + 2 else i


def _is_colour(word: str) -> bool:
    return word in PALETTE or colour_alias(word) is not None


def _destination_before(tokens: list[str], i: int) -> bool:
    """The noun phrase ending at tokens[i - 1] follows "into", "to", or "in" after a verb
    of placing: a destination."""
    j = i - 1
    while j > 0 and tokens[j] not in ARTICLES:
        j -= 1
    if j == 0:
        return False
    before = tokens[j - 1]
    return before in INTO or (before in IN and any(w in PLACING for w in tokens[:j - 1]))


def box_tops(heights: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Each box's top: the 90th percentile of the height map over its middle half."""
    tops = np.zeros(len(boxes), np.float32)
    rows, cols = heights.shape[:2]
    for k, (x, y, w, h) in enumerate(boxes):
        x0, x1 = int(max(0, x + w / 4)), int(min(cols, np.ceil(x + 3 * w / 4)))
        y0, y1 = int(max(0, y + h / 4)), int(min(rows, np.ceil(y + 3 * h / 4)))
        if x1 > x0 and y1 > y0:
            tops[k] = float(np.percentile(heights[y0:y1, x0:x1], 90))
    return tops


def relation_cost(relation: str, boxes: np.ndarray, tops: np.ndarray) -> np.ndarray:
    """(N, N): how far candidate i standing in `relation` to candidate j is from true,
    in units (0 is plainly true)."""
    x0, y0 = boxes[:, 0], boxes[:, 1]
    x1, y1 = x0 + boxes[:, 2], y0 + boxes[:, 3]
    gap_x = np.maximum(0.0, np.maximum(x0[:, None] - x1[None], x0[None] - x1[:, None]))
    gap_y = np.maximum(0.0, np.maximum(y0[:, None] - y1[None], y0[None] - y1[:, None]))
    gap = np.hypot(gap_x, gap_y) / GAP_SCALE
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    if relation == "next_to":  # of two touching it, the one whose middle is nearer
        return gap + NEARER * np.hypot(cx[:, None] - cx[None], cy[:, None] - cy[None]) / GAP_SCALE
    if relation in ("left_of", "right_of"):
        ahead = cx[None] - cx[:, None] if relation == "left_of" else cx[:, None] - cx[None]
        across = np.abs(cy[:, None] - cy[None]) / GAP_SCALE
        return gap + 0.5 * across + (ahead <= 0)
    inter_w = np.maximum(0.0, np.minimum(x1[:, None], x1[None]) - np.maximum(x0[:, None], x0[None]))
    inter_h = np.maximum(0.0, np.minimum(y1[:, None], y1[None]) - np.maximum(y0[:, None], y0[None]))
    inter = inter_w * inter_h
    area = boxes[:, 2] * boxes[:, 3]
    if relation == "on_top_of":  # i lies on j: mostly over it, and higher
        return (1.0 - inter / np.maximum(area[:, None], 1.0)) + (tops[:, None] <= tops[None])
    if relation == "under":  # j lies on i
        return (1.0 - inter / np.maximum(area[None], 1.0)) + (tops[None] <= tops[:, None])
    raise ValueError(f"unknown relation {relation!r}")


def relation_fits(phrase: RelationPhrase, rest_scores: np.ndarray,
                  anchor_scores: np.ndarray, boxes: np.ndarray, tops: np.ndarray,
                  window: float = RANK_WINDOW) -> tuple[list[int], np.ndarray] | None:
    """The group (the candidates within `window` of the best for the sentence without
    the relation, a second box on one object left out) and how well each member stands
    in the relation to a candidate the neighbour's words fit: its best over the other
    candidates of (neighbour's fit - COST x cost). None when the group has one member:
    the rest of the sentence already singles it out."""
    group = group_of(rest_scores, boxes, window)
    if len(group) < 2:
        return None
    cost = relation_cost(phrase.relation, boxes, tops)
    fit = np.asarray(anchor_scores, np.float32)[None] - COST * cost[group]  # (G, N)
    candidates = [BBox(*map(float, box)) for box in boxes]
    for row, member in enumerate(group):  # a neighbour is another object
        same = [j for j in range(len(boxes))
                if j == member or candidates[j].iou(candidates[member]) >= DUPLICATE_IOU]
        fit[row, same] = -np.inf
    return group, fit.max(1)
