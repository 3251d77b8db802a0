"""How the ambiguity margin trades asking against guessing, for a trained listener.

On generated scenes with ground-truth boxes (default `data/val`), for each margin m_obj:
the share of instructions judged ambiguous, how often the robot asks about instructions
written to be unique (needless questions) and about those written ambiguous (questions
that were due), top-1 when it does not ask, and top-1 after one clarifying answer.

    python bench/ambiguity_margin.py [--data data/val] [--checkpoint models/grounder.pt]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plugins.grounder.listener.inference import LoadedListener  # noqa: E402
from plugins.grounder.listener.train import (  # noqa: E402
    MARGIN,
    load_split,
    score_split,
    summarize_margin,
)

MARGINS = (0.0, 0.02, 0.05, 0.08, 0.1, 0.15, 0.2, 0.3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/val", help="a generated split folder")
    parser.add_argument("--checkpoint", default="models/grounder.pt")
    parser.add_argument("--scenes", type=int, default=100, help="at most this many scenes")
    args = parser.parse_args()
    listener = LoadedListener.from_checkpoint(args.checkpoint)
    scenes = load_split(args.data, limit=args.scenes)
    rows = score_split(listener.model, listener.vocab, scenes)
    print(f"{len(rows)} instructions in {len(scenes)} scenes of {args.data} "
          f"(ground-truth boxes); training margin m = {MARGIN}")
    print(f"{'m_obj':>6} {'asks':>6} {'asks|unique':>12} {'asks|ambig.':>12} "
          f"{'top-1|no ask':>13} {'top-1':>6} {'with answer':>12}")
    for margin in MARGINS:
        f = summarize_margin(rows, margin)
        print(f"{margin:6.2f} {f['ambiguous']:6.1%} {f['asks_unique']:12.1%} "
              f"{f['asks_ambiguous']:12.1%} {f['top1_judged_unambiguous']:13.1%} "
              f"{f['top1']:6.1%} {f['clarified']:12.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
