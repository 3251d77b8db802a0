"""Decision latency on this CPU: image in, target and box out, for scenes of about 20 objects.

Each scene is built and photographed once; then, for every instruction, the detector runs
on the frame and the grounder on its detections, N times after one warm-up (the first
call pays for caches and lazy imports, which a serving robot has paid long before). The
target is a p50 of at most 100 ms for detector plus grounder.

    python bench/decision_latency.py [SCENARIO...] [--config FILE]
        [--plugins detector=NAME,grounder=NAME] [--repeats N]

Without SCENARIO, all of ../shared/benchmark/public/*.yaml (next to the repository).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.app import build_plugins  # noqa: E402
from orchestrator.errors import SaypickError  # noqa: E402
from orchestrator.evaluation import (  # noqa: E402
    EVAL_KINDS,
    capture,
    detect,
    eval_config,
    ground,
    load_scenarios,
    retaken,
)
from orchestrator.progress import ProgressBar  # noqa: E402

PUBLIC = ROOT.parent / "shared" / "benchmark" / "public"
TARGET_P50_MS = 100.0


def measure(args: argparse.Namespace) -> dict[str, list[float]]:
    config = eval_config(args.config, args.plugins)
    scenarios = load_scenarios(args.scenarios or [PUBLIC])
    times: dict[str, list[float]] = {"detection": [], "grounding": [], "total": []}
    objects, detected = [], []
    plugins = build_plugins(config, kinds=EVAL_KINDS)
    bar = ProgressBar(len(scenarios), "latency", unit="scene")
    try:
        for n, scenario in enumerate(scenarios, start=1):
            frame = capture(plugins, scenario)
            objects.append(len(scenario.objects))
            for spec in scenario.instructions:
                for attempt in range(args.repeats + 1):
                    shot = retaken(frame)  # a new picture each time: nothing read is reused
                    detections, detect_ms = detect(plugins, shot)
                    _, ground_ms = ground(plugins, shot, detections, [spec.text])
                    if attempt == 0:  # the warm-up
                        continue
                    times["detection"].append(detect_ms)
                    times["grounding"].append(ground_ms)
                    times["total"].append(detect_ms + ground_ms)
            if scenario.instructions:
                detected.append(len(detections))
            bar.update(n)
    finally:
        plugins.close()
        bar.finish()
    chosen = config.plugins
    names = f"detector {chosen['detector'].name}, grounder {chosen['grounder'].name}"
    print(f"{len(scenarios)} scenes, {len(times['total']) // args.repeats} instructions x "
          f"{args.repeats} repeats; {names}")
    seen = f"{statistics.mean(detected):.1f}" if detected else "n/a"
    print(f"objects per scene: mean {statistics.mean(objects):.1f} (detected: mean {seen})")
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                        help="scenario files or folders (default: ../shared/benchmark/public "
                        "beside the checkout)")
    parser.add_argument("--config", help="configuration (default: the shipped default.yaml)")
    parser.add_argument("--plugins", metavar="KIND=NAME,...",
                        help="choose the detector and/or grounder")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per instruction")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    logging.basicConfig(level=logging.ERROR)
    try:
        times = measure(args)
    except SaypickError as exc:
        print(f"decision_latency: error: {exc}", file=sys.stderr)
        return 2
    if not times["total"]:
        print("no instructions to time")
        return 1
    print(f"{'ms':<10}{'p50':>8}{'p95':>8}{'max':>8}")
    for name, values in times.items():
        p50, p95 = np.percentile(values, [50, 95])
        print(f"{name:<10}{p50:>8.1f}{p95:>8.1f}{max(values):>8.1f}")
    p50 = float(np.percentile(times["total"], 50))
    verdict = "meets" if p50 <= TARGET_P50_MS else "MISSES"
    print(f"verdict: total p50 {p50:.1f} ms {verdict} the target p50 <= {TARGET_P50_MS:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
