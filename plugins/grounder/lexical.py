"""The word-matching grounder: the baseline a learned grounder has to beat.

It reads an instruction the way a careful rule-writer would: words are normalised
(lowercase, plurals, edit distance 1 for misspelt words of four letters or more), the
destination phrase is split off ("... put it in the lower left bin"), and what is left
describes the target: colours, a type noun mapped to a coarse shape, shape/pose/size
words, the box it is in, where inside the box, a landmark it is next to, and negated
parts ("not the gray one"). Every detection is measured from what a real camera gives:
its pixels (colour of the part closer to the camera than the floor around it), its
depth relief (flat or tall, flat-topped or domed) and its footprint (round, square,
elongated, irregular). Truth fields of the frame and detections are never read.

Scores: one sentence gives every detection a weighted mean of per-attribute agreements,
each in [-1, 1], so the sentence score is in [-1, 1]; clarification sentences add theirs.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from orchestrator.hookspecs import hookimpl
from orchestrator.options import reject_unknown
from orchestrator.scenario import PALETTE
from orchestrator.types import BOX_CODES, CameraFrame, Detection, Grounding

# --- lexicon -------------------------------------------------------------------------

# Colour words name the scenario palette; rendered pixels are these times shading.
COLOR_NAMES: tuple[str, ...] = tuple(PALETTE)

_COLOR_SYNONYMS: dict[str, tuple[str, ...]] = {
    "red": ("red", "reddish", "crimson", "scarlet", "maroon", "ruby", "cherry", "burgundy"),
    "orange": ("orange", "orangey", "orangish", "amber", "tangerine"),
    "yellow": ("yellow", "yellowish", "gold", "golden", "lemon", "mustard"),
    "green": ("green", "greenish", "lime", "olive", "emerald"),
    "blue": ("blue", "bluish", "navy", "cyan", "turquoise", "teal", "azure"),
    "purple": ("purple", "purplish", "violet", "lilac", "lavender", "magenta", "plum", "mauve"),
    "pink": ("pink", "pinkish", "rose", "salmon", "fuchsia"),
    "brown": ("brown", "brownish", "tan", "beige", "chocolate", "khaki", "bronze", "caramel"),
    "black": ("black", "blackish", "ebony"),
    "white": ("white", "whitish", "ivory", "cream"),
    "gray": ("gray", "grey", "grayish", "greyish", "silver", "silvery", "charcoal"),
}

# Type nouns -> the coarse object type the image side can check.
_TYPE_SYNONYMS: dict[str, tuple[str, ...]] = {
    "cylinder": ("can", "tin", "soda", "coke", "cylinder", "cylindrical", "bottle", "cup",
                 "tube", "jar", "canister", "tumbler", "beaker", "flask", "thermos", "pipe",
                 "roll", "glass"),
    "sphere": ("ball", "sphere", "spherical", "orb", "globe", "marble"),
    "soccerball": ("soccer", "soccerball", "football", "footy"),
    "cuboid": ("box", "carton", "package", "parcel", "packet", "pack", "case", "cuboid",
               "brick", "block", "sponge"),
    "book": ("book", "notebook", "novel", "magazine", "booklet"),
    "cube": ("cube", "dice", "die"),
    "tissue": ("tissue", "tissues", "kleenex", "cereal"),
    "domino": ("domino", "dominoes"),
    "jenga": ("jenga",),
    "lego": ("lego", "duplo"),
    "duck": ("duck", "duckie", "ducky", "duckling"),
    "teddy": ("teddy", "bear", "plush", "plushie"),
    "mug": ("mug",),
    "animal": ("animal", "toy", "doll", "figure", "figurine"),
}

# Shape, pose and size adjectives.
_ADJ_SYNONYMS: dict[tuple[str, str], tuple[str, ...]] = {
    ("shape", "round"): ("round", "rounded", "circular", "roundish"),
    ("shape", "long"): ("long", "elongated", "skinny", "narrow", "slender", "oblong",
                        "thin", "stretched"),
    ("shape", "flat"): ("flat", "flattish", "slim"),
    ("shape", "square"): ("square", "squared", "squarish", "cubic", "boxy"),
    ("shape", "rectangular"): ("rectangular", "rectangle"),
    ("shape", "irregular"): ("weird", "odd", "strange", "funny", "lumpy", "irregular",
                             "bumpy", "unusual", "misshapen", "oddly", "blob", "squiggly",
                             "twisted", "wiggly", "abstract", "bizarre", "random",
                             "unknown", "peculiar", "alien", "blobby", "knobbly"),
    ("pose", "upright"): ("upright", "standing", "vertical", "erect", "stood"),
    ("pose", "lying"): ("lying", "laying", "horizontal", "sideways", "toppled", "fallen",
                        "lies"),
    ("size", "big"): ("big", "bigger", "biggest", "large", "larger", "largest", "huge",
                      "giant", "massive", "jumbo", "chunky", "bulky", "fat"),
    ("size", "small"): ("small", "smaller", "smallest", "little", "tiny", "mini",
                        "miniature", "teeny", "wee", "littlest"),
    ("height", "tall"): ("tall", "taller", "tallest", "high"),
    ("height", "short"): ("short", "shorter", "shortest", "low"),
    ("isolated", ""): ("alone", "lone", "lonely", "only", "single", "solitary", "isolated",
                       "itself"),
}

# Where things are: image top is "top", "upper", "far", "back" (see SCENARIO_FORMAT.md).
_LOC_SYNONYMS: dict[tuple[str, str], tuple[str, ...]] = {
    ("vert", "top"): ("top", "upper", "uppermost", "topmost", "higher", "highest", "north"),
    ("vert", "bottom"): ("bottom", "lower", "lowest", "lowermost", "bottommost", "south"),
    # "further right" compares, it names no box: only far/back/rear
    ("vert_weak", "top"): ("far", "back", "rear"),
    ("vert_weak", "bottom"): ("front", "nearer"),
    ("horiz", "left"): ("left", "leftmost", "lefthand", "west"),
    ("horiz", "right"): ("right", "rightmost", "righthand", "east"),
    ("center", ""): ("middle", "center", "centre", "central", "centered", "centred"),
    ("corner", ""): ("corner", "corners"),
    ("locnoun", ""): ("side", "edge", "end", "part", "half", "area", "hand", "wall",
                      "spot", "region"),
    ("bin", ""): ("bin", "tray", "basket", "compartment", "tub", "quadrant", "section",
                  "bucket", "crate", "container"),
}

_RELATION_WORDS: dict[str, str] = {
    "next": "near", "near": "near", "nearby": "near", "nearest": "near", "closest": "near",
    "close": "near", "closer": "near", "beside": "near", "besides": "near", "by": "near",
    "alongside": "near", "adjacent": "near", "against": "near", "touching": "near",
    "neighbouring": "near", "neighboring": "near", "between": "near", "among": "near",
    "amongst": "near", "with": "near",
    "above": "above", "behind": "above", "beyond": "above",
    "below": "below",
    "under": "under", "underneath": "under", "beneath": "under",
}

_NEGATIONS = frozenset({"not", "no", "never", "except", "nor"})
_BOUNDARIES = frozenset({",", ".", ";", "!", "?", "but", "instead", "rather", "although"})
_DETERMINERS = frozenset({"the", "a", "an", "that", "this", "those", "these", "some", "any",
                          "my", "your", "its", "one", "of"})
_STRONG_DEST = frozenset({"to", "into", "onto", "inside", "toward", "towards", "unto"})
_WEAK_DEST = frozenset({"in", "on", "at", "within", "over"})
_SOURCE_PREPS = frozenset({"from", "out", "off"})
_PLACE_VERBS = frozenset({
    "put", "place", "drop", "stick", "toss", "throw", "move", "set", "leave", "bring",
    "transfer", "dump", "deposit", "shift", "carry", "relocate", "insert", "stuff", "pop",
    "slide", "lay", "stash", "store", "return", "goes", "go", "belongs", "chuck", "plop",
    "send", "park", "pass", "hand", "shove", "lob", "swap", "stack",
})
# "a white box with a red stripe": the colour of a band is the secondary one
_BAND_NOUNS = frozenset({"stripe", "stripes", "striped", "band", "bands", "label", "labels",
                         "strip", "line", "lines", "lid", "cap", "spot", "spots", "dot",
                         "dots", "ring", "rings", "edge", "trim", "pattern", "writing"})
_GENERIC_NOUNS = frozenset({"one", "ones", "thing", "things", "object", "objects", "item",
                            "items", "shape", "stuff", "piece", "it", "guy", "thingy"})

# Common words never "corrected" to a lexicon word one edit away (grab/gray, pick/pink,
# lift/left, hold/gold, while/white, toss/tops, thing/thin ...), on top of the words the
# parser itself reads (verbs, determiners, prepositions). Lexicon words match exactly.
_COMMON_WORDS = """
and or it its to in on at up down out off over please can you your i me my we us our
them they then than there here where which what who while when same make made like good
hold bold read head dead need feed seed sell tell call fall well will fill kill mind find
kind line fine mine nine time tile file whole hole pole role sole nose lose lost last
past fast cast mast vast list mist most must just rust dust bust lust next text lift loft
soft sort sore more mode love live five hive dive drive crop prop shop stop stock slick
click clock flock track truck trick grin grip trip drip ship chip whip pray play plan
plane plant point pint kick lick sick tick wick rick lube cute mute mite site bite kite
loss boss moss toys tops mops hops pops cops fox sox pin fin win sin bit dig fig pig wig
rig tidy tide wide ride hide bide aside hear dear fear gear tear wear year pear sound
found bound hound mound pound wound ground song dong gong tone bone cone done gone none
also almost about after again along around away before both each even ever every first
for how into many much now often other own really since so still such sure thus too
very why yet think thank thanks thick hint mint tint puts putting placed moving moved
grabbing taking dropping picks picked picking lifting get got give take took want wanna
need grab pick lift fetch push pull hold""".split()


@dataclass(frozen=True)
class _Word:
    """A token with its meaning: category (colour, type, vert, ...) and canonical value."""

    text: str
    category: str | None
    value: str = ""


def _build_lexicon() -> dict[str, tuple[str, str]]:
    lex: dict[str, tuple[str, str]] = {}
    for colour, words in _COLOR_SYNONYMS.items():
        for word in words:
            lex[word] = ("color", colour)
    for kind, words in _TYPE_SYNONYMS.items():
        for word in words:
            lex[word] = ("type", kind)
    for (category, value), words in {**_ADJ_SYNONYMS, **_LOC_SYNONYMS}.items():
        for word in words:
            lex[word] = (category, value)
    for word, kind in _RELATION_WORDS.items():
        lex.setdefault(word, ("rel", kind))
    # "box" is an object noun or a bin; the location parser decides which.
    lex["box"] = ("type", "cuboid")
    return lex


_LEXICON = _build_lexicon()
_PROTECTED = frozenset(_COMMON_WORDS) | _GENERIC_NOUNS | _PLACE_VERBS | _DETERMINERS | (
    _NEGATIONS | _STRONG_DEST | _WEAK_DEST | _SOURCE_PREPS | _BAND_NOUNS)
# Words worth correcting a misspelling to: content words, not connectors.
_FUZZY_TARGETS = tuple(
    sorted(
        w for w, (cat, _) in _LEXICON.items()
        if cat in {"color", "type", "shape", "pose", "size", "height", "vert", "horiz",
                   "center", "corner", "bin"}
        and len(w) >= 3
    )
)
_BIN_NOUNS = frozenset(w for w, (cat, _) in _LEXICON.items() if cat == "bin") | {"box"}


def _damerau_within_one(a: str, b: str) -> bool:
    """True when a and b differ by at most one insertion, deletion, substitution or swap."""
    if a == b:
        return True
    la, lb = len(a), len(b)
    if abs(la - lb) > 1:
        return False
    if la == lb:
        diff = [i for i in range(la) if a[i] != b[i]]
        if len(diff) == 1:
            return True
        return (len(diff) == 2 and diff[1] == diff[0] + 1
                and a[diff[0]] == b[diff[1]] and a[diff[1]] == b[diff[0]])
    if la > lb:
        a, b = b, a
    # b is one longer: skipping one letter of b must give a
    i = 0
    while i < len(a) and a[i] == b[i]:
        i += 1
    return a[i:] == b[i + 1:]


@lru_cache(maxsize=4096)
def _lookup(token: str, fuzzy_min_length: int) -> tuple[str | None, str, str]:
    """(category, value, canonical text) for one lowercase token."""
    if token in _LEXICON:
        return (*_LEXICON[token], token)
    for suffix, repl in (("ies", "y"), ("es", ""), ("s", "")):
        if token.endswith(suffix) and len(token) > len(suffix) + 2:
            stem = token[: -len(suffix)] + repl
            if stem in _LEXICON:
                return (*_LEXICON[stem], stem)
    if token in _PROTECTED or len(token) < fuzzy_min_length:
        return (None, "", token)
    matches = {w for w in _FUZZY_TARGETS
               if abs(len(w) - len(token)) <= 1 and len(w) >= fuzzy_min_length - 1
               and _damerau_within_one(token, w)}
    meanings = {_LEXICON[w] for w in matches}
    if len(meanings) == 1:
        word = sorted(matches)[0]
        return (*_LEXICON[word], word)
    return (None, "", token)


def _split_compound(token: str) -> list[str] | None:
    """'topleft' -> ['top', 'left'], 'teddybear' -> ['teddy', 'bear']."""
    for cut in range(3, len(token) - 2):
        head, tail = token[:cut], token[cut:]
        if head in _LEXICON and tail in _LEXICON:
            return [head, tail]
    return None


_TOKEN_RE = re.compile(r"[a-z]+|[,.;!?]")


def tokenize(text: str, fuzzy_min_length: int = 4) -> list[_Word]:
    """Lowercase words and clause punctuation, each with its lexicon meaning."""
    text = text.lower().replace("\u2019", "'")
    text = re.sub(r"n't\b", " not", text)
    text = re.sub(r"'(s|re|ll|d|ve|m)\b", " ", text)
    words: list[_Word] = []
    for raw in _TOKEN_RE.findall(text.replace("-", " ")):
        parts = [raw]
        if raw not in _LEXICON and raw not in _PROTECTED and len(raw) >= 6:
            parts = _split_compound(raw) or parts
        for part in parts:
            category, value, canonical = _lookup(part, fuzzy_min_length)
            words.append(_Word(canonical, category, value))
    # "can you ..." is a request, not a can
    for i, word in enumerate(words[:-1]):
        if word.text == "can" and words[i + 1].text in {"you", "i", "we", "u"}:
            words[i] = _Word("can", None)
    return words


# --- parsing -------------------------------------------------------------------------


@dataclass(frozen=True)
class Term:
    """One piece of evidence about the target: an attribute and how much it counts."""

    kind: str  # color | type | shape | pose | size | height | isolated | box | corner |
    #            center | axis | relation
    value: object
    weight: float
    negated: bool = False
    landmark: tuple[Term, ...] = ()


@dataclass(frozen=True)
class ParsedInstruction:
    """One sentence read: evidence about the target and the box it goes to."""

    target: tuple[Term, ...]
    destination: dict[str, float] | None  # box code -> weight, None when no box is named
    words: tuple[str, ...] = ()


@dataclass
class _LocGroup:
    start: int
    end: int  # exclusive
    vert: str | None = None
    horiz: str | None = None
    has_bin: bool = False
    has_corner: bool = False
    has_center: bool = False
    inner: list[_LocGroup] = field(default_factory=list)  # "the top of <the box>"

    @property
    def box_level(self) -> bool:
        return (self.has_bin and (self.vert is not None or self.horiz is not None)) or (
            self.vert is not None and self.horiz is not None
        )

    def codes(self) -> dict[str, float]:
        rows = ["t", "b"] if self.vert is None else [self.vert[0]]
        cols = ["l", "r"] if self.horiz is None else [self.horiz[0]]
        share = 1.0 if len(rows) * len(cols) == 1 else 0.5
        return {r + c: share for r in rows for c in cols}


_W = {
    "color": 1.0, "color2": 0.6, "type": 1.0, "shape": 0.6, "pose": 0.5, "size": 0.6,
    "height": 0.5, "isolated": 0.8, "box": 1.0, "corner": 0.5, "center": 0.5, "axis": 0.7,
    "relation": 0.7,
}
_NEGATED_SCALE = 0.7


def _is_loc_core(words: list[_Word], i: int) -> bool:
    cat = words[i].category
    if cat in {"vert", "horiz", "center", "corner"}:
        return True
    if cat == "vert_weak":
        # "far left", "back right box": only next to another location word
        for j in (i - 1, i + 1):
            if 0 <= j < len(words) and words[j].category in {"horiz", "corner", "bin"}:
                return True
            if 0 <= j < len(words) and words[j].text == "box":
                return True
    return False


def _relation_ahead(words: list[_Word], i: int) -> bool:
    """'left of the teddy', 'left side of the duck': a relation, not a place in a box."""
    j = i + 1
    while j < len(words) and words[j].category == "locnoun":
        j += 1
    if j >= len(words) or words[j].text != "of":
        return False
    k = j + 1
    while k < len(words) and words[k].text in _DETERMINERS:
        k += 1
    if k >= len(words):
        return False
    if _is_loc_core(words, k) or words[k].text in _BIN_NOUNS:
        return False  # "... of the bottom right box", "... of the box"
    return words[k].text not in {"two", "three", "four", "them", "both", "all", "others",
                                 "rest", "pile", "bunch", "group", "lot"}


def _find_location_groups(words: list[_Word], used: list[bool]) -> list[_LocGroup]:
    groups: list[_LocGroup] = []
    n = len(words)
    i = 0
    while i < n:
        if used[i] or not _is_loc_core(words, i):
            i += 1
            continue
        group = _LocGroup(start=i, end=i)
        j = i
        while j < n:
            if used[j]:
                break
            w = words[j]
            if _is_loc_core(words, j) or w.category in {"locnoun", "bin"} or w.text in {
                "box", "very", "most", "more", "hand"
            } or (w.text in {"one", "ones"} and j > i):
                if not _absorb(group, w):
                    break
                j += 1
                group.end = j
                if w.text in {"one", "ones"}:
                    break  # "the lower one | on the right": two separate places
                continue
            if group.vert is not None and group.horiz is not None:
                break
            # connectors: "box at the bottom on the right", "left box at the bottom"
            k = j
            while k < n and words[k].text in {"the", "at", "on", "of"}:
                k += 1
            if k > j and k < n and not used[k] and (
                _is_loc_core(words, k) or (words[k].text in _BIN_NOUNS and "of" in
                                           {words[m].text for m in range(j, k)})
            ):
                if "of" in {words[m].text for m in range(j, k)}:
                    # "the top of <the bottom right box>": a place inside a box
                    rest = _LocGroup(start=k, end=k)
                    m = k
                    while m < n and not used[m] and (
                        _is_loc_core(words, m) or words[m].category in {"locnoun", "bin"}
                        or words[m].text in {"box", "one"}
                    ):
                        if not _absorb(rest, words[m]):
                            break
                        m += 1
                        rest.end = m
                    if rest.end > rest.start:
                        outer = rest
                        outer.start = group.start
                        outer.inner = [*group.inner, _LocGroup(
                            start=group.start, end=j, vert=group.vert, horiz=group.horiz,
                            has_corner=group.has_corner, has_center=group.has_center,
                        )]
                        group = outer
                        j = m
                        continue
                    break
                probe = _LocGroup(start=0, end=0, vert=group.vert, horiz=group.horiz)
                if not _absorb(probe, words[k]):
                    break  # "on the left in the top right box": two places
                j = k
                continue
            break
        # "the box at the bottom", "box on the bottom left": a bin noun just before
        k = group.start - 1
        while k >= 0 and words[k].text == "the":
            k -= 1
        if k >= 1 and words[k].text in {"at", "on"} and words[k - 1].text in _BIN_NOUNS:
            noun = k - 1
            before = words[noun - 1] if noun >= 1 else None
            if not used[noun] and (before is None or before.category is None
                                   or before.text in _DETERMINERS
                                   or before.text in _STRONG_DEST | _WEAK_DEST):
                group.start = noun
                group.has_bin = True
        for m in range(group.start, group.end):
            used[m] = True
        groups.append(group)
        i = group.end
    return groups


def _absorb(group: _LocGroup, word: _Word) -> bool:
    """Add one word to a location group; False when it contradicts what is there."""
    cat = word.category
    if cat in {"vert", "vert_weak"}:
        if group.vert is not None and group.vert != word.value:
            return False
        group.vert = word.value
    elif cat == "horiz":
        if group.horiz is not None and group.horiz != word.value:
            return False
        group.horiz = word.value
    elif cat == "corner":
        group.has_corner = True
    elif cat == "center":
        group.has_center = True
    elif cat == "bin" or word.text == "box":
        group.has_bin = True
    return True


def _place_terms(group: _LocGroup, negated: bool) -> list[Term]:
    """Terms a location group says about the target (not used for the destination)."""
    terms: list[Term] = []
    inner_groups = list(group.inner)
    if group.box_level:
        terms.append(Term("box", group.codes(), _W["box"], negated))
        if group.has_corner and not group.has_bin and group.vert and group.horiz:
            inner_groups.append(_LocGroup(0, 0, group.vert, group.horiz, has_corner=True))
    else:
        inner_groups.append(group)
    for inner in inner_groups:
        if inner.has_corner:
            direction = (inner.horiz, inner.vert) if inner.horiz and inner.vert else None
            terms.append(Term("corner", direction, _W["corner"], negated))
        elif inner.has_center and inner.vert is None and inner.horiz is None:
            terms.append(Term("center", None, _W["center"], negated))
        else:
            if inner.vert is not None:
                terms.append(Term("axis", ("y", inner.vert), _W["axis"],
                                  negated))
            if inner.horiz is not None:
                terms.append(Term("axis", ("x", inner.horiz), _W["axis"],
                                  negated))
    return terms


def _choose_destination(words: list[_Word], groups: list[_LocGroup]) -> _LocGroup | None:
    """The box the object goes to: usually the last box expression after the object."""
    first_place_verb = next((i for i, w in enumerate(words) if w.text in _PLACE_VERBS), None)
    strong: list[_LocGroup] = []
    weak: list[_LocGroup] = []
    for group in groups:
        if not group.box_level:
            continue
        k = group.start - 1
        while k >= 0 and words[k].text in {"the", "a", "that", "this", "one", "of"}:
            k -= 1
        marker = words[k].text if k >= 0 else ""
        before = words[k - 1].text if k >= 1 else ""
        if marker in _SOURCE_PREPS or before in {"out", "from"}:
            continue
        if marker in _STRONG_DEST and before not in {"next", "close", "closer", "near"}:
            strong.append(group)
        elif marker in _WEAK_DEST | {"", "it", "them"} and first_place_verb is not None and (
            first_place_verb < group.start
        ):
            weak.append(group)
    if strong:
        return strong[-1]
    last_box_level = [g for g in groups if g.box_level]
    if weak and last_box_level and weak[-1] is last_box_level[-1]:
        return weak[-1]
    return None


def _landmark_span(words: list[_Word], start: int, used: list[bool]) -> int:
    """End (exclusive) of the noun phrase naming a landmark that starts at `start`."""
    j = start
    seen_head = False
    while j < len(words):
        w = words[j]
        if used[j] or w.text in _BOUNDARIES or w.text in _NEGATIONS or w.category == "rel":
            break
        if w.text in _PLACE_VERBS or w.text in {"that", "which", "who", "please", "from"}:
            break
        if w.text == "and" and not (
            j >= 1 and j + 1 < len(words) and words[j - 1].category == "color"
            and words[j + 1].category == "color"
        ):
            break
        if w.text in _STRONG_DEST | _WEAK_DEST and j > start:
            break
        if _is_loc_core(words, j):
            break
        is_head = w.category == "type" or w.text in _GENERIC_NOUNS
        if seen_head and not is_head:
            break
        seen_head = seen_head or is_head
        j += 1
    return j


def _attribute_terms(words: list[_Word], idx: list[int], negated: bool,
                     for_landmark: bool = False) -> list[Term]:
    """Colour, type and adjective terms from the listed token positions."""
    terms: list[Term] = []
    colours: list[tuple[int, str]] = [(i, words[i].value) for i in idx
                                      if words[i].category == "color"]
    # "white and yellow": primary, then secondary
    pair_second: set[int] = set()
    for a, b in zip(colours, colours[1:], strict=False):
        between = {words[m].text for m in range(a[0] + 1, b[0])}
        if b[0] - a[0] <= 4 and between <= {"and", "with", "a", "an", "the", "some"}:
            pair_second.add(b[0])
    # "... with a red stripe", "red-striped": the band's colour is secondary
    for i, _ in colours:
        ahead = {words[m].text for m in range(i + 1, min(i + 3, len(words)))}
        if ahead & _BAND_NOUNS:
            pair_second.add(i)
    paired_first = {i for i, _ in colours if i not in pair_second} if pair_second else set()
    seen: set[tuple[str, object]] = set()
    for i in idx:
        w = words[i]
        key: tuple[str, object] | None = None
        term: Term | None = None
        if w.category == "color":
            role = "secondary" if i in pair_second else (
                "primary" if i in paired_first else "only")
            weight = _W["color2"] if role == "secondary" else _W["color"]
            term = Term("color", (w.value, role), weight, negated)
            key = ("color", w.value)
        elif w.category == "type":
            term = Term("type", w.value, _W["type"], negated)
            key = ("type", w.value)
        elif w.category in {"shape", "pose"}:
            term = Term(w.category, w.value, _W[w.category], negated)
            key = (w.category, w.value)
        elif w.category in {"size", "height"} and not for_landmark:
            term = Term(w.category, w.value, _W[w.category], negated)
            key = (w.category, w.value)
        elif w.category == "isolated" and not for_landmark:
            term = Term("isolated", None, _W["isolated"], negated)
            key = ("isolated", None)
        if term is not None and key not in seen:
            seen.add(key)
            terms.append(term)
    return terms


def parse_instruction(text: str, fuzzy_min_length: int = 4) -> ParsedInstruction:
    """Split a sentence into target evidence and the destination box it names (if any)."""
    words = tokenize(text, fuzzy_min_length)
    n = len(words)
    used = [False] * n
    # "by itself", "on its own", "all alone": isolation, not a relation to a landmark
    for i in range(n - 1):
        if words[i].text in {"by", "on"} and words[i + 1].text in {"itself", "its"}:
            words[i] = _Word(words[i].text, "isolated")
    # directional relations: "left of the teddy", "to the right of the can"
    relation_at: dict[int, tuple[str, int]] = {}  # position -> (kind, landmark start)
    for i, w in enumerate(words):
        if w.category in {"horiz", "vert", "vert_weak"} and _relation_ahead(words, i):
            kind = {"left": "left_of", "right": "right_of", "top": "above",
                    "bottom": "below"}[w.value]
            if w.text == "front":
                kind = "below"
            j = i + 1
            while words[j].text != "of":
                j += 1
            start = i - 1 if i >= 1 and words[i - 1].text in {"the", "to", "on", "in"} else i
            while start >= 1 and words[start - 1].text in {"to", "on", "in"}:
                start -= 1
            for m in range(start, j + 1):
                used[m] = True
            relation_at[start] = (kind, j + 1)
        elif w.category == "rel":
            if w.text == "with" and (
                not (i + 1 < n and words[i + 1].text in _DETERMINERS)
                or {x.text for x in words[i + 1:i + 5]} & _BAND_NOUNS
            ):
                continue
            j = i + 1
            while j < n and words[j].text in {"to", "of"}:
                j += 1
            # "closer to the bottom edge": a place in the box, not a landmark
            k = j
            while k < n and words[k].text in _DETERMINERS:
                k += 1
            if k < n and (_is_loc_core(words, k) or words[k].category == "isolated"):
                used[i] = True
                continue
            kind = w.value
            for m in range(i, j):
                used[m] = True
            relation_at[i] = (kind, j)
    # "on top of the book": a pile relation
    for i in range(n - 2):
        if words[i].text == "on" and words[i + 1].text == "top" and words[i + 2].text == "of":
            for m in range(i, i + 3):
                used[m] = True
            relation_at[i] = ("on_top_of", i + 3)
    landmarks: dict[int, tuple[str, list[int]]] = {}
    for pos, (kind, start) in sorted(relation_at.items()):
        k = start
        while k < n and words[k].text in _DETERMINERS:
            used[k] = True
            k += 1
        end = _landmark_span(words, k, used)
        landmarks[pos] = (kind, list(range(k, end)))
        for m in range(k, end):
            used[m] = True
    groups = _find_location_groups(words, used)
    destination = _choose_destination(words, groups)
    dest_codes = destination.codes() if destination is not None else None

    # walk the words outside the destination: clauses, negation, attributes, places
    terms: list[Term] = []
    dest_span = range(destination.start, destination.end) if destination else range(0)
    group_at = {g.start: g for g in groups if g is not destination}
    negated = False
    clause: list[int] = []
    seen_noun_in_negation = False

    def flush() -> None:
        terms.extend(_attribute_terms(words, clause, negated))
        clause.clear()

    i = 0
    while i < n:
        w = words[i]
        if i in dest_span:
            i = destination.end if destination else i + 1
            continue
        if w.text in _BOUNDARIES:
            flush()
            negated = False
            seen_noun_in_negation = False
        elif w.text in _NEGATIONS:
            flush()
            negated = True
            seen_noun_in_negation = False
        elif negated and seen_noun_in_negation and w.text in {"the", "a", "an"}:
            flush()  # "not the gray one the white one"
            negated = False
            seen_noun_in_negation = False
        if i in relation_at:
            kind, _ = relation_at[i]
            _, lm_idx = landmarks[i]
            lm_terms = tuple(_attribute_terms(words, lm_idx, False, for_landmark=True))
            if lm_terms:
                terms.append(Term("relation", kind, _W["relation"], negated, lm_terms))
        if i in group_at:
            terms.extend(_place_terms(group_at[i], negated))
            i = group_at[i].end
            continue
        if not used[i]:
            clause.append(i)
            if negated and (w.category == "type" or w.text in _GENERIC_NOUNS):
                seen_noun_in_negation = True
        i += 1
    flush()
    unique: list[Term] = []
    for term in terms:
        if term not in unique:
            unique.append(term)
    return ParsedInstruction(tuple(unique), dest_codes, tuple(w.text for w in words))


# --- image features ------------------------------------------------------------------


_PALETTE_ARRAY = np.array([PALETTE[c] for c in COLOR_NAMES])
# Shading: a face lit at an angle shows the palette colour times a factor in this range;
# faces toward a top light (most of what a top-down camera sees) are near the typical one.
_SHADE_MIN, _SHADE_MAX, _SHADE_TYPICAL = 0.55, 1.1, 0.9
_SHADE_PRIOR = 12.0  # Lab units per unit of log shading away from the typical factor
_COLOR_SIGMA = 9.0  # Lab units of the soft nearest-colour vote


def color_shares(pixels: np.ndarray) -> np.ndarray:
    """Fraction of pixels (N, 3 uint8 or float in [0, 1]) voting for each palette colour.

    Each pixel is compared with every palette colour scaled by the shading factor that
    fits it best, in Lab (lightness counted at 0.7), and votes softly for the closest.
    """
    if len(pixels) == 0:
        return np.full(len(COLOR_NAMES), 1.0 / len(COLOR_NAMES))
    return _color_votes(np.asarray(pixels, dtype=float).reshape(-1, 3)).mean(axis=0)


@dataclass
class ObjectFeatures:
    """What the image says about every detection (arrays of length n)."""

    colors: np.ndarray  # (n, 11) colour shares, COLOR_NAMES order
    cx: np.ndarray  # footprint centroid, pixels
    cy: np.ndarray
    quadrant: np.ndarray  # (n, 4) soft membership, BOX_CODES order
    box_u: np.ndarray  # position inside its box, [-0.5, 0.5], +u = image right
    box_v: np.ndarray  # +v = image top
    area: np.ndarray  # m^2, upper-surface footprint
    length: np.ndarray  # m, long side of the footprint
    width: np.ndarray  # m, short side
    height: np.ndarray  # m, relief above the floor around it
    thickness: np.ndarray  # m, relief less the tilt of its top face
    top_depth: np.ndarray  # m, closest part to the camera
    fill: np.ndarray  # footprint pixels (and what covers them) / minimum-area rectangle
    flatness: np.ndarray  # share of the visible surface on one plane
    metres_per_px: float
    likelihood: dict[str, np.ndarray] = field(default_factory=dict)


def _ramp(x: np.ndarray | float, lo: float, hi: float) -> np.ndarray:
    """0 at lo, 1 at hi, linear between (hi < lo gives a falling ramp)."""
    return np.clip((np.asarray(x, dtype=float) - lo) / (hi - lo), 0.0, 1.0)


def extract_features(frame: CameraFrame, detections: list[Detection],
                     box_pitch_m: float = 0.44, color_samples: int = 160) -> ObjectFeatures:
    """Measure colour, place and shape of every detection from rgb, depth and camera."""
    rgb = np.asarray(frame.rgb)
    height_px, width_px = rgb.shape[:2]
    depth = np.asarray(frame.depth, dtype=np.float32) if frame.depth is not None else None
    if depth is not None and depth.shape != (height_px, width_px):
        raise ValueError(
            f"lexical-baseline: depth is {depth.shape}, rgb is {rgb.shape[:2]}; "
            "they must have the same height and width"
        )
    valid = (np.isfinite(depth) & (depth > 0)) if depth is not None else None
    proj = np.asarray(frame.camera.projection_matrix, dtype=float).reshape(4, 4, order="F")
    if depth is not None and valid is not None and valid.any():
        floor_depth = _quantile(depth[::4, ::4][valid[::4, ::4]], 0.75)
    else:
        floor_depth = 1.0
    m_per_px_x = 2.0 * floor_depth / (width_px * abs(proj[0, 0]))
    m_per_px_y = 2.0 * floor_depth / (height_px * abs(proj[1, 1]))
    m_per_px = math.sqrt(m_per_px_x * m_per_px_y)
    scene = None if depth is None or valid is None else _DepthScene(depth, valid, m_per_px)

    n = len(detections)
    feats = ObjectFeatures(
        colors=np.zeros((n, len(COLOR_NAMES))), cx=np.zeros(n), cy=np.zeros(n),
        quadrant=np.zeros((n, 4)), box_u=np.zeros(n), box_v=np.zeros(n), area=np.zeros(n),
        length=np.zeros(n), width=np.zeros(n), height=np.zeros(n), thickness=np.zeros(n),
        top_depth=np.zeros(n),
        fill=np.zeros(n), flatness=np.zeros(n), metres_per_px=m_per_px,
    )
    samples: list[np.ndarray] = []
    for i, det in enumerate(detections):
        x0 = int(max(0, math.floor(det.box.x)))
        y0 = int(max(0, math.floor(det.box.y)))
        x1 = int(min(width_px, math.ceil(det.box.x + det.box.w)))
        y1 = int(min(height_px, math.ceil(det.box.y + det.box.h)))
        if x1 - x0 < 1 or y1 - y0 < 1:
            cx, cy = det.box.center
            feats.cx[i], feats.cy[i] = cx, cy
            samples.append(np.zeros((0, 3)))
            continue
        mask, top, relief = (None, 0.0, 0.0) if scene is None else scene.foreground(
            x0, y0, x1, y1)
        if mask is None:  # no depth relief: the middle of the box stands for the object
            mask = _central_ellipse(y1 - y0, x1 - x0)
        pix = rgb[y0:y1, x0:x1][mask]
        if len(pix) > color_samples:
            pix = pix[:: len(pix) // color_samples][:color_samples]
        samples.append(pix)
        # footprint: the cut lines inside one object (a band's edges) are no gaps in it
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, _KERNEL3) > 0
        ys, xs = np.nonzero(mask)
        feats.cx[i] = x0 + xs.mean() if len(xs) else det.box.center[0]
        feats.cy[i] = y0 + ys.mean() if len(ys) else det.box.center[1]
        feats.height[i] = relief
        feats.thickness[i] = relief
        feats.top_depth[i] = top
        scale = m_per_px * (top / floor_depth if top > 0 else 1.0)
        count = len(xs)
        feats.area[i] = count * scale * scale
        crop_depth = depth[y0:y1, x0:x1] if depth is not None else None
        if count >= 5:
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            points = np.concatenate(contours).reshape(-1, 2)
            rect = cv2.minAreaRect(points)
            rw, rh = rect[1][0] + 1.0, rect[1][1] + 1.0  # pixel centres -> pixel edges
            feats.length[i] = max(rw, rh) * scale
            feats.width[i] = min(rw, rh) * scale
            covered = count
            if crop_depth is not None and relief > 0:
                # whatever lies on top of the object hides part of it, it is no notch
                inside_rect = np.zeros(mask.shape, np.uint8)
                cv2.fillPoly(inside_rect, [np.round(cv2.boxPoints(rect)).astype(np.int32)], 1)
                occluder = (inside_rect > 0) & ~mask & (crop_depth < top - _MIN_RELIEF_M)
                covered += int(occluder.sum())
            feats.fill[i] = min(1.0, covered / (rw * rh))
        else:
            feats.length[i] = max(det.box.w, det.box.h) * scale
            feats.width[i] = min(det.box.w, det.box.h) * scale
            feats.fill[i] = 0.9
        feats.flatness[i] = 1.0
        if crop_depth is not None and relief > 0 and count >= 8:
            size = min(relief, feats.width[i]) if feats.width[i] > 0 else relief
            planar, span = _planarity(xs, ys, crop_depth[ys, xs], max(0.003, 0.05 * size))
            feats.flatness[i] = planar
            feats.thickness[i] = max(relief - span, 0.25 * relief)

    # colour of all detections in one vectorised pass
    if n:
        lengths = [len(s) for s in samples]
        allpix = np.concatenate([s.reshape(-1, 3) for s in samples]).astype(float)
        if len(allpix):
            votes = _color_votes(allpix)
            offsets = np.cumsum([0, *lengths])
            for i in range(n):
                if lengths[i]:
                    feats.colors[i] = votes[offsets[i]:offsets[i + 1]].mean(axis=0)
                else:
                    feats.colors[i] = 1.0 / len(COLOR_NAMES)
        else:
            feats.colors[:] = 1.0 / len(COLOR_NAMES)

    # which box, and where in it: boxes are the image quadrants around the image centre
    centre_x, centre_y = (width_px - 1) / 2.0, (height_px - 1) / 2.0
    soft_px = 3.0
    right = 1.0 / (1.0 + np.exp(-(feats.cx - centre_x) / soft_px))
    lower = 1.0 / (1.0 + np.exp(-(feats.cy - centre_y) / soft_px))
    feats.quadrant = np.stack([(1 - lower) * (1 - right), (1 - lower) * right,
                               lower * (1 - right), lower * right], axis=1)
    pitch_x = box_pitch_m / m_per_px_x
    pitch_y = box_pitch_m / m_per_px_y
    box_cx = centre_x + np.where(feats.cx >= centre_x, 0.5, -0.5) * pitch_x
    box_cy = centre_y + np.where(feats.cy >= centre_y, 0.5, -0.5) * pitch_y
    feats.box_u = np.clip((feats.cx - box_cx) / pitch_x, -0.5, 0.5)
    feats.box_v = np.clip(-(feats.cy - box_cy) / pitch_y, -0.5, 0.5)
    feats.likelihood = _shape_likelihoods(feats)
    return feats


def _color_votes(pixels: np.ndarray) -> np.ndarray:
    """Per-pixel soft votes (N, 11); see color_shares."""
    x = (pixels / 255.0 if pixels.max() > 1.0 else pixels).astype(np.float32)
    pal = _PALETTE_ARRAY
    k = np.clip((x @ pal.T) / np.sum(pal * pal, axis=1), _SHADE_MIN, _SHADE_MAX)
    # Lab of every shaded palette colour comes from a table; only the pixels are converted
    step = np.rint((k - _SHADE_MIN) / (_SHADE_MAX - _SHADE_MIN) * (_SHADE_STEPS - 1))
    fitted_lab = _SHADED_LAB[np.arange(len(pal))[None, :], step.astype(int)]  # (N, C, 3)
    pixel_lab = cv2.cvtColor(x.reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 1, 3)
    diff = fitted_lab - pixel_lab
    d2 = 0.49 * diff[..., 0] ** 2 + diff[..., 1] ** 2 + diff[..., 2] ** 2
    d2 = d2 + _SHADED_PENALTY[step.astype(int)]
    logits = -(d2 - d2.min(axis=1, keepdims=True)) / (2.0 * _COLOR_SIGMA**2)
    votes = np.exp(logits)
    return votes / votes.sum(axis=1, keepdims=True)


_SHADE_STEPS = 48
_SHADES = np.linspace(_SHADE_MIN, _SHADE_MAX, _SHADE_STEPS)
_SHADED_LAB = cv2.cvtColor(
    np.clip(_PALETTE_ARRAY[:, None, :] * _SHADES[None, :, None], 0.0, 1.0).astype(np.float32),
    cv2.COLOR_RGB2Lab,
)  # (C, steps, 3)
_SHADED_PENALTY = (_SHADE_PRIOR * np.log(_SHADES / _SHADE_TYPICAL)) ** 2


def _quantile(values: np.ndarray, q: float) -> float:
    """A quantile in [0, 1] of a 1-d array, from at most ~2000 evenly spaced samples."""
    values = values.ravel()
    if len(values) > 2000:
        values = values[:: len(values) // 1000]
    index = int(round(q * (len(values) - 1)))
    return float(np.partition(values, index)[index])


class _DepthScene:
    """The frame's depth cut into surface pieces once, for every detection to use.

    Raised pixels (closer than the box floor) are cut at depth steps and steep slopes
    (side faces, which in perspective join touching objects smoothly); what remains are
    pieces of top surfaces, labelled once per frame.
    """

    def __init__(self, depth: np.ndarray, valid: np.ndarray, m_per_px: float) -> None:
        far = _quantile(depth[::2, ::2][valid[::2, ::2]], 0.9) if valid.any() else 1.0
        deep = depth[::2, ::2][valid[::2, ::2] & (depth[::2, ::2] > far - 0.015)]
        self.floor = _quantile(deep, 0.5) if len(deep) else far  # the box floor, not the
        # table seen past a wall
        self.depth = depth if valid.all() else np.where(valid, depth, np.float32(self.floor))
        self.valid = valid
        steep = _STEEP_SLOPE * m_per_px
        d = np.ascontiguousarray(self.depth, dtype=np.float32)
        dy = cv2.absdiff(d[1:], d[:-1]) > steep
        dx = cv2.absdiff(d[:, 1:], d[:, :-1]) > steep
        cut = np.zeros(depth.shape, dtype=bool)
        cut[1:] = dy
        cut[:-1] |= dy
        cut[:, 1:] |= dx
        cut[:, :-1] |= dx
        raised = valid & (self.depth < self.floor - _MIN_RELIEF_M)
        self.count, self.labels, stats, _ = cv2.connectedComponentsWithStats(
            (raised & ~cut).astype(np.uint8), 4)
        self.area = stats[:, cv2.CC_STAT_AREA].astype(float)
        self.cut = cut
        self.raised = raised

    def foreground(self, x0: int, y0: int, x1: int, y1: int
                   ) -> tuple[np.ndarray | None, float, float]:
        """Object pixels of a detection box: the pieces of surface that belong to it.

        A tight box holds all of its object but only part of a neighbour, so the pieces
        lying (almost) wholly inside are kept. Returns (mask in crop coordinates or None
        when depth shows nothing there, top depth, relief in metres); without its side
        faces the mask is the object's footprint as seen from above.
        """
        h, w = y1 - y0, x1 - x0
        rows, cols = self.depth.shape
        margin = max(6, int(0.2 * max(h, w)))
        wy0, wy1 = max(0, y0 - margin), min(rows, y1 + margin)
        wx0, wx1 = max(0, x0 - margin), min(cols, x1 + margin)
        labels = self.labels[wy0:wy1, wx0:wx1]
        window = self.depth[wy0:wy1, wx0:wx1]
        inside_labels = labels[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0]
        inside = np.bincount(inside_labels.ravel(), minlength=self.count).astype(float)
        keep = (inside / np.maximum(self.area, 1.0) >= 0.8) & (inside >= 3)
        keep[0] = False
        if inside[keep].sum() < 0.15 * h * w and self.count > 1:
            # nothing lies wholly inside (merged with a neighbour at equal height):
            # keep the piece that covers most of the box
            keep[1 + int(np.argmax(inside[1:]))] = True
        if inside[keep].sum() < max(4.0, 0.03 * h * w):
            return None, 0.0, 0.0
        # a tight box is touched on all four sides by its own object, not by an occluder
        sides = np.zeros(self.count)
        for edge in (inside_labels[:2], inside_labels[-2:], inside_labels[:, :2],
                     inside_labels[:, -2:]):
            sides += np.bincount(edge.ravel(), minlength=self.count) > 0
        primary = int(np.argmax(np.where(keep, inside / (h * w) + 0.25 * sides, -1.0)))
        # other pieces inside the box join the anchor when they are part of the same raised
        # blob and do not lie on top of it (something resting on it is another object)
        primary_mask = labels == primary
        primary_top = _quantile(window[primary_mask], 0.03)
        joined = np.zeros(self.count, dtype=bool)
        joined[primary] = True
        others = [label for label in np.flatnonzero(keep) if label != primary
                  # fragments are more likely bits of a touching neighbour than of this
                  and self.area[label] >= 0.08 * self.area[primary]]
        if others:
            # pieces of one lumpy object (a teddy's head, arms, belly) share a raised blob
            _, blobs = cv2.connectedComponents(
                self.raised[wy0:wy1, wx0:wx1].astype(np.uint8), connectivity=8)
            primary_blob = blobs[primary_mask][0]
            for label in others:
                piece = labels == label
                if blobs[piece][0] == primary_blob:
                    joined[label] = _quantile(window[piece], 0.5) >= primary_top - _DEPTH_STEP_M
        mask_window = joined[labels]
        crop = window[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0]
        mask = mask_window[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0]
        if not mask.any():
            return None, 0.0, 0.0
        top = _quantile(crop[mask], 0.03)
        # what it stands on: the far end of the surroundings just outside it
        grow = max(2, int(0.12 * max(h, w)))
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (4 * grow + 1, 4 * grow + 1))
        ring = cv2.dilate(mask_window.astype(np.uint8), kernel) > 0
        # side faces are not what it stands on
        ring &= ~mask_window & self.valid[wy0:wy1, wx0:wx1] & ~self.cut[wy0:wy1, wx0:wx1]
        ring_depth = window[ring]
        ring_depth = ring_depth[ring_depth > top + _MIN_RELIEF_M]
        base = _quantile(ring_depth, 0.75) if len(ring_depth) >= 4 else self.floor
        relief = max(0.0, min(base, self.floor) - top)
        return mask, top, relief


def _planarity(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, tol: float
               ) -> tuple[float, float]:
    """Share of surface points within tol of their best-fit plane, and the plane's depth span.

    Box faces are planes even when tilted; balls, lying cans and toys are not.
    """
    if len(z) > 300:
        pick = slice(None, None, len(z) // 150)
        xs, ys, z = xs[pick], ys[pick], z[pick]
    design = np.stack([xs, ys, np.ones(len(xs))], axis=1).astype(float)
    normal = design.T @ design
    try:
        coef = np.linalg.solve(normal, design.T @ z.astype(float))
    except np.linalg.LinAlgError:  # all points on one line: no plane to speak of
        return 1.0, 0.0
    fitted = design @ coef
    planar = float(np.mean(np.abs(z - fitted) <= tol))
    span = _quantile(fitted, 0.95) - _quantile(fitted, 0.05)
    return planar, span


_DEPTH_STEP_M = 0.012  # a jump between neighbouring pixels that only an object edge makes
_STEEP_SLOPE = 1.7  # depth change per pixel width above which a surface is a side face
_MIN_RELIEF_M = 0.004  # closer than the floor by this much counts as an object
_KERNEL3 = np.ones((3, 3), np.uint8)
_KERNEL5 = np.ones((5, 5), np.uint8)


def _central_ellipse(h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return ((yy - (h - 1) / 2) / max(h / 2.5, 0.5)) ** 2 + (
        (xx - (w - 1) / 2) / max(w / 2.5, 0.5)) ** 2 <= 1.0


def _shape_likelihoods(f: ObjectFeatures) -> dict[str, np.ndarray]:
    """Soft [0, 1] beliefs that each detection is a sphere, cylinder, cuboid, irregular."""
    width = np.maximum(f.width, 1e-4)
    aspect = np.maximum(f.length, 1e-4) / width
    tall_ratio = f.thickness / width
    roundish = _ramp(aspect, 1.4, 1.15)
    disc_fill = 1.0 - _ramp(np.abs(f.fill - 0.785), 0.06, 0.14)  # a disc fills pi/4
    rect_fill = _ramp(f.fill, 0.84, 0.9)
    flat_top = _ramp(f.flatness, 0.7, 0.9)
    curved_top = _ramp(f.flatness, 0.75, 0.55)
    sphere = roundish * disc_fill * curved_top * _ramp(tall_ratio, 0.7, 0.95)
    cylinder_up = roundish * disc_fill * flat_top * _ramp(tall_ratio, 0.25, 0.5)
    # a can on its side: a long rectangle, curved across, as thick as it is wide
    cylinder_lying = (_ramp(aspect, 1.3, 1.8) * rect_fill * _ramp(f.flatness, 0.95, 0.8)
                      * _ramp(tall_ratio, 0.85, 1.0))
    cylinder = np.maximum(cylinder_up, cylinder_lying)
    cuboid = rect_fill * flat_top
    irregular = np.clip(1.0 - np.maximum.reduce([sphere, cylinder, cuboid]), 0.0, 1.0)
    # lumpy things fill little of their bounding rectangle
    irregular = np.maximum(irregular * _ramp(f.fill, 0.9, 0.75), _ramp(f.fill, 0.72, 0.6))
    long_ = _ramp(aspect, 1.4, 2.4)
    flat = _ramp(tall_ratio, 0.45, 0.25)
    square = _ramp(aspect, 1.4, 1.12) * rect_fill
    cube = cuboid * square * _ramp(np.abs(np.log(np.maximum(tall_ratio, 1e-3))), 0.45, 0.2)
    upright = _ramp(f.thickness / np.maximum(f.length, 1e-4), 0.7, 1.05)
    return {
        "sphere": sphere, "cylinder": cylinder, "cuboid": cuboid, "irregular": irregular,
        "round": roundish * disc_fill, "long": long_, "flat": flat, "square": square,
        "rectangular": rect_fill, "cube": cube, "upright": upright, "lying": 1.0 - upright,
    }


# --- scoring -------------------------------------------------------------------------

_TYPE_LIKELIHOOD = {
    "cylinder": lambda L: L["cylinder"],
    "sphere": lambda L: L["sphere"],
    "soccerball": lambda L: L["sphere"],
    "cuboid": lambda L: L["cuboid"],
    "book": lambda L: L["cuboid"] * (0.4 + 0.6 * L["flat"]),
    "cube": lambda L: L["cube"],
    "tissue": lambda L: L["cuboid"] * (1.0 - 0.6 * L["flat"]),
    "domino": lambda L: L["cuboid"] * (0.5 + 0.5 * L["long"]),
    "jenga": lambda L: L["cuboid"] * (0.4 + 0.6 * L["long"]),
    "lego": lambda L: np.maximum(L["cuboid"], 0.8 * L["irregular"]),  # studs look lumpy
    "duck": lambda L: L["irregular"],
    "teddy": lambda L: L["irregular"],
    "animal": lambda L: L["irregular"],
    # a mug is a cup with a handle; on its side it looks like a block from above
    "mug": lambda L: np.maximum.reduce([L["cylinder"], L["irregular"], 0.7 * L["cuboid"]]),
}


def _agree_color(f: ObjectFeatures, colour: str, role: str) -> np.ndarray:
    share = f.colors[:, COLOR_NAMES.index(colour)]
    if role == "secondary":
        return 2.0 * _ramp(share, 0.02, 0.15) - 1.0
    if role == "primary":
        return 2.0 * _ramp(share, 0.05, 0.4) - 1.0
    return 2.0 * _ramp(share, 0.05, 0.45) - 1.0


def _gaps(f: ObjectFeatures) -> np.ndarray:
    """(n, n) metres between footprints (centre distance minus radii), inf on the diagonal."""
    px = np.stack([f.cx, f.cy], axis=1)
    dist = np.linalg.norm(px[:, None, :] - px[None, :, :], axis=2) * f.metres_per_px
    radius = np.sqrt(np.maximum(f.area, 0.0) / math.pi)
    gap = np.maximum(0.0, dist - radius[:, None] - radius[None, :])
    np.fill_diagonal(gap, np.inf)
    return gap


def _agree_isolated(f: ObjectFeatures, gaps: np.ndarray) -> np.ndarray:
    box = np.argmax(f.quadrant, axis=1)
    n = len(box)
    alone = np.array([0.0 if np.any((box == box[i]) & (np.arange(n) != i)) else 1.0
                      for i in range(n)])
    nearest = gaps.min(axis=1) if n > 1 else np.full(n, np.inf)
    return 2.0 * np.maximum(alone, _ramp(nearest, 0.03, 0.12)) - 1.0


def _agree_relation(f: ObjectFeatures, kind: str, landmark: np.ndarray,
                    gaps: np.ndarray) -> np.ndarray:
    n = len(landmark)
    if n < 2:
        return np.zeros(n)
    weight = _ramp(landmark, landmark.max() - 0.25, landmark.max())
    dx = f.cx[:, None] - f.cx[None, :]  # target minus landmark, pixels (+ = right)
    dy = f.cy[:, None] - f.cy[None, :]  # + = lower in the image
    dist = np.hypot(dx, dy) + 1e-6
    if kind == "near":
        prox = np.exp(-((gaps / 0.07) ** 2))
    elif kind in {"left_of", "right_of", "above", "below"}:
        along = {"left_of": -dx, "right_of": dx, "above": -dy, "below": dy}[kind] / dist
        prox = np.exp(-((gaps / 0.15) ** 2)) * np.clip(along, 0.0, 1.0) ** 0.5
    else:  # on_top_of / under: overlapping footprints, one closer to the camera
        closer = f.top_depth[:, None] < f.top_depth[None, :] - 0.01
        prox = np.exp(-((gaps / 0.02) ** 2)) * (closer if kind == "on_top_of" else closer.T)
    prox = np.where(np.isfinite(gaps), prox, 0.0)
    support = (prox * weight[None, :]).max(axis=1)
    agree = 2.0 * support - 1.0
    return np.minimum(agree, 1.0 - 2.0 * weight)  # the landmark is not the target


def _agree_comparative(values: np.ndarray, members: np.ndarray) -> np.ndarray:
    """+1 for the member with the largest value, -1 for the smallest and non-members."""
    agree = np.full(len(values), -1.0)
    idx = np.flatnonzero(members)
    if len(idx) == 1:
        agree[idx] = 1.0
    elif len(idx) > 1:
        order = np.argsort(np.argsort(values[idx], kind="stable"), kind="stable")
        agree[idx] = -1.0 + 2.0 * order / (len(idx) - 1)
    return agree


def _absolute_agreement(term: Term, f: ObjectFeatures, gaps: np.ndarray) -> np.ndarray | None:
    L = f.likelihood
    if term.kind == "color":
        colour, role = term.value  # type: ignore[misc]
        return _agree_color(f, colour, role)
    # shape is read less reliably than colour, so it never counts fully for or against
    if term.kind == "type":
        return _SHAPE_TRUST * (2.0 * _TYPE_LIKELIHOOD[str(term.value)](L) - 1.0)
    if term.kind in {"shape", "pose"}:
        return _SHAPE_TRUST * (2.0 * L[str(term.value)] - 1.0)
    if term.kind == "box":
        member = sum(w * f.quadrant[:, BOX_CODES.index(c)]
                     for c, w in term.value.items())  # type: ignore[union-attr]
        return 2.0 * np.clip(member, 0.0, 1.0) - 1.0
    if term.kind == "corner":
        if term.value is None:
            return 2.0 * _ramp(np.minimum(np.abs(f.box_u), np.abs(f.box_v)), 0.12, 0.32) - 1.0
        horiz, vert = term.value  # type: ignore[misc]
        toward = (f.box_u * (1 if horiz == "right" else -1)
                  + f.box_v * (1 if vert == "top" else -1)) / 2.0
        return 2.0 * _ramp(toward, 0.0, 0.3) - 1.0
    if term.kind == "center":
        return 1.0 - 2.0 * _ramp(np.maximum(np.abs(f.box_u), np.abs(f.box_v)), 0.1, 0.35)
    if term.kind == "isolated":
        return _agree_isolated(f, gaps)
    if term.kind == "relation":
        landmark = _score_terms(list(term.landmark), f, gaps, prior=None)
        return _agree_relation(f, str(term.value), landmark, gaps)
    return None


def _comparative_values(term: Term, f: ObjectFeatures) -> np.ndarray:
    """Values whose largest member best fits a comparative term."""
    if term.kind == "size":
        # thickness, not relief: a small thing lying on a big one is still small
        volume = np.log(np.maximum(f.area, 1e-6) * np.maximum(f.thickness, 0.005))
        return volume if term.value == "big" else -volume
    if term.kind == "height":
        return f.height if term.value == "tall" else -f.height
    axis, side = term.value  # type: ignore[misc]
    if axis == "x":
        return f.cx if side == "right" else -f.cx
    return -f.cy if side == "top" else f.cy


_COMPARATIVE_KINDS = frozenset({"size", "height", "axis"})
_SHAPE_TRUST = 0.7


def _score_terms(terms: list[Term], f: ObjectFeatures, gaps: np.ndarray,
                 prior: np.ndarray | None, margin: float = 0.25) -> np.ndarray:
    """Weighted mean agreement of the terms; comparatives rank among the front-runners."""
    n = len(f.cx)
    total = sum(t.weight for t in terms)
    if n == 0 or total <= 0:
        return np.zeros(n)
    score = np.zeros(n)
    for term in terms:
        if term.kind in _COMPARATIVE_KINDS:
            continue
        agree = _absolute_agreement(term, f, gaps)
        if agree is not None:
            score += (-_NEGATED_SCALE if term.negated else 1.0) * term.weight * agree
    score /= total
    comparatives = [t for t in terms if t.kind in _COMPARATIVE_KINDS]
    if comparatives:
        standing = score + (prior if prior is not None else 0.0)
        members = standing >= standing.max() - margin
        extra = np.zeros(n)
        for term in comparatives:
            agree = _agree_comparative(_comparative_values(term, f), members)
            extra += (-_NEGATED_SCALE if term.negated else 1.0) * term.weight * agree
        score = score + extra / total
    return np.clip(score, -1.0, 1.0)


# --- the plugin ----------------------------------------------------------------------

_OPTION_DEFAULTS: dict[str, object] = {
    "box_pitch_m": 0.44,  # distance between neighbouring box centres (inside + wall)
    "fuzzy_min_length": 4,  # shortest word a one-letter misspelling is corrected for
    "comparative_margin": 0.25,  # how close to the best a candidate must be to be compared
    "color_samples": 160,  # pixels per detection voting for a colour
}


class LexicalGrounder:
    """Scores detections and boxes by matching the words of an instruction to pixels."""

    name = "lexical-baseline"
    kind = "grounder"

    def __init__(self, options: dict | None = None) -> None:
        options = dict(options or {})
        reject_unknown("grounder 'lexical-baseline'", options, _OPTION_DEFAULTS)
        merged = {**_OPTION_DEFAULTS, **options}
        for key, default in _OPTION_DEFAULTS.items():
            value = merged[key]
            kind = int if isinstance(default, int) else int | float
            what = "a positive whole number" if kind is int else "a positive number"
            if isinstance(value, bool) or not isinstance(value, kind) or value <= 0:
                raise ValueError(
                    f"grounder 'lexical-baseline': option {key} must be {what} "
                    f"(default {default}), got {value!r}"
                )
        self.box_pitch_m = float(merged["box_pitch_m"])  # type: ignore[arg-type]
        self.fuzzy_min_length = int(merged["fuzzy_min_length"])  # type: ignore[call-overload]
        self.comparative_margin = float(merged["comparative_margin"])  # type: ignore[arg-type]
        self.color_samples = int(merged["color_samples"])  # type: ignore[call-overload]

    def parse(self, sentence: str) -> ParsedInstruction:
        """What the grounder reads in one sentence: target terms and destination."""
        return parse_instruction(sentence, self.fuzzy_min_length)

    @hookimpl
    def grounder_ground(self, sentences: list[str], frame: CameraFrame,
                        detections: list[Detection]) -> Grounding:
        if isinstance(sentences, str):
            sentences = [sentences]
        feats = extract_features(frame, list(detections), self.box_pitch_m,
                                 self.color_samples)
        gaps = _gaps(feats)
        objects = np.zeros(len(detections))
        boxes = dict.fromkeys(BOX_CODES, 0.0)
        for sentence in sentences:
            parsed = self.parse(sentence)
            objects = objects + _score_terms(list(parsed.target), feats, gaps, prior=objects,
                                             margin=self.comparative_margin)
            if parsed.destination:
                for code, weight in parsed.destination.items():
                    boxes[code] += weight
        return Grounding(
            object_scores=tuple(float(s) for s in objects),
            destination_scores={code: float(v) for code, v in boxes.items()},
        )


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(LexicalGrounder)
