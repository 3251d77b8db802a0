"""End-to-end pick and place on scenario files, one instruction at a time.

Every instruction runs on a freshly built scene (the files' instructions were all written
about the initial scene), with the operator's replies when the robot asks. Success means
the robot moved the instruction's target and it came to rest in the instruction's box —
simulator ground truth, the paper's end-to-end measure (73.1% on its real robot).

    python bench/pick_and_place.py ../shared/benchmark/public/*.yaml [--config FILE] [--json OUT]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.app import Runner, scenario_instructions  # noqa: E402
from orchestrator.config import PluginChoice, load_config  # noqa: E402
from orchestrator.context import Inbox  # noqa: E402
from orchestrator.progress import ProgressBar  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402

PAPER_END_TO_END = 0.731


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="+")
    parser.add_argument("--config", help="configuration (default: the shipped default.yaml)")
    parser.add_argument("--json", metavar="OUT", help="write every trial as JSON")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    config = load_config(args.config)
    plugins = dict(config.plugins)
    plugins["feedback"] = PluginChoice("console", {"stream": "none"})  # keep the table readable
    config = dataclasses.replace(config, plugins=plugins)
    scenarios = [load_scenario(p) for p in args.scenarios]
    jobs = [(s, i) for s in scenarios for i in range(len(s.instructions))]
    runner = Runner(config, Inbox(), use_bus=False)
    trials = []
    started = time.monotonic()
    bar = ProgressBar(len(jobs), "pick and place", unit="trial")
    try:
        for n, (scenario, index) in enumerate(jobs):
            bar.update(n)
            runner.load_scenario(scenario)
            item = scenario_instructions(scenario)[index]
            runner.ctx.results.clear()
            runner.tracker.moved.clear()
            runner.machine.reset()
            runner.ctx.inbox.put(item)
            t0 = time.monotonic()
            runner.run()
            report = runner.report()
            entry = report["instructions"][0]
            spec = scenario.instructions[index]
            final = {o["id"]: o["box"] for o in report["objects"]}
            success = (
                entry["moved_object"] == spec.target and final[spec.target] == spec.destination
            )
            trials.append(
                {
                    "scenario": scenario.name,
                    "text": spec.text,
                    "target": spec.target,
                    "destination": spec.destination,
                    "outcome": entry["outcome"],
                    "reason": entry["reason"],
                    "moved": entry["moved_object"],
                    "moved_to": entry["moved_object_box"],
                    "success": success,
                    "porous_target": scenario.object(spec.target).material == "porous",
                    "seconds": round(time.monotonic() - t0, 2),
                }
            )
        bar.update(len(jobs))
    finally:
        runner.close()
    bar.finish()

    n = len(trials)
    ok = sum(t["success"] for t in trials)
    outcomes = collections.Counter(t["outcome"] for t in trials)
    rigid = [t for t in trials if not t["porous_target"]]
    print(f"instructions: {n} in {len(scenarios)} scenes ({time.monotonic() - started:.0f} s)")
    print(
        f"end-to-end success: {ok}/{n} = {ok / n:.1%}   (paper, real robot: {PAPER_END_TO_END:.1%})"
    )
    if rigid:
        ok_rigid = sum(t["success"] for t in rigid)
        print(f"  on rigid targets:  {ok_rigid}/{len(rigid)} = {ok_rigid / len(rigid):.1%}")
    wrong = sum(1 for t in trials if t["outcome"] == "placed" and not t["success"])
    print(f"  placed but wrong object or box: {wrong}")
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in outcomes.most_common()))
    reasons = collections.Counter(
        t["reason"].split(":")[0][:70] for t in trials if t["outcome"] not in ("placed",)
    )
    for reason, count in reasons.most_common(8):
        print(f"  {count:3d}  {reason}")
    if args.json:
        Path(args.json).write_text(json.dumps({"trials": trials}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
