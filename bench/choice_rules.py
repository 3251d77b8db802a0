"""Choice and asking rules the robot does not use, estimated against the ones it does.

`saypick eval` records only the boxes the robot chose or asked about. This grounds every
instruction of the files once, and once more with each reply it could be given (the
file's `answers`, or the paper's protocol reply, as `saypick eval` gives them), keeping
every detection's objectness and score; then it re-reads those scores under each rule:

- `present`: the configuration's own rules (the margin, `dialogue.ask_objectness`,
  `dialogue.firm_objectness`), and `no firm box` the same with `firm_objectness` 0;
- `firm F W O`: a best box the detector scored under F gives way to a box scored at
  least F that overlaps it by at least O of the smaller box and scores within W of it
  (a sure box over a half box or a second box the listener puts a hair above it;
  `firm_objectness` F is this with W the object margin and O 0.5);
- `shown B`: after an answer, the candidates the robot showed gain B (with the
  configuration's firm box rule).

    python bench/choice_rules.py SCENARIO... [--config FILE]

Prints unique top-1 / top-2 / with clarification per rule (docs/grounder.md, "Ambiguity
margins"). The `present` row is what `saypick eval` prints for the same files.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.app import build_plugins  # noqa: E402
from orchestrator.errors import SaypickError  # noqa: E402
from orchestrator.evaluation import (  # noqa: E402
    EVAL_KINDS,
    IOU_RIGHT,
    clarification_replies,
    eval_config,
    ground,
    load_scenarios,
    observe,
    retaken,
)
from orchestrator.progress import ProgressBar  # noqa: E402
from orchestrator.types import BBox, Detection  # noqa: E402
from states.ground import FIRM_OVERLAP, asked_about, candidates, firm_first  # noqa: E402


@dataclass
class Seen:
    """One instruction: every detection, which of them box the target, and its scores."""

    unique: bool
    right: np.ndarray  # (N,) bool: the box is the target at IoU >= 0.5
    detections: list[Detection]
    scores: list[float]  # the instruction alone
    replies: list[list[float]]  # the instruction with the first k + 1 replies


Firm = tuple[float, float, float]  # objectness floor, score window, overlap


def ranked(seen: Seen, scores: list[float], firm: Firm | None) -> list[int]:
    order = candidates(scores, math.inf)
    if firm is None:
        return order
    floor, window, overlap = firm
    return firm_first(order, scores, seen.detections, window, floor, overlap)


def shown(seen: Seen, scores: list[float], order: list[int], margin: float,
          floor: float) -> list[int]:
    """The candidates a question shows, as `states.ground` picks them (`order` already
    has the firm box first where the rule put it there)."""
    near = set(candidates(scores, margin))
    return asked_about([i for i in order if i in near], seen.detections, floor)


def figures(seen: list[Seen], margin: float, floor: float, firm: Firm | None = None,
            bonus: float = 0.0) -> tuple[float, float, float]:
    top1 = top2 = unique = clarified = 0
    for s in seen:
        order = ranked(s, s.scores, firm)
        first = bool(s.right[order[0]])
        if s.unique:
            unique += 1
            top1 += first
            top2 += bool(s.right[order[:2]].any())
        showing = shown(s, s.scores, order, margin, floor)
        after = first
        if len(showing) > 1:
            after = False  # no reply: the question fails the instruction
            for reply in s.replies:
                scores = [v + (bonus if i in showing else 0.0) for i, v in enumerate(reply)]
                again = ranked(s, scores, firm)
                after = bool(s.right[again[0]])
                showing = shown(s, scores, again, margin, floor)
                if len(showing) == 1:
                    break
        clarified += after
    return (100 * top1 / max(1, unique), 100 * top2 / max(1, unique),
            100 * clarified / max(1, len(seen)))


def gather(paths: list[str], config_path: str | None
           ) -> tuple[list[Seen], float, float, float]:
    config = eval_config(config_path)
    scenarios = load_scenarios(paths)
    plugins = build_plugins(config, None, kinds=EVAL_KINDS)
    seen: list[Seen] = []
    bar = ProgressBar(len(scenarios), "grounding", unit="scene")
    try:
        for n, scenario in enumerate(scenarios):
            view = observe(plugins, scenario)
            for spec in scenario.instructions:
                truth = view.truth.get(spec.target, {"bbox": None})["bbox"]
                target = BBox(*map(float, truth)) if truth is not None else None
                right = np.array([target is not None and d.box.iou(target) >= IOU_RIGHT
                                  for d in view.detections])
                frame = retaken(view.frame)
                sentences = [spec.text]
                first, _ = ground(plugins, frame, view.detections, sentences)
                replies = []
                for reply in clarification_replies(scenario, spec,
                                                   config.dialogue.max_clarifications):
                    sentences.append(reply)
                    again, _ = ground(plugins, frame, view.detections, sentences)
                    replies.append(list(again.object_scores))
                seen.append(Seen(not spec.answers, right, list(view.detections),
                                 list(first.object_scores), replies))
            bar.update(n + 1)
        bar.finish()
    finally:
        plugins.close()
    dialogue = config.dialogue
    return seen, dialogue.object_margin, dialogue.ask_objectness, dialogue.firm_objectness


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="+", help="scenario files or folders")
    parser.add_argument("--config", help="configuration file (default: the shipped one)")
    args = parser.parse_args()
    try:
        seen, margin, floor, firm = gather(args.scenarios, args.config)
    except (OSError, SaypickError) as exc:
        print(f"choice_rules: {exc}", file=sys.stderr)
        return 2
    seen = [s for s in seen if len(s.scores)]
    if not seen:
        print("choice_rules: no instruction with a detection to choose from", file=sys.stderr)
        return 2
    print(f"{len(seen)} instructions; unique top-1 / top-2 / with clarification")
    def row(name: str, figs: tuple[float, float, float]) -> None:
        print(f"{name:20s} {figs[0]:5.1f} / {figs[1]:5.1f} / {figs[2]:5.1f}")

    present = (firm, margin, FIRM_OVERLAP) if firm > 0 else None
    row("present", figures(seen, margin, floor, firm=present))
    row("no firm box", figures(seen, margin, floor))
    for rule in itertools.product((0.3, 0.5, 0.8), (0.03, 0.05, 0.08), (0.4, 0.5, 0.6)):
        row("firm {:.1f} {:.2f} {:.1f}".format(*rule), figures(seen, margin, floor, firm=rule))
    for bonus in (0.02, 0.05, 0.1, 0.2, 1.0):
        row(f"shown {bonus:g}", figures(seen, margin, floor, firm=present, bonus=bonus))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
