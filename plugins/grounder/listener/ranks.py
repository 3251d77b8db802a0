"""Ordinals read as a rank along a side, outside the network.

"The second can from the left", "the leftmost cup", "the upper one of the two": each
names a group (the cans, the cups, the two things said before) and a place in the order
of that group along one side of the picture. The listener's network reads the group
well and the rank poorly: it has to count objects on one side of each candidate inside
one fused vector, and ordinals are its weakest kind of instruction (docs/grounder.md,
"Ranks, read outside the network"). So the rank is read here instead:

1. `rank_phrase` finds the rank words in a sentence and returns the sentence without
   them ("the can" for "the second can from the left");
2. the network scores that shorter sentence; the candidates within `window` of its best
   score are the group (a second box on one object is left out);
3. `pick_by_rank` sorts the group along the side and takes the one at the rank, or
   a neighbour in the order where the network's reading of the whole sentence prefers
   it by more than the cost of the place it is off;
4. `lead_with` puts the pick first; only just where the network's own best, or the one
   standing at the rank, is another candidate, so the robot asks about the two.

A reply to "which one?" that says "one" ("no, the second one from the top", "the lower
one") ranks the candidates the robot asked about, not everything in the picture that
"the one" fits: `reply_scores` takes its group from the earlier sentences' scores.

Sides are the camera picture's: left and right across it, top (the back of the boxes,
away from the robot) and bottom (the front) up and down it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchestrator.types import BBox
from plugins.grounder.listener.neighbours import one_edit_apart
from plugins.grounder.listener.text import HESITATIONS, tokenize

RANK_WINDOW = 0.1  # the group: within this of the best score (the training margin)
PLACE_COST = 0.05  # per place from the rank: one place off weighs as the asking margin
DUPLICATE_IOU = 0.5  # a box overlapping a better-scored one this much is the same object
# a reply's group: within this of the earlier sentences' best, the default asking margin,
# so the candidates the robot showed when it asked
REPLY_WINDOW = 0.05
# how far a reply's pick leads the others when its rank is clear: the training margin,
# twice the default asking margin, so the answer settles the question
REPLY_LEAD = 0.1

RANKS = {"first": 1, "second": 2, "third": 3, "fourth": 4, "fifth": 5, "last": -1}
SIDES = {"left": "left", "right": "right", "top": "top", "bottom": "bottom",
         "back": "top", "front": "bottom", "upper": "top", "lower": "bottom"}
# "the far one", "the near one": sides too, but "far left" and "near the mug" are not
ONE_SIDES = {**SIDES, "far": "top", "near": "bottom"}
# "leftmost", and "left most" / "left-most" as the tokenizer splits them
EXTREMES = {"leftmost": "left", "rightmost": "right", "topmost": "top",
            "uppermost": "top", "bottommost": "bottom", "lowermost": "bottom",
            "frontmost": "bottom", "backmost": "top"}
MIDDLE = frozenset({"middle", "centre", "center"})
NEAREST = frozenset({"furthest", "farthest", "nearest", "closest"})
FROM_SIDE_WORDS = frozenset({"side", "end", "edge", "hand", "wall"})
COUNTING = frozenset({"counting", "starting", "going", "numbering"})
HEAD_WORDS = 8  # at most this many words between the ordinal and its "from the left"
# after "the left one" these mean a group was named ("of the two"), and go with it
GROUP_TAIL = ("of", "the", "two", "three", "them", "those", "these", "both")
# after "the left" these make it a box's name or a relation, not a side of the picture
NOT_A_SIDE_AFTER = frozenset({"of", "box", "boxes", "bin", "bins", "container",
                              "containers", "crate", "crates", "tray", "trays", "basket",
                              "baskets", "tote", "corner", "compartment", "section", "part",
                              "half", "area", "quadrant", "one"})
# words that end a noun phrase: "the upper one of the two in the box", "... and put it"
PHRASE_ENDS = frozenset({"and", "in", "into", "to", "onto", "inside", "from", "at", "on",
                         "then", "please", "over", "near", "by", "next", "so"})
# An ordinal's head holds none of these: in "first take the cup from the left" the
# "first" orders the actions, not the cups.
NOT_IN_HEAD = frozenset({"the", "a", "an", "this", "that", "it", "them", "and", "then"})
# sounds and fillers that may stand between a side and what follows it when said
FILLERS = HESITATIONS | {"like", "you", "know"}
# the words of a reply that point back at the candidates without naming anything more:
# "no, I mean the one", "it's the one" ("it's" is read as "it s"), and the fillers ("um,
# the one", where hesitations are not dropped)
POINTING_BACK = FILLERS | frozenset({
    "no", "i", "mean", "meant", "it", "s", "is", "its", "that", "this", "the", "one", "ones",
    "oh", "sorry", "yes", "ok", "okay", "actually", "please", "well"})
# what may stand between a side and the word that says what the side belongs to
PAST_A_SIDE = FILLERS | FROM_SIDE_WORDS | SIDES.keys()
# before "the one on the left" these make it a box's name, not an object's
INTO = frozenset({"in", "into", "to", "onto", "inside"})


@dataclass(frozen=True)
class RankPhrase:
    rank: int  # 1-based from `side`; -1 is the last, -2 the one before; 0 the middle
    side: str  # left, right, top or bottom of the picture
    rest: str  # the sentence without its rank words


def _is(word: str, meant: str) -> bool:
    """`word` is `meant`, or a misspelling of it one letter off ("frm", "bototm")."""
    return word == meant or (len(meant) >= 4 and one_edit_apart(word, meant))


def _side_at(tokens: list[str], i: int, fuzzy: bool = False) -> tuple[str, int] | None:
    """The side named at tokens[i:] ("the left", "left", "the left hand side") and the
    index just past it; None where the words go on to name a box ("from the top left
    box", "the left bin") or a relation ("on top of the mug", "at the back of").
    `fuzzy`: a side one letter off counts, where nothing else could stand there."""
    if i < len(tokens) and tokens[i] == "the":
        i += 1
    if i >= len(tokens):
        return None
    named = [s for s in SIDES if tokens[i] == s or (fuzzy and _is(tokens[i], s))]
    if not named:
        return None
    side = SIDES[named[0]]
    i += 1
    while i < len(tokens) and tokens[i] in FROM_SIDE_WORDS:
        i += 1
    # what follows, past more sides ("the top right box"; but "from the bottom right next
    # to the mug") and fillers ("at the top, like, of the bin")
    after = i
    while after < len(tokens) and tokens[after] in PAST_A_SIDE:
        after += 1
    if after < len(tokens) and tokens[after] in NOT_A_SIDE_AFTER:
        return None
    return side, i


def _rank_at(tokens: list[str], i: int) -> tuple[int, int] | None:
    """The rank named at tokens[i] ("second", "last", "second to last", "penultimate")
    and the index just past its words."""
    if tokens[i] == "penultimate":
        return -2, i + 1
    if tokens[i] == "second" and tokens[i + 1:i + 3] == ["to", "last"]:
        return -2, i + 3
    if tokens[i] == "second" and tokens[i + 1:i + 2] == ["last"]:
        return -2, i + 2
    return (RANKS[tokens[i]], i + 1) if tokens[i] in RANKS else None


def _ordinal_from(tokens: list[str]) -> RankPhrase | None:
    """"the second (big red can) from the left (side)", "the 3rd one counting from the
    right", "the first can on the left": the ordinal, its head, and the side after
    "from" (or "on")."""
    for i in range(len(tokens)):
        named = _rank_at(tokens, i)
        if named is None:
            continue
        rank, head = named
        for j in range(head, min(len(tokens), head + 1 + HEAD_WORDS)):
            if tokens[j] in NOT_IN_HEAD:
                break
            if not (_is(tokens[j], "from") or tokens[j] == "on"):
                continue
            found = _side_at(tokens, j + 1, fuzzy=tokens[j] != "on")
            if found is None:
                break
            side, end = found
            start = j - 1 if tokens[j - 1] in COUNTING else j
            rest = tokens[:i] + tokens[head:start] + tokens[end:]
            return RankPhrase(rank, side, " ".join(rest))
    return None


def _extreme(tokens: list[str]) -> RankPhrase | None:
    """"the leftmost cup", "the left-most cup", "the cup furthest to the right", "the
    can on the far left"."""
    for i, word in enumerate(tokens):
        if word in EXTREMES:
            end = i + 1
            while end < len(tokens) and tokens[end] == word:  # said twice
                end += 1
            return RankPhrase(1, EXTREMES[word], " ".join(tokens[:i] + tokens[end:]))
        if word == "most" and i > 0 and tokens[i - 1] in SIDES:
            rest = tokens[:i - 1] + tokens[i + 1:]
            return RankPhrase(1, SIDES[tokens[i - 1]], " ".join(rest))
        # "furthest (to the) right", "most to the left", "nearest the front", "closest
        # to the back wall"; and "on the far left", which starts two words earlier
        start = i - 2 if word == "far" and tokens[max(0, i - 2):i] == ["on", "the"] else i
        if word in NEAREST or (word == "most" and tokens[i + 1:i + 2] == ["to"]) or start < i:
            j = i + 1
            if j < len(tokens) and tokens[j] == "to":
                j += 1
            found = _side_at(tokens, j)
            if found is not None:
                side, end = found
                return RankPhrase(1, side, " ".join(tokens[:start] + tokens[end:]))
    return None


def _without_one(tokens: list[str], end: int) -> list[str]:
    """What stands for the group after "the upper one" (tokens[end:] follow it): nothing
    after the group's name ("the purple can, the upper one of the two"), the noun
    named after it ("the upper one of the two cans" -> "the cans"), or "the one"."""
    tail = end
    while tail < len(tokens) and tokens[tail] in GROUP_TAIL:
        tail += 1
    if tail == end or tokens[tail - 1] in ("of", "the"):
        return ["the", "one", *tokens[end:]]  # "the upper one", "the left one of the cans"
    if tail < len(tokens) and tokens[tail] not in PHRASE_ENDS:
        return ["the", *tokens[tail:]]
    return tokens[tail:]


def _the_side_one(tokens: list[str]) -> RankPhrase | None:
    """"the upper one (of the two)", "the one on the (far) left": the side's first;
    "the middle one (of the three)": the middle member across the picture (rank 0). Not
    where the phrase is where the object goes ("put it in the one on the left"), and not
    "the one in the middle", which is mostly the middle of its box."""
    for i in range(len(tokens) - 2):
        if tokens[i] != "the" or (i > 0 and tokens[i - 1] in INTO):
            continue
        if tokens[i + 2] == "one" and (tokens[i + 1] in ONE_SIDES or tokens[i + 1] in MIDDLE):
            rank, side = (0, "left") if tokens[i + 1] in MIDDLE else (1, ONE_SIDES[tokens[i + 1]])
            return RankPhrase(rank, side, " ".join(tokens[:i] + _without_one(tokens, i + 3)))
        if tokens[i + 1] == "one" and tokens[i + 2] in ("on", "at"):
            j = i + 3
            if j < len(tokens) and tokens[j] == "the":
                j += 1
            if j < len(tokens) and tokens[j] == "far":
                j += 1
            found = _side_at(tokens, j)
            if found is not None:
                side, end = found
                rest = tokens[:i + 2] + tokens[end:]  # "the one" stands for the group
                return RankPhrase(1, side, " ".join(rest))
    return None


def rank_phrase(sentence: str) -> RankPhrase | None:
    """The rank a sentence names among a group, or None when it names none. Box names
    ("the top left box") and relations ("left of the mug") are not ranks."""
    tokens = tokenize(sentence)
    for reader in (_ordinal_from, _extreme, _the_side_one):
        found = reader(tokens)
        if found is not None and found.rest:
            return found
    return None


def group_of(scores: np.ndarray, boxes: np.ndarray, window: float) -> list[int]:
    """The candidates scoring within `window` of the best, best first, leaving out a box
    overlapping a better one by DUPLICATE_IOU (a second box on one object)."""
    order = np.argsort(-scores)
    candidates = [BBox(*map(float, box)) for box in boxes]
    group: list[int] = []
    for i in order:
        if scores[i] < scores[order[0]] - window:
            break
        if all(candidates[i].iou(candidates[j]) < DUPLICATE_IOU for j in group):
            group.append(int(i))
    return group


def pick_by_rank(phrase: RankPhrase, rest_scores: np.ndarray, scores: np.ndarray,
                 boxes: np.ndarray, window: float = RANK_WINDOW,
                 place_cost: float = PLACE_COST) -> tuple[int, int] | None:
    """The candidate the phrase means, and the one standing at its rank, among the
    group: those scoring within `window` of the best for the sentence without its rank
    words (`rest_scores`). Each member's score for the whole sentence (`scores`) less
    `place_cost` per place it stands from the rank decides the first, so the network's
    reading mends a near miss in the order (a box half over an object, a member the
    window let in). Boxes are [x, y, w, h] pixels. None when the group is too small for
    the rank."""
    group = group_of(rest_scores, boxes, window)
    if len(group) < max(2, abs(phrase.rank)) or (phrase.rank == 0 and len(group) % 2 == 0):
        return None  # no such place, or no one middle
    centre_x = boxes[group, 0] + boxes[group, 2] / 2
    centre_y = boxes[group, 1] + boxes[group, 3] / 2
    key = {"left": centre_x, "right": -centre_x, "top": centre_y, "bottom": -centre_y}
    place = np.empty(len(group))
    place[np.argsort(key[phrase.side], kind="stable")] = np.arange(1, len(group) + 1)
    # 1-based from the side; the middle of an odd group; -1 the last, -2 the one before
    wanted = (len(group) + 1) // 2 if phrase.rank == 0 else phrase.rank % (len(group) + 1)
    off = np.abs(place - wanted)
    fit = np.asarray(scores)[group] - place_cost * off
    return group[int(fit.argmax())], group[int(off.argmin())]


RANK_LEAD = 0.01  # how far the rank's pick is put above a reading it disagrees with


def lead_with(scores: np.ndarray, pick: int, at_rank: int | None = None,
              lead: float = RANK_LEAD) -> np.ndarray:
    """A sentence's scores with the rank's pick first. Where the network's own best is
    another candidate, or the pick is not the one standing at the rank (`at_rank`), the
    pick leads that one by only `lead`, less than the asking margin: the readings
    disagree, so the robot asks, and the reply's scores decide."""
    out = np.array(scores, dtype=np.float32)
    best = int(out.argmax())
    if best != pick:
        out[pick] = out[best] + lead
    if at_rank is not None and at_rank != pick:
        out[at_rank] = max(out[at_rank], out[pick] - lead)
    return out


def reply_scores(phrase: RankPhrase, earlier: np.ndarray, rest_scores: np.ndarray,
                 scores: np.ndarray, boxes: np.ndarray) -> np.ndarray | None:
    """A reply's scores when its rank stands for one of the candidates asked about: the
    rest of the reply says "one" ("no, the second one from the top": "no, the one"), so
    the group is the candidates within REPLY_WINDOW of the earlier sentences' best (their
    summed scores, `earlier`): those the robot showed. Where the rest names more ("the
    lower one in the left box") the group is what the earlier sentences and the rest fit
    together. The one standing at the rank is the answer (inside a window no wider than
    a place's cost, no member's fit outweighs its place), and the reply's scores are
    changed so that it leads the sum of all the sentences by REPLY_LEAD. A group too
    small for the rank leaves the reply as the network reads it. None when the reply
    names a thing of its own ("the second can from the left", ranked among every can by
    pick_by_rank)."""
    words = tokenize(phrase.rest)
    if not {"one", "ones"} & set(words):
        return None
    earlier = np.asarray(earlier, np.float32)
    scores = np.asarray(scores, np.float32)
    names_more = any(w not in POINTING_BACK for w in words)
    context = earlier + np.asarray(rest_scores, np.float32) if names_more else earlier
    picked = pick_by_rank(phrase, context, context, boxes, window=REPLY_WINDOW)
    if picked is None:
        return scores
    at_rank = picked[1]
    total = earlier + scores
    others = np.delete(total, at_rank)
    total[at_rank] = max(total[at_rank], float(others.max()) + REPLY_LEAD)
    return total - earlier
