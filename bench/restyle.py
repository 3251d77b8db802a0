"""Rewrite scenario files' instructions in words the instruction generator never uses.

    python bench/restyle.py SCENARIO... --out out/restyled
    saypick eval out/restyled --json out/eval-restyled.json

People name things in ways no generator lists: "the crimson one", "the plushie", "the
orb". This replaces every colour word and most object nouns of each instruction and
answer, as whole words, by a synonym the generator's vocabulary lacks (the table below),
and writes the files again under --out with the same scenes and ground truth. Comparing
a grounder on the original and restyled files shows how much it depends on the
generator's own words: a word-level model sees most of these as unknown.
"""

from __future__ import annotations

import argparse
import re
import sys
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


def restyle(text: str) -> str:
    return _WORD.sub(lambda m: SYNONYMS[m.group(1).lower()], text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", nargs="+", help="scenario files or folders of them")
    parser.add_argument("--out", required=True, help="folder for the rewritten files")
    args = parser.parse_args(argv)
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
            new = restyle(instruction["text"])
            changed += new != instruction["text"]
            total += 1
            instruction["text"] = new
            if instruction.get("answers"):
                instruction["answers"] = [restyle(a) for a in instruction["answers"]]
        (out / path.name).write_text(yaml.safe_dump(data, sort_keys=False))
    print(f"restyle: {len(files)} files, {changed} of {total} instructions reworded, "
          f"written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
