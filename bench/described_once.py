"""With clarification, as if half the targets were described once, as people write files.

Generated scenes give every target three or more instructions, so every question the
robot asks there has a reply and asking costs nothing. In files people write, many
targets are described once (40 of the 80 in the public files), and a question about such
an instruction fails it (SCENARIO_FORMAT.md). This re-reads `saypick eval --json`
records: for each target (a fixed half, by a hash of scenario name and target id) it
keeps only the first instruction written unique (without `answers`), which fails if the
robot asked about it; every other target keeps all its instructions and records.

    python bench/described_once.py EVAL.json SCENARIO... [--share 0.5] [--seed 0]

The scenario files are the ones the records came from (for which instructions have
`answers`). Prints the figure with clarification and the share judged ambiguous over the
instructions kept, and the same over all records.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.errors import SaypickError  # noqa: E402
from orchestrator.evaluation import load_scenarios  # noqa: E402


def described_once(key: tuple[str, str], share: float, seed: int) -> bool:
    digest = hashlib.sha256(f"{seed}:{key[0]}:{key[1]}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < share


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", help="a `saypick eval --json` file")
    parser.add_argument("scenarios", nargs="+", help="the scenario files it evaluated")
    parser.add_argument("--share", type=float, default=0.5,
                        help="share of the targets described once (default 0.5)")
    parser.add_argument("--seed", type=int, default=0, help="which targets (default 0)")
    args = parser.parse_args()
    try:
        records = json.loads(Path(args.records).read_text())["records"]
        scenarios = load_scenarios(args.scenarios)
    except (OSError, ValueError, KeyError, SaypickError) as exc:
        print(f"described_once: {exc}", file=sys.stderr)
        return 2
    answered = {(s.name, i.text, i.target) for s in scenarios for i in s.instructions
                if i.answers}
    by_target: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for record in records:
        by_target[(record["scenario"], record["target"])].append(record)
    kept, right, asked = 0, 0, 0
    for key, group in by_target.items():
        unique = [r for r in group if (r["scenario"], r["text"], r["target"]) not in answered]
        if unique and described_once(key, args.share, args.seed):
            only = unique[0]  # no other instruction: a question has no reply
            kept, asked = kept + 1, asked + only["judged_ambiguous"]
            right += only["correct"] and not only["judged_ambiguous"]
            continue
        kept += len(group)
        asked += sum(r["judged_ambiguous"] for r in group)
        right += sum(r["correct_after_clarification"] for r in group)
    total = len(records)
    print(f"{args.records}: {kept} of {total} instructions kept, {args.share:g} of the "
          f"targets described once (seed {args.seed})")
    print(f"  with clarification {100 * right / kept:.1f}%, judged ambiguous "
          f"{100 * asked / kept:.1f}%")
    print(f"  all records: with clarification "
          f"{100 * sum(r['correct_after_clarification'] for r in records) / total:.1f}%, "
          f"judged ambiguous {100 * sum(r['judged_ambiguous'] for r in records) / total:.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
