"""Instructions about a settled scene, in the many ways people phrase them.

Every instruction names a target and a destination box. What it says is computed from the
scene as the simulator left it (positions and bounding boxes after settling), so position,
relation, ordinal and size words are true of what the camera sees.

A description is a list of predicates (noun, colour, box, region of a box, relation to a
neighbour, ordinal, size). Each is checked two ways: *strictly* for the target (the word
must be clearly true of it) and *loosely* for every other object (anything a listener
might still take the word to mean counts as a match). An instruction is unique when no
other object loosely fits; an ambiguous one fits several objects strictly, like people's
underspecified requests, and comes with `answers` that single the target out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet as p

from orchestrator.types import BOX_CODES, InstructionSpec, ObjectSpec
from training.scenes import KIND_BY_NAME, KINDS, Kind

Rng = np.random.Generator
AMBIGUOUS_SHARE = 0.38  # asked for; some targets cannot be described ambiguously
MIN_VISIBLE_PX_512 = 200  # a target must show at least this many pixels in a 512 x 512 image
GENERIC_NOUNS = ("thing", "object", "item", "one")


@dataclass(frozen=True)
class Thing:
    """One object as settled: where it is and what it looks like."""

    id: str
    kind: Kind
    spec: ObjectSpec
    box: str | None
    pos: tuple[float, float, float]
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    u: float  # in its box, -0.5 (left) .. 0.5 (right)
    v: float  # in its box, -0.5 (bottom) .. 0.5 (top)
    visible: int  # pixels in the camera image
    sides: tuple[float, float, float]  # its extent along the body's own x, y, z
    axis_up: tuple[float, float, float]  # |cos| of each of those axes to vertical

    @property
    def colors(self) -> tuple[str, ...] | None:
        return self.spec.color

    @property
    def volume(self) -> float:
        return float(np.prod(np.subtract(self.hi, self.lo)))


def observe_scene(robot: Any, kinds: dict[str, str], labels: np.ndarray,
                  object_ids: tuple[str, ...]) -> list[Thing]:
    """The settled scene of a pybullet robot backend (its `robot_objects()` and workcell)."""
    counts = np.bincount(labels[labels >= 0].ravel(), minlength=len(object_ids))
    visible = {oid: int(counts[i]) for i, oid in enumerate(object_ids)}
    layout = robot.workcell.layout
    things = []
    for state in robot.robot_objects():
        obj = robot.workcell.object(state.id)
        lo, hi = p.getAABB(obj.body, physicsClientId=robot.client)
        u = v = 0.0
        if state.box is not None:
            cx, cy = layout.center(state.box)
            u = (state.position[0] - cx) / layout.inner_x
            v = (state.position[1] - cy) / layout.inner_y
        _, orn = p.getBasePositionAndOrientation(obj.body, physicsClientId=robot.client)
        # row z of the (row-major) rotation matrix: each body axis's vertical component
        ux, uy, uz = p.getMatrixFromQuaternion(orn)[6:9]
        hx, hy, hz = obj.half_extents
        things.append(Thing(state.id, KIND_BY_NAME[kinds[state.id]], obj.spec, state.box,
                            state.position, tuple(lo), tuple(hi), u, v,
                            visible.get(state.id, 0), (2.0 * hx, 2.0 * hy, 2.0 * hz),
                            (abs(ux), abs(uy), abs(uz))))
    return things


# --- words ---------------------------------------------------------------------------

COLOR_WORDS = {
    # the plain word most of the time, as people say it, then the shades they also use;
    # bench/restyle.py's synonyms stay out, so that it keeps measuring unseen words
    "red": ("red",) * 9 + ("scarlet", "reddish", "cherry", "ruby", "bright red", "maroon"),
    "orange": ("orange",) * 9 + ("orangey", "orangish", "amber", "bright orange", "tangerine"),
    "yellow": ("yellow",) * 9 + ("yellowish", "lemon", "mustard", "canary", "bright yellow"),
    "green": ("green",) * 9 + ("greenish", "lime", "grass green", "leafy green", "kelly green"),
    "blue": ("blue",) * 9 + ("bluish", "blueish", "royal blue", "cobalt", "azure",
                            "bright blue"),
    "purple": ("purple",) * 9 + ("violet", "purplish", "lilac", "lavender", "mauve", "grape"),
    "pink": ("pink",) * 9 + ("pinkish", "salmon", "light pink", "bubblegum", "baby pink"),
    "brown": ("brown",) * 9 + ("brownish", "chestnut", "caramel", "tan", "dark brown",
                              "coffee-coloured"),
    "black": ("black",) * 9 + ("blackish", "charcoal", "ebony", "pitch black", "inky"),
    "white": ("white",) * 9 + ("whitish", "off-white", "snow white", "cream", "pearl",
                              "milky white"),
    "gray": ("gray",) * 6 + ("grey",) * 3 + ("grayish", "greyish", "silver", "ash",
                                           "gunmetal", "pewter", "steel gray"),
}
# Every word that names objects, and the kinds it covers.
NOUN_KINDS: dict[str, frozenset[str]] = {}
for _kind in KINDS:
    for _noun in (*_kind.nouns, *_kind.categories):
        NOUN_KINDS[_noun] = NOUN_KINDS.get(_noun, frozenset()) | {_kind.name}
for _noun in GENERIC_NOUNS:
    NOUN_KINDS[_noun] = frozenset(k.name for k in KINDS)

BOX_WORDS = {
    "tl": ("top left", "upper left", "top-left", "back left", "upper-left", "back-left"),
    "tr": ("top right", "upper right", "top-right", "back right", "upper-right", "back-right"),
    "bl": ("bottom left", "lower left", "bottom-left", "front left", "lower-left", "front-left"),
    "br": ("bottom right", "lower right", "bottom-right", "front right", "lower-right",
           "front-right"),
}
CONTAINERS = ("box", "box", "bin", "bin", "tray", "crate", "container", "basket")
ROW_WORDS = {"t": ("top", "upper", "back", "far"), "b": ("bottom", "lower", "front", "near")}
SIDE_WORDS = {"l": "left", "r": "right"}
AT_ROW = {"t": ("top", "back"), "b": ("bottom", "front")}
REGION_ALONE = {"left": ("on the left", "at the left"), "right": ("on the right", "at the right"),
                "top": ("at the top", "at the back"), "bottom": ("at the bottom", "at the front"),
                "middle": ("in the middle", "in the center")}
COMPASS = {"tl": "northwest", "tr": "northeast", "bl": "southwest", "br": "southeast"}

REGIONS = {  # name: (strict test, loose test) on (u, v)
    "left": (lambda u, v: u < -0.2, lambda u, v: u < -0.05),
    "right": (lambda u, v: u > 0.2, lambda u, v: u > 0.05),
    "top": (lambda u, v: v > 0.2, lambda u, v: v > 0.05),
    "bottom": (lambda u, v: v < -0.2, lambda u, v: v < -0.05),
    "middle": (lambda u, v: abs(u) < 0.12 and abs(v) < 0.12,
               lambda u, v: abs(u) < 0.25 and abs(v) < 0.25),
    "top left": (lambda u, v: u < -0.22 and v > 0.22, lambda u, v: u < -0.05 and v > 0.05),
    "top right": (lambda u, v: u > 0.22 and v > 0.22, lambda u, v: u > 0.05 and v > 0.05),
    "bottom left": (lambda u, v: u < -0.22 and v < -0.22, lambda u, v: u < -0.05 and v < -0.05),
    "bottom right": (lambda u, v: u > 0.22 and v < -0.22, lambda u, v: u > 0.05 and v < -0.05),
}
REGION_PHRASES = {
    "left": ("on the left side of", "at the left of", "in the left part of", "on the left in"),
    "right": ("on the right side of", "at the right of", "in the right half of",
              "on the right in"),
    "top": ("at the top of", "near the top of", "at the back of", "in the upper part of"),
    "bottom": ("at the bottom of", "near the front of", "in the lower part of",
               "at the near edge of"),
    "middle": ("in the middle of", "in the center of", "right in the middle of",
               "in the centre of"),
}
RELATIONS = ("next_to", "left_of", "right_of", "on_top_of", "under")
RELATION_PHRASES = {
    "next_to": ("next to", "beside", "right next to", "by", "near", "close to"),
    "left_of": ("to the left of", "left of", "on the left of", "just left of"),
    "right_of": ("to the right of", "right of", "on the right of", "just right of"),
    "on_top_of": ("on top of", "on", "lying on", "sitting on top of", "stacked on"),
    "under": ("under", "underneath", "below", "beneath"),
}
ORDINALS = ("first", "second", "third", "fourth", "fifth")
BIG = ("big", "large", "bigger", "larger", "huge")
SMALL = ("small", "little", "smaller", "tiny")
# What an object's shape and pose look like from above: before the noun ("the long
# box") or after it ("the bottle lying on its side").
SHAPE_BEFORE = {
    "long": ("long", "long", "long", "elongated", "longish", "long thin"),
    "flat": ("flat", "flat", "flat", "thin", "flattish"),
    "upright": ("upright", "upright", "standing"),
    "lying": (),
}
SHAPE_AFTER = {
    "long": (),
    "flat": ("lying flat",),
    "upright": ("standing up", "that's standing up", "standing on its end", "standing upright",
                "that stands upright"),
    "lying": ("lying down", "lying on its side", "on its side", "that's lying down",
              "tipped over", "knocked over", "lying sideways"),
}

VERBS_PUT = ("put", "place", "drop", "toss", "throw", "stick", "chuck", "set", "pop", "dump",
             "lay", "stow", "plop", "stash", "deposit", "pack")
VERBS_MOVE = ("move", "shift", "transfer", "bring", "carry", "relocate", "slide", "get",
              "take", "send")
VERBS_GRAB = ("grab", "take", "pick up", "get", "fetch", "lift", "snatch", "pick")
PREP_PUT = ("in", "into", "inside", "in", "into", "over in")
PREP_MOVE = ("to", "into", "over to", "to", "into")
LEADS = ("", "", "", "", "please ", "could you ", "can you ", "would you ", "hey, ", "ok, ",
         "now ", "robot, ", "next, ", "okay so ", "go ahead and ", "just ", "please, ",
         "could you please ", "can you please ", "alright, ")
TAILS = ("", "", "", "", " please", ", thanks", ", thank you", " for me", " now",
         " if you can", " please.", ".", "!", ", ok?", " right away")
PARTICIPLE = {"put": "put", "place": "placed", "move": "moved", "drop": "dropped",
              "shift": "shifted", "transfer": "transferred", "set": "set", "stick": "stuck"}
QWERTY_NEAR = {c: n for c, n in zip("qwertyuiopasdfghjklzxcvbnm",
                                    "wqeryuoipoasdfghjkklxcvbnm", strict=True)}


# --- predicates ----------------------------------------------------------------------


@dataclass(frozen=True)
class Pred:
    """One thing a description says: kind is noun | color | pair | shape | box | region |
    relation | ordinal | size."""

    kind: str
    value: Any = None
    anchor: tuple[Pred, ...] = ()  # for relations: how the neighbour is described
    anchor_id: str | None = None


def _gap(a: Thing, b: Thing) -> float:
    dx = max(0.0, a.lo[0] - b.hi[0], b.lo[0] - a.hi[0])
    dy = max(0.0, a.lo[1] - b.hi[1], b.lo[1] - a.hi[1])
    return math.hypot(dx, dy)


def _overlap(a: Thing, b: Thing) -> float:
    ix = max(0.0, min(a.hi[0], b.hi[0]) - max(a.lo[0], b.lo[0]))
    iy = max(0.0, min(a.hi[1], b.hi[1]) - max(a.lo[1], b.lo[1]))
    return ix * iy


def _footprint(a: Thing) -> float:
    return (a.hi[0] - a.lo[0]) * (a.hi[1] - a.lo[1])


def relation_holds(rel: str, t: Thing, a: Thing, strict: bool) -> bool:
    """Whether `t` stands in `rel` to anchor `a` (strict: clearly; else: arguably)."""
    if t.id == a.id:
        return False
    if rel == "next_to":
        return _gap(t, a) < (0.02 if strict else 0.05) and (not strict or t.box == a.box)
    if rel in ("left_of", "right_of"):
        sign = 1.0 if rel == "left_of" else -1.0
        ahead = sign * (a.pos[0] - t.pos[0])
        if strict:
            edge = t.hi[0] <= a.lo[0] + 0.01 if rel == "left_of" else t.lo[0] >= a.hi[0] - 0.01
            return (ahead > 0.04 and edge and _gap(t, a) < 0.04
                    and abs(t.pos[1] - a.pos[1]) < 0.06 and t.box == a.box)
        return ahead > 0.01 and _gap(t, a) < 0.08
    if rel == "on_top_of":
        if strict:
            return (_overlap(t, a) > 0.3 * _footprint(t) and t.lo[2] > a.hi[2] - 0.02
                    and t.pos[2] > a.pos[2] + 0.01)
        return _overlap(t, a) > 0.0 and t.pos[2] > a.pos[2] + 0.005
    if rel == "under":
        return relation_holds("on_top_of", a, t, strict)
    raise ValueError(f"unknown relation '{rel}'")


def _pose(t: Thing) -> tuple[float, float, float, float, float]:
    """The object's sides longest first, and how upright its longest and its thinnest
    axis stand (|cos| of the angle to vertical: 1 straight up, 0 flat)."""
    order = sorted(range(3), key=lambda i: -t.sides[i])
    first, second, third = (t.sides[i] for i in order)
    return first, second, third, t.axis_up[order[0]], t.axis_up[order[2]]


def shape_holds(shape: str, t: Thing, strict: bool) -> bool:
    """Whether `t` is long / flat / upright / lying (strict: clearly; else: arguably),
    from its own sides and how its body is turned as it settled. A mesh's sides are its
    bounding box, which says nothing exact about its shape: never clearly any of these.
    Every strict rule implies its loose one, so uniqueness claims stay sound."""
    if t.spec.shape == "sphere":
        return False
    exact = t.spec.shape in ("box", "cylinder") and bool(t.spec.size)
    if strict and not exact:
        return False
    first, second, third, long_up, thin_up = _pose(t)
    stretch = first / max(second, 1e-6)
    if shape == "long":
        return stretch >= (2.0 if strict else 1.5) and long_up <= (0.5 if strict else 0.7)
    if shape == "upright":
        return stretch >= (1.6 if strict else 1.3) and long_up >= (0.9 if strict else 0.77)
    if shape == "lying":
        # a rod on its side, which could stand; a box resting on its largest face is in
        # its normal pose, so clearly lying only on a side face
        if strict and t.spec.shape == "box" and thin_up > 0.34:
            return False
        rod = third >= (0.5 if strict else 0.35) * second
        return rod and stretch >= (1.6 if strict else 1.3) and long_up <= (0.34 if strict else 0.5)
    if shape == "flat":
        thin = third <= (0.3 if strict else 0.45) * second
        return thin and thin_up >= (0.9 if strict else 0.77)
    raise ValueError(f"unknown shape word '{shape}'")


class Scene:
    """The settled things, with the predicate logic over them."""

    def __init__(self, things: list[Thing], image_pixels: int) -> None:
        self.things = things
        self.by_id = {t.id: t for t in things}
        min_px = MIN_VISIBLE_PX_512 * image_pixels / (512 * 512)
        self.seen = [t for t in things if t.visible >= min_px / 4]
        self.targets = [t for t in things if t.visible >= min_px and t.box is not None]

    def holds(self, pred: Pred, t: Thing, strict: bool) -> bool:
        k = pred.kind
        if k == "noun":
            return t.kind.name in NOUN_KINDS[pred.value]
        if k == "color":
            return t.colors is None and not strict or bool(t.colors) and pred.value in t.colors
        if k == "pair":
            if t.colors is None:
                return not strict
            hits = [c in t.colors for c in pred.value]
            return all(hits) and len(t.colors) == 2 if strict else any(hits)
        if k == "shape":
            return shape_holds(pred.value, t, strict)
        if k == "box":
            return t.box == pred.value
        if k == "region":
            return t.box is not None and REGIONS[pred.value][0 if strict else 1](t.u, t.v)
        if k == "relation":
            if strict:
                a = self.by_id[pred.anchor_id]  # type: ignore[index]
                return relation_holds(pred.value, t, a, True)
            anchors = self.matches(list(pred.anchor), strict=False)
            return any(relation_holds(pred.value, t, a, False) for a in anchors)
        raise ValueError(k)

    def matches(self, preds: list[Pred], strict: bool) -> list[Thing]:
        """Objects fitting every predicate; ordinal and size words pick within the rest."""
        plain = [q for q in preds if q.kind not in ("ordinal", "size")]
        pool = self.seen if strict else self.things
        out = [t for t in pool if all(self.holds(q, t, strict) for q in plain)]
        for q in preds:
            if q.kind == "ordinal":
                out = [t for t in out if _rank(out, q.value[1]) .get(t.id) == q.value[0]]
            elif q.kind == "size":
                out = [x for x in out if _size_pick(out, q.value) == x.id]
        return out


def _rank(group: list[Thing], side: str) -> dict[str, int]:
    """1-based rank from `side` (left/right/top/bottom); objects too close to tell apart
    in that direction share no rank (the ordinal is not clear there)."""
    axis = 0 if side in ("left", "right") else 1
    reverse = side in ("right", "top")
    order = sorted(group, key=lambda t: t.pos[axis], reverse=reverse)
    ranks: dict[str, int] = {}
    for i, t in enumerate(order):
        near = [o for o in order if o is not t and abs(o.pos[axis] - t.pos[axis]) < 0.03]
        if not near:
            ranks[t.id] = i + 1
        else:
            break  # everything after a tie is uncertain
    return ranks


def _size_pick(group: list[Thing], size: str) -> str | None:
    """The clearly biggest (or smallest) of a group: 1.6 times the next, else none."""
    if len(group) < 2:
        return None
    order = sorted(group, key=lambda t: t.volume, reverse=size == "big")
    a, b = order[0].volume, order[1].volume
    ok = a >= 1.6 * b if size == "big" else b >= 1.6 * a
    return order[0].id if ok else None


# --- describing one target -----------------------------------------------------------


@dataclass
class Description:
    preds: list[Pred]
    candidates: list[str]  # objects that strictly fit (the target alone when unique)
    answers: list[list[Pred]] = field(default_factory=list)


def _nouns_for(t: Thing, rng: Rng) -> str:
    r = rng.random()
    if r < 0.72 or not t.kind.categories and r < 0.9:
        # the kind's first noun, the one most people use, a quarter of the time beside
        # its even share of the rest
        if rng.random() < 0.25:
            return t.kind.nouns[0]
        return str(rng.choice(t.kind.nouns))
    if r < 0.9 and t.kind.categories:
        return str(rng.choice(t.kind.categories))
    return str(rng.choice(GENERIC_NOUNS[:3]))


def _colour_pred(t: Thing, rng: Rng) -> Pred | None:
    if not t.colors:
        return None
    if len(t.colors) == 2 and rng.random() < 0.5:
        return Pred("pair", tuple(t.colors))
    return Pred("color", t.colors[0])


def _relation_preds(scene: Scene, t: Thing, rng: Rng) -> list[Pred]:
    out = []
    for a in scene.seen:
        for rel in RELATIONS:
            if relation_holds(rel, t, a, True):
                anchor = [Pred("noun", _nouns_for(a, rng))]
                colour = _colour_pred(a, rng)
                if colour is not None and rng.random() < 0.8:
                    anchor.append(colour)
                out.append(Pred("relation", rel, tuple(anchor), a.id))
    rng.shuffle(out)  # type: ignore[arg-type]
    return out


def _shape_pred(t: Thing, rng: Rng) -> Pred | None:
    shapes = [q for q in SHAPE_BEFORE if shape_holds(q, t, True)]
    return Pred("shape", str(rng.choice(shapes))) if shapes else None


def _region_pred(t: Thing, rng: Rng) -> Pred | None:
    names = [r for r, (strict, _) in REGIONS.items() if strict(t.u, t.v)]
    return Pred("region", str(rng.choice(names))) if names else None


def _refiners(scene: Scene, t: Thing, rng: Rng) -> list[Pred]:
    """Predicates clearly true of `t`, in a random order of preference."""
    refs: list[Pred] = []
    colour = _colour_pred(t, rng)
    if colour is not None:
        refs.append(colour)
    if t.box is not None:
        refs.append(Pred("box", t.box))
    shape = _shape_pred(t, rng)
    if shape is not None and rng.random() < 0.6:
        refs.append(shape)
    region = _region_pred(t, rng)
    relations = _relation_preds(scene, t, rng)[:1]
    order = rng.permutation(len(refs))
    refs = [refs[i] for i in order]
    extra: list[Pred] = []
    if region is not None and rng.random() < 0.5:
        extra.append(region)
    extra += relations
    rng.shuffle(extra)  # type: ignore[arg-type]
    # relations and regions sometimes lead, so descriptions don't always start with colour
    return extra + refs if rng.random() < 0.35 else refs + extra


def _with_box(preds: list[Pred], t: Thing) -> list[Pred]:
    """Regions are said of a box ("the left side of the top box"): name it too."""
    if any(q.kind == "region" for q in preds) and not any(q.kind == "box" for q in preds):
        preds = [*preds, Pred("box", t.box)]
    return preds


def _unique_after(scene: Scene, preds: list[Pred], t: Thing) -> bool:
    return [x.id for x in scene.matches(preds, strict=False)] == [t.id] and all(
        scene.holds(q, t, True) for q in preds if q.kind not in ("ordinal", "size"))


def _try_finish(scene: Scene, preds: list[Pred], t: Thing, rng: Rng) -> list[Pred] | None:
    """Close a description with a size or ordinal word when that singles `t` out."""
    group = scene.matches(preds, strict=False)
    if _unique_after(scene, preds, t):
        return preds
    if not 2 <= len(group) <= 5 or t not in group:
        return None
    strict_group = scene.matches(preds, strict=True)
    options = []
    for size in ("big", "small"):
        if _size_pick(group, size) == t.id and {x.id for x in strict_group} == {
                x.id for x in group}:
            options.append(Pred("size", size))
    if {x.id for x in strict_group} == {x.id for x in group}:
        for side in ("left", "right", "top", "bottom"):
            rank = _rank(group, side).get(t.id)
            if rank is not None and rank <= 3:
                options.append(Pred("ordinal", (rank, side)))
    rng.shuffle(options)  # type: ignore[arg-type]
    for q in options:
        if _unique_after(scene, [*preds, q], t):
            return [*preds, q]
    return None


def describe_unique(scene: Scene, t: Thing, rng: Rng) -> Description | None:
    for _ in range(8):
        preds = [Pred("noun", _nouns_for(t, rng))]
        for q in _refiners(scene, t, rng):
            if _unique_after(scene, _with_box(preds, t), t):
                break
            if rng.random() < 0.3:  # end early with an ordinal or size word when it works
                done = _try_finish(scene, _with_box(preds, t), t, rng)
                if done is not None:
                    preds = done
                    break
            before = len(scene.matches(_with_box(preds, t), strict=False))
            trial = _with_box([*preds, q], t)
            if len(scene.matches(trial, strict=False)) < before or rng.random() < 0.15:
                preds = trial  # (people over-specify now and then)
        preds = _with_box(preds, t)
        if not _unique_after(scene, preds, t):
            done = _try_finish(scene, preds, t, rng)
            if done is None:
                continue
            preds = done
        shape = _shape_pred(t, rng)
        # not after an ordinal or size word: those were counted in the group without it
        if (shape is not None and rng.random() < 0.3
                and all(q.kind not in ("shape", "ordinal", "size") for q in preds)
                and _unique_after(scene, [*preds, shape], t)):
            preds = [*preds, shape]  # a shape stands out, so people mention it anyway
        return Description(preds, [t.id])
    return None


def describe_ambiguous(scene: Scene, t: Thing, rng: Rng) -> Description | None:
    """A description several visible objects fit, and replies that pick `t` out of them."""
    for _ in range(6):
        preds = [Pred("noun", _nouns_for(t, rng))]
        colour = _colour_pred(t, rng)
        if colour is not None and rng.random() < 0.7:
            preds.append(colour)
        if t.box is not None and rng.random() < 0.3:
            preds.append(Pred("box", t.box))
        strict = scene.matches(preds, strict=True)
        loose = scene.matches(preds, strict=False)
        if t not in strict or not 2 <= len(strict) <= 4 or len(loose) > 6:
            continue
        answers = []
        for ref in _refiners(scene, t, rng) + [Pred("region", r) for r in REGIONS]:
            if ref in preds or not scene.holds(ref, t, True):
                continue
            trial = _with_box([*preds, ref], t)
            if _unique_after(scene, trial, t):
                answers.append([q for q in trial if q not in preds])
            if len(answers) >= 2:
                break
        finish = _try_finish(scene, preds, t, rng)
        if finish is not None and len(answers) < 2:
            answers.append([q for q in finish if q not in preds])
        if answers:
            return Description(preds, [x.id for x in strict], answers)
    return None


# --- putting words to it -------------------------------------------------------------


def box_phrase(code: str, rng: Rng, article: bool = True) -> str:
    r = rng.random()
    container = str(rng.choice(CONTAINERS))
    row, side = ROW_WORDS[code[0]], SIDE_WORDS[code[1]]
    if r < 0.55:
        text = f"{rng.choice(BOX_WORDS[code])} {container}"
    elif r < 0.65:
        text = str(rng.choice(BOX_WORDS[code]))  # "the top left"
    elif r < 0.75:
        where = "back" if code[0] == "t" else "front"
        text = f"{container} at the {where} on the {side}"
    elif r < 0.85:
        text = f"{side} {container} at the {rng.choice(AT_ROW[code[0]])}"
    elif r < 0.92:
        text = f"{rng.choice(row)} {container} on the {side}"
    elif r < 0.96:
        text = f"{container} in the {rng.choice(row)} {side} corner"
    else:
        text = f"{COMPASS[code]} {container}"
    return f"the {text}" if article else text


def _relative_box(source: str, dest: str, rng: Rng) -> str | None:
    """The destination said relative to the box the target is in, where that is unique."""
    if source[0] != dest[0] and source[1] != dest[1]:
        return str(rng.choice(("the box diagonally opposite", "the opposite corner box",
                               "the box across from it diagonally")))
    if source[0] == dest[0]:
        return f"the {rng.choice(CONTAINERS[:4])} to its {SIDE_WORDS[dest[1]]}"
    where = {"t": ("above it", "behind it"), "b": ("below it", "in front of it")}[dest[0]]
    return f"the {rng.choice(CONTAINERS[:4])} {rng.choice(where)}"


def color_phrase(pred: Pred, rng: Rng) -> str:
    if pred.kind == "color":
        return str(rng.choice(COLOR_WORDS[pred.value]))
    a, b = (str(rng.choice(COLOR_WORDS[c])) for c in pred.value)
    style = rng.integers(3)
    if style == 0:
        return f"{a} and {b}"
    if style == 1:
        return f"{a}-{b}"
    return f"{b} and {a}"


def noun_phrase(preds: list[Pred], rng: Rng, determiner: bool = True) -> str:
    """Words for a description: "the second big red can from the left in the top box"."""
    by = {q.kind: q for q in preds}
    noun = by["noun"].value
    colour = by.get("color") or by.get("pair")
    size = by.get("size")
    ordinal = by.get("ordinal")
    adjectives: list[str] = []
    size_word = None
    if size is not None:
        size_word = str(rng.choice(BIG if size.value == "big" else SMALL))
    colour_word = color_phrase(colour, rng) if colour is not None else None
    if colour_word and colour_word in noun:  # not "the orange orange"
        colour_word = None
    trailing_colour = False
    if colour_word and colour and colour.kind == "pair" and rng.random() < 0.3:
        a, b = colour.value
        colour_word = a
        trailing_colour = True
        article = "an" if b[0] in "aeiou" else "a"
        pair_tail = f" with {article} {b} {rng.choice(('stripe', 'label', 'band', 'part'))}"
    if rng.random() < 0.75:
        adjectives = [w for w in (size_word, colour_word) if w]
    else:  # people do not keep to the textbook order
        adjectives = [w for w in (colour_word, size_word) if w]
    post = ""
    if colour_word and not size_word and rng.random() < 0.12 and not trailing_colour:
        adjectives = []
        post = f" that is {colour_word}" if rng.random() < 0.5 else f", the {colour_word} one"
    shape = by.get("shape")
    if shape is not None:
        before, after = SHAPE_BEFORE[shape.value], SHAPE_AFTER[shape.value]
        if before and (not after or rng.random() < 0.6):
            # after the size word and before the colour, mostly ("the big long red box")
            at = 1 if adjectives and adjectives[0] == size_word else 0
            if rng.random() < 0.3:
                at = int(rng.integers(len(adjectives) + 1))
            adjectives.insert(at, str(rng.choice(before)))
        else:
            post = f" {rng.choice(after)}{post}"
    head = " ".join([*adjectives, noun])
    if ordinal is not None:
        rank, side = ordinal.value
        extreme = {"left": "leftmost", "right": "rightmost", "top": "topmost",
                   "bottom": "bottom-most"}[side]
        from_side = {"top": "the top", "bottom": "the bottom"}.get(side, f"the {side}")
        if rank == 1 and rng.random() < 0.6:
            head = f"{extreme} {head}"
        else:
            head = f"{ORDINALS[rank - 1]} {head} from {from_side}"
    text = f"the {head}" if determiner else head
    if trailing_colour:
        text += pair_tail
    text += post
    region = by.get("region")
    box = by.get("box")
    relation = by.get("relation")
    tail = []
    if relation is not None:
        tail.append(f"{rng.choice(RELATION_PHRASES[relation.value])} "
                    f"{noun_phrase(list(relation.anchor), rng)}")
    if region is not None and box is not None:
        if region.value in REGION_PHRASES:
            tail.append(f"{rng.choice(REGION_PHRASES[region.value])} {box_phrase(box.value, rng)}")
        else:
            tail.append(f"in the {region.value} corner of {box_phrase(box.value, rng)}")
    elif region is not None:  # a reply about the box already named: "the one on the left"
        words = REGION_ALONE.get(region.value, (f"in the {region.value} corner",))
        tail.append(str(rng.choice(words)))
    elif box is not None:
        verb = rng.choice(("in", "in", "from", "sitting in", "that's in", "inside", "lying in"))
        tail.append(f"{verb} {box_phrase(box.value, rng)}")
    if len(tail) == 2 and rng.random() < 0.5:
        tail.reverse()
    return " ".join([text, *tail])


def answer_text(preds: list[Pred], rng: Rng) -> str:
    """A reply to "which one?": only the words that single the target out."""
    kinds = {q.kind for q in preds}
    lead = str(rng.choice(("", "", "", "I mean ", "the ", "no, ", "it's ")))
    if lead == "the ":
        lead = ""
    if kinds <= {"color", "pair"}:
        body = f"the {color_phrase(preds[0], rng)} one"
    elif kinds <= {"size"}:
        body = f"the {rng.choice(BIG if preds[0].value == 'big' else SMALL)} one"
    else:
        body = noun_phrase([Pred("noun", "one"), *preds], rng)
    return (lead + body).strip()


def sentence(target_np: str, dest: str, rng: Rng) -> str:
    """One instruction: verbs, fillers and word order vary the way people vary them."""
    lead, tail = str(rng.choice(LEADS)), str(rng.choice(TAILS))
    style = rng.random()
    if style < 0.3:
        text = f"{lead}{rng.choice(VERBS_PUT)} {target_np} {rng.choice(PREP_PUT)} {dest}{tail}"
    elif style < 0.55:
        text = f"{lead}{rng.choice(VERBS_MOVE)} {target_np} {rng.choice(PREP_MOVE)} {dest}{tail}"
    elif style < 0.7:
        text = (f"{lead}{rng.choice(VERBS_GRAB)} {target_np} and {rng.choice(VERBS_PUT)} it "
                f"{rng.choice(PREP_PUT)} {dest}{tail}")
    elif style < 0.8:
        goes = rng.choice(("goes", "should go", "needs to go", "has to go"))
        text = f"{target_np} {goes} {rng.choice(('in', 'into', 'to'))} {dest}{tail}"
    elif style < 0.88:
        want = rng.choice(("I need", "I want", "I'd like", "I would like"))
        verb = rng.choice(tuple(PARTICIPLE))
        if rng.random() < 0.5:
            text = f"{want} {target_np} {PARTICIPLE[verb]} {rng.choice(PREP_PUT)} {dest}{tail}"
        else:
            text = f"{want} you to {verb} {target_np} {rng.choice(PREP_PUT)} {dest}{tail}"
    elif style < 0.94:
        text = f"{dest} {rng.choice(('needs', 'gets', 'should get'))} {target_np}{tail}"
    else:  # telegraphic
        text = f"{target_np} {rng.choice(('to', 'into', '->'))} {dest}"
    text = " ".join(text.split())
    if lead.startswith(("could", "can", "would")) and rng.random() < 0.7:
        text = text.rstrip(".!?") + "?"
    return text[0].upper() + text[1:] if rng.random() < 0.3 else text


def add_noise(text: str, rng: Rng) -> tuple[str, str | None]:
    """Now and then a typo or a dropped little word, as typed or transcribed speech has."""
    r = rng.random()
    words = text.split(" ")
    if r < 0.07:
        long_words = [i for i, w in enumerate(words) if len(w) >= 4 and w.isalpha()]
        if long_words:
            i = int(rng.choice(long_words))
            w = words[i]
            j = int(rng.integers(1, len(w) - 1))
            how = int(rng.integers(4))
            if how == 0:
                w = w[:j] + w[j + 1] + w[j] + w[j + 2:]
            elif how == 1:
                w = w[:j] + w[j + 1:]
            elif how == 2:
                w = w[:j] + w[j] + w[j:]
            else:
                w = w[:j] + QWERTY_NEAR.get(w[j].lower(), w[j]) + w[j + 1:]
            words[i] = w
            return " ".join(words), "typo"
    elif r < 0.12:
        small = [i for i, w in enumerate(words) if w.lower() in ("the", "a", "it", "and", "to")]
        if small:
            del words[int(rng.choice(small))]
            return " ".join(words), "dropped_word"
    return text, None


# --- a scene's instructions ----------------------------------------------------------


def facts_of(scene: Scene, preds: list[Pred], target: str) -> list[dict[str, Any]]:
    """What the words claim, with the objects they are about (for checks and analysis)."""
    out: list[dict[str, Any]] = []
    group_preds: list[Pred] = []
    for q in preds:
        if q.kind == "noun":
            out.append({"type": "noun", "word": q.value})
        elif q.kind in ("color", "pair"):
            out.append({"type": "color", "colors": list(q.value) if q.kind == "pair"
                        else [q.value]})
        elif q.kind == "shape":
            out.append({"type": "shape", "shape": q.value})
        elif q.kind == "box":
            out.append({"type": "box", "box": q.value})
        elif q.kind == "region":
            out.append({"type": "region", "region": q.value})
        elif q.kind == "relation":
            out.append({"type": "relation", "relation": q.value, "anchor": q.anchor_id})
        if q.kind not in ("ordinal", "size"):
            group_preds.append(q)
    group = [t.id for t in scene.matches(group_preds, strict=False)]
    for q in preds:
        if q.kind == "ordinal":
            out.append({"type": "ordinal", "rank": q.value[0], "from": q.value[1],
                        "among": group})
        elif q.kind == "size":
            out.append({"type": "size", "size": q.value, "among": group})
    return out


def generate_instructions(
    scene: Scene, rng: Rng, per_object: tuple[int, int] = (3, 4)
) -> tuple[list[InstructionSpec], list[dict[str, Any]]]:
    """At least `per_object[0]` instructions for every object a person could point at (in a
    box, visible), a share of them ambiguous; with one metadata record per instruction."""
    specs: list[InstructionSpec] = []
    meta: list[dict[str, Any]] = []
    for t in scene.targets:
        count = int(rng.integers(per_object[0], per_object[1] + 1))
        made = 0
        for _ in range(count * 4):
            if made >= count:
                break
            desc = None
            if rng.random() < AMBIGUOUS_SHARE:
                desc = describe_ambiguous(scene, t, rng)
            if desc is None:
                desc = describe_unique(scene, t, rng)
            if desc is None:
                continue
            dest = str(rng.choice([b for b in BOX_CODES if b != t.box]))
            has_box = any(q.kind == "box" for q in desc.preds)
            if has_box and rng.random() < 0.06:
                dest_words = _relative_box(t.box or dest, dest, rng) or box_phrase(dest, rng)
            else:
                dest_words = box_phrase(dest, rng)
            text = sentence(noun_phrase(desc.preds, rng), dest_words, rng)
            text, noise = add_noise(text, rng)
            answers = tuple(answer_text(a, rng) for a in desc.answers)
            specs.append(InstructionSpec(text, t.id, dest, answers))
            meta.append({
                "text": text, "target": t.id, "destination": dest,
                "ambiguous": len(desc.candidates) > 1, "candidates": desc.candidates,
                "facts": facts_of(scene, desc.preds, t.id),
                "answer_facts": [facts_of(scene, [*desc.preds, *a], t.id) for a in desc.answers],
                "noise": noise,
            })
            made += 1
    return specs, meta
