"""A seeded sampler of cluttered four-box scenes, as format-1 `Scenario` objects.

Scenes look like the PFN-PIC images the paper trained on: 10 to 30 everyday things (about
20) spread unevenly over the four boxes, some piled on one spot, several of the same kind
on purpose, drawn from everything the scenario format expresses: primitives at realistic
sizes, the pybullet_data meshes, `unknown:NNN` shapes, every palette colour and colour
pair, upright and lying, porous ones.

Each object's *kind* (can, sponge, duck, unknown ...) is what instructions name it by; it is
kept beside the scenario (`SampledScene.kinds`) and is the prefix of the object's id.

The zero-shot split holds kinds that never appear in train or val scenes
(`ZEROSHOT_KINDS`, `ZEROSHOT_UNKNOWN`), like the paper's unseen objects. Every mesh the
scenario format names is trained on: people name teddies and dominoes, so the shipped
models must know them; the held-out kinds are everyday things built from primitives.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from orchestrator.scenario import MESHES, PALETTE
from orchestrator.types import BOX_CODES, ObjectSpec, Scenario

SPLITS = ("train", "val", "zeroshot")
# Kinds kept out of train and val entirely (names in KINDS).
ZEROSHOT_KINDS = ("tape", "remote")
ZEROSHOT_UNKNOWN = tuple(f"{n:03d}" for n in range(900, 1000))
# random_urdfs whose meshes are a few millimetres across: nothing a person would name.
DEGENERATE_UNKNOWN = frozenset({"168", "295", "297", "602", "824"})
TRAIN_UNKNOWN = tuple(
    f"{n:03d}" for n in range(900) if f"{n:03d}" not in DEGENERATE_UNKNOWN
)
COLORS = tuple(PALETTE)
MIN_OBJECTS, MAX_OBJECTS, MEAN_OBJECTS = 10, 30, 20

Rng = np.random.Generator


@dataclass(frozen=True)
class Kind:
    """One kind of everyday object: how to draw its shape and how people name it."""

    name: str
    shape: str  # box | cylinder | sphere | mesh:NAME | unknown
    size: Callable[[Rng], tuple[float, ...]] | None = None  # primitives: metres
    scale: tuple[float, float] = (1.0, 1.0)  # mesh:/unknown: shapes
    nouns: tuple[str, ...] = ()
    categories: tuple[str, ...] = ()  # generic words that also cover it ("box", "toy")
    upright_share: float = 0.0
    porous_share: float = 0.0
    colors: tuple[str, ...] | None = None  # a fixed choice of primary colours
    color_share: float = 1.0  # mesh:/unknown: shapes may keep their own look
    pair_share: float = 0.3  # share with a secondary colour
    weight: float = 1.0


def _u(rng: Rng, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _box(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float]):
    return lambda rng: (_u(rng, *x), _u(rng, *y), _u(rng, *z))


def _cube(lo: float, hi: float):
    def size(rng: Rng) -> tuple[float, ...]:
        s = _u(rng, lo, hi)
        return (s, s * _u(rng, 0.95, 1.05), s * _u(rng, 0.95, 1.05))

    return size


def _cyl(r: tuple[float, float], h: tuple[float, float]):
    return lambda rng: (_u(rng, *r), _u(rng, *h))


def _ball(r: tuple[float, float]):
    return lambda rng: (_u(rng, *r),)


KINDS: tuple[Kind, ...] = (
    Kind("can", "cylinder", _cyl((0.028, 0.036), (0.09, 0.13)),
         nouns=("can", "tin", "soda can", "tin can", "drink can", "soda", "coke can",
                "beer can", "aluminium can"),
         categories=("cylinder", "container"), upright_share=0.75, weight=1.6),
    Kind("bottle", "cylinder", _cyl((0.03, 0.04), (0.17, 0.23)),
         nouns=("bottle", "water bottle", "plastic bottle", "flask", "drink bottle",
                "squeeze bottle"),
         categories=("cylinder", "container"), upright_share=0.2, weight=1.2),
    Kind("jar", "cylinder", _cyl((0.04, 0.05), (0.07, 0.10)),
         nouns=("jar", "tub", "pot", "container", "jam jar", "canister"),
         categories=("cylinder", "container"),
         upright_share=0.8),
    Kind("tape", "cylinder", _cyl((0.045, 0.055), (0.03, 0.05)),
         nouns=("tape", "roll of tape", "tape roll", "duct tape", "sticky tape",
                "masking tape", "scotch tape"), categories=("cylinder",),
         upright_share=1.0, weight=0.6),
    Kind("marker", "cylinder", _cyl((0.009, 0.012), (0.12, 0.15)),
         nouns=("marker", "pen", "felt pen", "highlighter", "sharpie", "felt-tip",
                "magic marker"), categories=("stick",),
         weight=0.8),
    Kind("glue_stick", "cylinder", _cyl((0.012, 0.016), (0.08, 0.11)),
         nouns=("glue stick", "glue", "tube", "stick", "glue-stick", "pritt stick"),
         categories=("cylinder", "stick"),
         upright_share=0.3, weight=0.6),
    Kind("book", "box", _box((0.13, 0.17), (0.19, 0.24), (0.02, 0.04)),
         nouns=("book", "notebook", "paperback", "textbook", "hardback", "booklet",
                "manual"), categories=("box",), weight=1.2),
    Kind("carton", "box", _box((0.10, 0.16), (0.07, 0.12), (0.04, 0.07)),
         nouns=("box", "carton", "package", "small box", "packet", "cardboard box",
                "pack"), categories=("box",),
         porous_share=0.05, weight=1.6),
    Kind("tissue_box", "box", _box((0.11, 0.13), (0.21, 0.24), (0.07, 0.09)),
         nouns=("tissue box", "box of tissues", "kleenex box", "tissues", "kleenex",
                "box of kleenex"), categories=("box",),
         weight=0.7),
    Kind("sponge", "box", _box((0.09, 0.11), (0.06, 0.075), (0.03, 0.045)),
         nouns=("sponge", "scrubber", "kitchen sponge", "scouring pad", "dish sponge",
                "scrub pad"), categories=("block",),
         porous_share=1.0, colors=("yellow", "green", "blue", "pink", "orange"), weight=0.9),
    Kind("cube", "box", _cube(0.04, 0.07),
         nouns=("cube", "block", "toy block", "building block", "square block", "toy cube",
                "cube block"),
         categories=("block", "box", "toy"), porous_share=0.08, weight=1.1),
    Kind("phone", "box", _box((0.065, 0.075), (0.14, 0.16), (0.008, 0.011)),
         nouns=("phone", "smartphone", "cell phone", "mobile", "mobile phone", "iphone",
                "handset"), categories=("device",),
         colors=("black", "white", "gray", "blue", "pink"), pair_share=0.1, weight=0.6),
    Kind("remote", "box", _box((0.045, 0.055), (0.16, 0.20), (0.018, 0.025)),
         nouns=("remote", "remote control", "controller", "tv remote", "clicker",
                "remote controller", "zapper"),
         categories=("device",), colors=("black", "gray", "white", "red"), weight=0.6),
    Kind("soap", "box", _box((0.085, 0.095), (0.055, 0.065), (0.025, 0.035)),
         nouns=("soap", "bar of soap", "soap bar", "hand soap", "soap block"),
         categories=("block",), weight=0.6),
    Kind("eraser", "box", _box((0.05, 0.06), (0.02, 0.025), (0.012, 0.016)),
         nouns=("eraser", "rubber", "rubber eraser", "pencil eraser"),
         categories=("block",), weight=0.4),
    Kind("towel", "box", _box((0.13, 0.16), (0.13, 0.16), (0.025, 0.035)),
         nouns=("towel", "cloth", "rag", "dishcloth", "washcloth", "tea towel", "hand towel",
                "napkin"), porous_share=1.0,
         weight=0.5),
    Kind("ball", "sphere", _ball((0.03, 0.045)),
         nouns=("ball", "rubber ball", "bouncy ball", "little ball", "toy ball"),
         categories=("ball", "toy"),
         weight=1.2),
    Kind("orange", "sphere", _ball((0.035, 0.045)), nouns=("orange", "fruit", "tangerine",
                                                    "mandarin", "clementine"),
         categories=("ball", "fruit"), colors=("orange",), pair_share=0.0, weight=0.4),
    Kind("apple", "sphere", _ball((0.035, 0.045)), nouns=("apple", "fruit"),
         categories=("ball", "fruit"), colors=("red", "green", "yellow"), pair_share=0.0,
         weight=0.4),
    Kind("duck", "mesh:duck", scale=(0.9, 1.5),
         nouns=("duck", "rubber duck", "ducky", "toy duck", "duckling", "rubber ducky",
                "bath toy"), categories=("toy",),
         color_share=0.6),
    Kind("teddy", "mesh:teddy", scale=(0.9, 1.4),
         nouns=("teddy bear", "teddy", "bear", "stuffed animal", "plush toy", "soft toy",
                "cuddly toy", "stuffed bear"),
         categories=("toy",), color_share=0.6),
    Kind("mug", "mesh:mug", scale=(0.8, 1.1),
         nouns=("mug", "cup", "coffee mug", "coffee cup", "tea cup", "teacup",
                "drinking cup"), categories=("container",),
         color_share=0.7),
    Kind("lego", "mesh:lego", scale=(1.5, 2.5),
         nouns=("lego", "lego brick", "brick", "toy brick", "lego piece", "lego block",
                "building brick"),
         categories=("block", "toy"), color_share=0.8),
    Kind("jenga", "mesh:jenga", scale=(0.6, 1.0),
         nouns=("jenga block", "wooden block", "wooden piece", "plank", "jenga piece",
                "wood block", "wooden bar"),
         categories=("block", "toy"), color_share=0.6),
    Kind("domino", "mesh:domino", scale=(1.6, 2.4),
         nouns=("domino", "domino tile", "tile", "domino piece", "game tile"), categories=("toy",),
         color_share=0.6),
    Kind("soccerball", "mesh:soccerball", scale=(0.07, 0.11),
         nouns=("soccer ball", "football", "ball", "toy football", "kickball"),
         categories=("ball", "toy"),
         color_share=0.5, pair_share=0.0, weight=0.7),
    Kind("unknown", "unknown", scale=(0.6, 1.1),
         nouns=("weird-shaped thing", "odd-looking object", "strange thing", "blob",
                "funny-shaped piece", "irregular object", "lumpy thing", "abstract shape",
                "thingamajig", "whatsit", "oddly shaped thing"),
         color_share=0.9, weight=2.5),
)
KIND_BY_NAME = {k.name: k for k in KINDS}
assert {k.shape[5:] for k in KINDS if k.shape.startswith("mesh:")} == set(MESHES)
assert set(ZEROSHOT_KINDS) <= set(KIND_BY_NAME)


@dataclass(frozen=True)
class SampledScene:
    """A scenario without instructions yet, plus what instructions need beyond the format."""

    scenario: Scenario
    kinds: dict[str, str] = field(default_factory=dict)  # object id -> Kind.name


def split_code(split: str) -> int:
    if split not in SPLITS:
        raise ValueError(f"split '{split}' must be one of {', '.join(SPLITS)}")
    return SPLITS.index(split)


def scene_rng(split: str, seed: int, index: int) -> Rng:
    """The one random stream of scene `index`: independent of every other scene."""
    return np.random.default_rng(np.random.SeedSequence([seed, split_code(split), index]))


def is_zeroshot(kind: str, shape: str) -> bool:
    """Whether an object of this kind and shape is kept out of train and val."""
    if kind in ZEROSHOT_KINDS:
        return True
    return shape.startswith("unknown:") and shape[8:] in ZEROSHOT_UNKNOWN


def sample_scene(split: str, seed: int, index: int) -> SampledScene:
    """Scene `index` of a split: the same (split, seed, index) always gives the same scene."""
    rng = scene_rng(split, seed, index)
    zeroshot = split == "zeroshot"
    n = int(np.clip(round(rng.normal(MEAN_OBJECTS, 5.0)), MIN_OBJECTS, MAX_OBJECTS))
    usable = [k for k in KINDS if zeroshot or k.name not in ZEROSHOT_KINDS]
    weights = np.array([k.weight for k in usable])
    weights /= weights.sum()

    # a few kinds on purpose several times, sometimes in one colour (look-alikes)
    plan: list[tuple[Kind, str | None]] = []
    if zeroshot:
        # the unseen kinds make up a third of every zero-shot scene, at least four objects
        unseen = [k for k in usable if k.name in ZEROSHOT_KINDS or k.shape == "unknown"]
        plan += [(unseen[int(rng.integers(len(unseen)))], None) for _ in range(max(4, n // 3))]
    for _ in range(int(rng.integers(2, 5))):
        kind = usable[int(rng.choice(len(usable), p=weights))]
        shared = _primary(kind, rng) if rng.random() < 0.6 else None
        plan += [(kind, shared)] * int(rng.integers(2, 4))
    while len(plan) < n:
        plan.append((usable[int(rng.choice(len(usable), p=weights))], None))
    plan = plan[:n]
    order = rng.permutation(len(plan))
    plan = [plan[i] for i in order]

    box_weights = rng.dirichlet(np.full(4, 2.0))
    boxes = [BOX_CODES[int(rng.choice(4, p=box_weights))] for _ in plan]
    spots = [(float(rng.uniform(-0.42, 0.42)), float(rng.uniform(-0.42, 0.42))) for _ in plan]
    # piles: several objects dropped near one spot
    for _ in range(int(rng.integers(1, 4))):
        box = BOX_CODES[int(rng.integers(4))]
        centre = rng.uniform(-0.25, 0.25, size=2)
        members = rng.choice(len(plan), size=min(len(plan), int(rng.integers(3, 6))),
                             replace=False)
        for i in members:
            boxes[i] = box
            du, dv = rng.normal(0.0, 0.06, size=2)
            spots[i] = (float(np.clip(centre[0] + du, -0.45, 0.45)),
                        float(np.clip(centre[1] + dv, -0.45, 0.45)))

    objects: list[ObjectSpec] = []
    kinds: dict[str, str] = {}
    counts: dict[str, int] = {}
    for (kind, shared), box, at in zip(plan, boxes, spots, strict=True):
        counts[kind.name] = counts.get(kind.name, 0) + 1
        oid = f"{kind.name}_{counts[kind.name]}"
        objects.append(_object(kind, oid, box, at, shared, rng, zeroshot))
        kinds[oid] = kind.name
    name = f"{split}-{seed}-{index:05d}"
    scenario = Scenario(name, int(rng.integers(0, 2**31 - 1)), tuple(objects), ())
    return SampledScene(scenario, kinds)


def _primary(kind: Kind, rng: Rng) -> str:
    choices = kind.colors or COLORS
    return str(choices[int(rng.integers(len(choices)))])


def _object(kind: Kind, oid: str, box: str, at: tuple[float, float], shared: str | None,
            rng: Rng, zeroshot: bool) -> ObjectSpec:
    size: tuple[float, ...] | None = None
    scale = 1.0
    shape = kind.shape
    if shape == "unknown":
        pool = ZEROSHOT_UNKNOWN if zeroshot else TRAIN_UNKNOWN
        shape = f"unknown:{pool[int(rng.integers(len(pool)))]}"
    if kind.size is not None:
        size = tuple(round(s, 3) for s in kind.size(rng))
    else:
        scale = round(_u(rng, *kind.scale), 3)
    color: tuple[str, ...] | None = None
    if kind.size is not None or rng.random() < kind.color_share:
        primary = shared or _primary(kind, rng)
        color = (primary,)
        if rng.random() < kind.pair_share:
            secondary = [c for c in COLORS if c != primary]
            color = (primary, secondary[int(rng.integers(len(secondary)))])
    pose = "upright" if rng.random() < kind.upright_share else "lying"
    material = "porous" if rng.random() < kind.porous_share else "rigid"
    return ObjectSpec(oid, shape, size, scale, color, box, (round(at[0], 3), round(at[1], 3)),
                      round(float(rng.uniform(0.0, 180.0)), 1), pose, material)  # type: ignore[arg-type]
