"""Rewrite scenario files' instructions in words or a manner the generator never uses.

    python bench/restyle.py SCENARIO... --out out/restyled
    python bench/restyle.py SCENARIO... --out out/spoken --style spoken
    python bench/restyle.py SCENARIO... --out out/digits --style digits
    python bench/restyle.py SCENARIO... --out out/terse --style terse
    saypick eval out/restyled --json out/eval-restyled.json

People name things in ways no generator lists: "the crimson one", "the plushie", "the
orb". The `synonyms` style (the default) replaces every colour word and most object
nouns of each instruction and answer, as whole words, by a synonym the generator's
vocabulary lacks (the table below). People also speak the way no one writes: the
`spoken` style puts hesitations ("uh", "um", "you know,", "like") before about one word
in six and says about one word in sixteen twice ("the the"), seeded, so the same files
give the same rewording. The `digits` style writes ordinals in digits ("the 2nd can
from the left"), which the generator spells out, and the `terse` style writes each
instruction as a note ("red can, in top right box": no request, verb or articles).
Either way the files are written again under --out with the same scenes and ground
truth; comparing a grounder on the original and rewritten files shows how much it
depends on the generator's words and manner.
"""

from __future__ import annotations

import argparse
import random
import re
import sys
import zlib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.errors import SaypickError  # noqa: E402
from orchestrator.evaluation import load_scenarios, scenario_files  # noqa: E402

SYNONYMS = {
    # colours
    "red": "crimson", "reddish": "crimson", "blue": "navy", "bluish": "navy",
    "green": "emerald", "greenish": "emerald", "yellow": "golden", "pink": "rose",
    "pinkish": "rose", "brown": "chocolate", "brownish": "chocolate", "white": "ivory",
    "black": "jet", "gray": "slate", "grey": "slate", "purple": "plum",
    # objects (never the destination's words: box, bin, tray, crate, basket, container)
    "ball": "orb", "teddy": "plushie", "duck": "duckie",
    "mug": "tumbler", "book": "novel", "carton": "parcel", "sponge": "loofah",
    "towel": "flannel", "phone": "cellphone", "cube": "dice", "lego": "duplo",
    "thing": "doohickey", "object": "gizmo", "item": "gizmo", "toy": "plaything",
}
_WORD = re.compile(r"\b(" + "|".join(sorted(SYNONYMS, key=len, reverse=True)) + r")\b",
                   re.IGNORECASE)


FILLERS = ("uh", "um", "uh,", "um,", "er", "like", "you know,", "hmm")
FILLER_SHARE = 0.18  # of the words after the first: a hesitation before it
REPEAT_SHARE = 0.06  # of the words: said twice


def restyle(text: str) -> str:
    return _WORD.sub(lambda m: SYNONYMS[m.group(1).lower()], text)


DIGITS = {"first": "1st", "second": "2nd", "third": "3rd", "fourth": "4th", "fifth": "5th"}
_ORDINAL = re.compile(r"\b(" + "|".join(DIGITS) + r")\b", re.IGNORECASE)


def in_digits(text: str) -> str:
    """Ordinals written as people often type them: "the second can" -> "the 2nd can"."""
    return _ORDINAL.sub(lambda m: DIGITS[m.group(1).lower()], text)


VERBS = ("pick up", "grab", "take", "move", "put", "bring", "place", "get", "drop", "toss",
         "throw", "set", "stick", "shift", "transfer", "carry", "lift", "pack", "stash",
         "lay", "chuck", "relocate", "dump", "deposit", "leave")
_OPENER = re.compile(
    r"^\W*((please|could you|can you|would you|hey|robot|now|okay|ok|i want you to|"
    r"i need you to|go ahead and)\W+)*(" + "|".join(VERBS) + r")\s+", re.IGNORECASE)
_AND_VERB = re.compile(r"\band\s+(" + "|".join(VERBS) + r")\b", re.IGNORECASE)
_SMALL_WORDS = re.compile(r"\b(the|a|an|it|please)\b\s*", re.IGNORECASE)


def telegraph(text: str) -> str:
    """The sentence as a note: "pick up the red can and put it in the top box" -> "red
    can, in top box" (no request, no verb, no articles)."""
    note = _AND_VERB.sub(",", _OPENER.sub("", text.strip()))
    note = _SMALL_WORDS.sub("", note)
    return re.sub(r"\s+([,.!?])", r"\1", re.sub(r"\s+", " ", note)).strip(" .,!?") or text


def speak(text: str, seed: int = 0) -> str:
    """The sentence as someone might say it, hesitations and repeats included; the same
    text and seed give the same rewording."""
    rng = random.Random(zlib.crc32(f"{seed}:{text}".encode()))
    out: list[str] = []
    for i, word in enumerate(text.split()):
        if i > 0 and rng.random() < FILLER_SHARE:
            out.append(rng.choice(FILLERS))
        out.append(word)
        if rng.random() < REPEAT_SHARE:
            out.append(word)
    return " ".join(out)


STYLES = {"synonyms": restyle, "spoken": speak, "digits": in_digits, "terse": telegraph}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", nargs="+", help="scenario files or folders of them")
    parser.add_argument("--out", required=True, help="folder for the rewritten files")
    parser.add_argument("--style", choices=sorted(STYLES), default="synonyms",
                        help="synonyms: words the generator never uses (default); "
                             "spoken: hesitations and repeated words; digits: ordinals "
                             "in digits (2nd); terse: no request, verb or articles")
    args = parser.parse_args(argv)
    rewrite = STYLES[args.style]
    try:
        files = scenario_files(args.scenarios)
        load_scenarios(files)  # every file valid before any is rewritten
    except SaypickError as exc:
        print(f"restyle: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    changed = total = 0
    for path in files:
        data = yaml.safe_load(path.read_text())
        for instruction in data.get("instructions", []):
            new = rewrite(instruction["text"])
            changed += new != instruction["text"]
            total += 1
            instruction["text"] = new
            if instruction.get("answers"):
                instruction["answers"] = [rewrite(a) for a in instruction["answers"]]
        (out / path.name).write_text(yaml.safe_dump(data, sort_keys=False))
    print(f"restyle ({args.style}): {len(files)} files, {changed} of {total} instructions "
          f"reworded, written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
