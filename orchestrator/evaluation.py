"""Offline evaluation on scenario files: the paper's Tables I and II, and decision latency.

Each file's scene is built by the robot plugin and seen once -- one frame, one detector
run -- and every instruction of the file is grounded on that frame and those detections,
as the paper scores its modules on still images. Scoring reads the simulator's labels
(`frame.truth`), which the plugins under test never see (the oracle detector excepted:
it is the upper bound). The rules are in docs/evaluation.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.app import build_plugins, build_scene
from orchestrator.config import Config, DialogueConfig, PluginChoice, load_config
from orchestrator.errors import SaypickError
from orchestrator.pictures import is_miss, write_miss
from orchestrator.progress import ProgressBar
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.scenario import load_scenario, protocol_answer
from orchestrator.types import (
    BOX_CODES,
    BBox,
    CameraFrame,
    Detection,
    Grounding,
    InstructionSpec,
    Scenario,
)
from plugins.detector.ssd.metrics import average_precision
from states.ground import ranking, shortlist
from training.generate import image_boxes
from training.instructions import MIN_VISIBLE_PX_512

IOU_RIGHT = 0.5  # a chosen box is the target when it overlaps the target's this much
EVAL_KINDS = ("robot", "detector", "grounder")  # what seeing and grounding need
CHOOSABLE_KINDS = ("detector", "grounder")  # what --plugins may swap

# Hatori et al. 2018, Tables I and II and the text around them (validation set).
PAPER: dict[str, float] = {
    "detection_ap50": 0.986,
    "destination_top1": 0.955,
    "target_top1": 0.880,
    "target_top2": 0.955,
    "target_top1_unambiguous": 0.949,
    "target_top1_ambiguous": 0.636,
    "target_top1_with_clarification": 0.927,
    "judged_ambiguous_rate": 0.21,
}


# --- configuration and input --------------------------------------------------------


def parse_plugin_choices(text: str) -> dict[str, str]:
    """'detector=sim-oracle,grounder=lexical-baseline' -> {kind: plugin name}."""
    choices: dict[str, str] = {}
    for part in text.split(","):
        kind, sep, name = (piece.strip() for piece in part.partition("="))
        if not sep or not kind or not name:
            raise SaypickError(f"--plugins: '{part.strip()}' is not KIND=NAME "
                               "(e.g. detector=sim-oracle,grounder=lexical-baseline)")
        if kind not in CHOOSABLE_KINDS:
            raise SaypickError(f"--plugins: the {kind!r} plugin cannot be chosen here "
                               f"(kinds: {', '.join(CHOOSABLE_KINDS)})")
        if kind in choices:
            raise SaypickError(f"--plugins: {kind} is chosen twice")
        choices[kind] = name
    return choices


def eval_config(
    path: str | Path | None,
    plugin_choices: str | None = None,
    object_margin: float | None = None,
    box_margin: float | None = None,
    registry: PluginRegistry | None = None,
    ask_objectness: float | None = None,
) -> Config:
    """The configuration file (default: the shipped one) with the command line's choices.

    A plugin named on the command line keeps the file's options only when the file names
    the same plugin: another plugin's options would be refused as unknown.
    """
    config = load_config(path)
    plugins = dict(config.plugins)
    if plugin_choices:
        registry = registry or PluginRegistry.discover()
        for kind, name in parse_plugin_choices(plugin_choices).items():
            registry.get(kind, name, f"--plugins {kind}")  # unknown names: the clear error
            options = plugins[kind].options if plugins[kind].name == name else {}
            plugins[kind] = PluginChoice(name, dict(options))
    margins: dict[str, float] = {}
    for flag, key, value in (("--object-margin", "object_margin", object_margin),
                             ("--box-margin", "box_margin", box_margin)):
        if value is None:
            continue
        if not math.isfinite(value) or value < 0:
            raise SaypickError(f"{flag} must be a number >= 0, not {value}")
        margins[key] = float(value)
    if ask_objectness is not None:
        if not 0.0 <= ask_objectness <= 1.0:  # also refuses nan
            raise SaypickError(f"--ask-objectness is an objectness, from 0 to 1, "
                               f"not {ask_objectness}")
        margins["ask_objectness"] = float(ask_objectness)
    return dataclasses.replace(config, plugins=plugins,
                               dialogue=dataclasses.replace(config.dialogue, **margins))


def scenario_files(args: Sequence[str | Path]) -> list[Path]:
    """The files named, a folder standing for all its *.yaml files in name order."""
    paths: list[Path] = []
    for arg in args:
        path = Path(arg)
        if path.is_dir():
            found = sorted(path.glob("*.yaml"))
            if not found:
                raise SaypickError(f"{path}: this folder holds no *.yaml scenario file")
            paths += found
        else:
            paths.append(path)
    return paths


def load_scenarios(args: Sequence[str | Path]) -> list[Scenario]:
    """Every scenario, validated before any scene is built (a bad file stops the run)."""
    return [load_scenario(path) for path in scenario_files(args)]


# --- seeing and grounding, timed ----------------------------------------------------


def capture(plugins: Plugins, scenario: Scenario) -> CameraFrame:
    """Build the scene and take one frame of it, which must carry the simulator's truth."""
    build_scene(plugins, scenario)
    frame = plugins.robot.robot_capture()
    if frame.truth is None:
        raise SaypickError(f"{scenario.source}: the robot's frames carry no ground truth; "
                           "evaluation needs a simulated robot (robot: pybullet)")
    return frame


def retaken(frame: CameraFrame) -> CameraFrame:
    """The same picture in new arrays, as a fresh capture would give it. A grounder may
    keep what it read of a frame for the next sentence about it (a clarification); each
    instruction is timed and scored as a new decision, reading the picture anew."""
    return dataclasses.replace(frame, rgb=frame.rgb.copy(), depth=frame.depth.copy())


def detect(plugins: Plugins, frame: CameraFrame) -> tuple[list[Detection], float]:
    """The detector's boxes and its wall-clock milliseconds."""
    start = time.perf_counter()
    detections = list(plugins.detector.detector_detect(frame=frame))
    return detections, (time.perf_counter() - start) * 1000.0


def ground(plugins: Plugins, frame: CameraFrame, detections: list[Detection],
           sentences: list[str]) -> tuple[Grounding, float]:
    """The grounder's scores for the sentences together and its wall-clock milliseconds."""
    start = time.perf_counter()
    grounding = plugins.grounder.grounder_ground(sentences=list(sentences), frame=frame,
                                                 detections=list(detections))
    elapsed = (time.perf_counter() - start) * 1000.0
    if len(grounding.object_scores) != len(detections):
        raise SaypickError(f"grounder '{plugins.infos['grounder'].name}' returned "
                           f"{len(grounding.object_scores)} scores for {len(detections)} "
                           "detections")
    return grounding, elapsed


@dataclass
class Observation:
    """One scene as the pipeline saw it, with the truth to score it by."""

    scenario: Scenario
    frame: CameraFrame
    detections: list[Detection]
    detect_ms: float
    truth: dict[str, dict[str, Any]]  # object id -> {"bbox": [x, y, w, h] | None, "visible_px"}
    # what AP50 is measured on: the detector's whole ranking (detector_rank), or its
    # detections where it gives no ranking
    ranking: list[Detection] = field(default_factory=list)

    def detection_truth(self) -> tuple[list[list[int]], list[list[int]]]:
        """Ground-truth boxes for AP50, and the slivers' boxes, which AP ignores."""
        return detection_truth(self.frame, self.truth)


def frame_truth(frame: CameraFrame) -> dict[str, dict[str, Any]]:
    """Each object's box and visible pixels in a captured frame (capture() checked it
    carries the simulator's truth)."""
    assert frame.truth is not None
    return image_boxes(np.asarray(frame.truth.labels), frame.truth.object_ids)


def detection_truth(frame: CameraFrame, truth: dict[str, dict[str, Any]]
                    ) -> tuple[list[list[int]], list[list[int]]]:
    """Ground-truth boxes for AP50, and the slivers' boxes, which AP ignores: fewer
    visible pixels than 200 at 512 x 512, scaled with the image."""
    height, width = frame.rgb.shape[:2]
    floor = MIN_VISIBLE_PX_512 * width * height / (512 * 512)
    objects, slivers = [], []
    for seen in truth.values():
        if seen["bbox"] is not None:
            (objects if seen["visible_px"] >= floor else slivers).append(seen["bbox"])
    return objects, slivers


def observe(plugins: Plugins, scenario: Scenario) -> Observation:
    frame = capture(plugins, scenario)
    detections, detect_ms = detect(plugins, frame)
    truth = frame_truth(frame)
    ranking = plugins.detector.detector_rank(frame=frame)
    ranking = detections if ranking is None else list(ranking)
    return Observation(scenario, frame, detections, detect_ms, truth, ranking)


# --- one instruction ----------------------------------------------------------------


def clarification_replies(scenario: Scenario, spec: InstructionSpec,
                          max_rounds: int) -> list[str]:
    """What the simulated operator answers, one reply per round: the file's answers, or
    else the paper's protocol (the same target's other instruction sharing the fewest
    words; none when the target has no other instruction)."""
    if max_rounds < 1:
        return []
    if spec.answers:
        return list(spec.answers[:max_rounds])
    reply = protocol_answer(scenario, spec)
    return [reply] if reply is not None else []


def evaluate_instruction(plugins: Plugins, seen: Observation, spec: InstructionSpec,
                         dialogue: DialogueConfig) -> tuple[dict[str, Any], float]:
    """The instruction's record and its grounding milliseconds (first sentence alone)."""
    target_bbox = seen.truth.get(spec.target, {"bbox": None})["bbox"]
    target = BBox(*map(float, target_bbox)) if target_bbox is not None else None

    def overlap(index: int) -> float:
        return seen.detections[index].box.iou(target) if target is not None else 0.0

    def asked(grounding: Grounding) -> list[int]:
        scores = list(grounding.object_scores)
        return shortlist(scores, seen.detections, dialogue) if scores else []

    frame = retaken(seen.frame)  # this instruction's own look; its clarifications share it
    grounding, ground_ms = ground(plugins, frame, seen.detections, [spec.text])
    scores = list(grounding.object_scores)
    ranked = ranking(scores, seen.detections, dialogue) if scores else []
    chosen = asked(grounding)
    iou = overlap(ranked[0]) if ranked else 0.0
    correct = iou >= IOU_RIGHT
    ambiguous = len(chosen) > 1
    correct_after = correct
    if ambiguous:
        replies = clarification_replies(seen.scenario, spec, dialogue.max_clarifications)
        if not replies and dialogue.max_clarifications > 0:
            # asked, and the operator has nothing to answer with: the instruction fails
            # (SCENARIO_FORMAT.md: "the trial counts as failed when the robot asks")
            correct_after = False
        sentences = [spec.text]
        for reply in replies:
            sentences.append(reply)
            again, _ = ground(plugins, frame, seen.detections, sentences)
            still = asked(again)
            correct_after = overlap(still[0]) >= IOU_RIGHT
            if len(still) == 1:
                break
    box_scores = grounding.destination_scores
    predicted = max(BOX_CODES, key=lambda code: box_scores.get(code, -math.inf))
    record = {
        "scenario": seen.scenario.name,
        "text": spec.text,
        "target": spec.target,
        "destination": spec.destination,
        "predicted_destination": predicted,
        "chosen_box": seen.detections[ranked[0]].box.as_list() if ranked else None,
        "target_box": list(target_bbox) if target_bbox is not None else None,
        "iou": iou,
        "correct": correct,
        "top2_hit": any(overlap(i) >= IOU_RIGHT for i in ranked[:2]),
        "judged_ambiguous": ambiguous,
        "candidates": [seen.detections[i].box.as_list() for i in chosen],
        "correct_after_clarification": correct_after,
    }
    return record, ground_ms


# --- all files ----------------------------------------------------------------------


@dataclass
class EvalResult:
    summary: dict[str, Any]  # the figures, exactly the keys of the --json file but records
    records: list[dict[str, Any]]
    scenes: int
    truth_objects: int  # ground-truth boxes behind detection_ap50
    unique: int  # instructions written to be unique (no answers in the file)
    # of truth_objects, the ones some box of the detector's operating cut overlaps at 0.5
    truth_found: int = 0
    boxes_per_scene: float = 0.0  # at the operating cut, as the grounder gets them
    ranked_per_scene: float = 0.0  # in the ranking AP50 was measured on
    ranked: bool = False  # the detector gave a ranking of its own (detector_rank)
    plugins: dict[str, str] = field(default_factory=dict)  # kind -> name
    dialogue: DialogueConfig = field(default_factory=DialogueConfig)

    def as_json(self) -> dict[str, Any]:
        return {**self.summary, "records": self.records}


def _share(flags: list[bool]) -> float | None:
    return sum(flags) / len(flags) if flags else None


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarize(records: list[dict[str, Any]], unique: list[bool], ap50: float | None,
              latencies_ms: list[float]) -> dict[str, Any]:
    """The figures from the records (plus AP50 and the latencies, which need more)."""
    written_unique = [r for r, u in zip(records, unique, strict=True) if u]
    clear = [r for r in records if not r["judged_ambiguous"]]
    ambiguous = [r for r in records if r["judged_ambiguous"]]
    return {
        "n_instructions": len(records),
        "detection_ap50": ap50,
        "destination_top1": _share([r["predicted_destination"] == r["destination"]
                                    for r in records]),
        "target_top1": _share([r["correct"] for r in records]),
        "target_top2": _share([r["top2_hit"] for r in records]),
        "target_top1_unique": _share([r["correct"] for r in written_unique]),
        "target_top2_unique": _share([r["top2_hit"] for r in written_unique]),
        "judged_ambiguous_rate": _share([r["judged_ambiguous"] for r in records]),
        "target_top1_unambiguous": _share([r["correct"] for r in clear]),
        "target_top1_ambiguous": _share([r["correct"] for r in ambiguous]),
        "target_top1_with_clarification": _share([r["correct_after_clarification"]
                                                  for r in records]),
        "decision_latency_ms_p50": _percentile(latencies_ms, 50),
        "decision_latency_ms_p95": _percentile(latencies_ms, 95),
    }


def evaluate(scenarios: Sequence[Scenario], config: Config, progress: bool = False,
             registry: PluginRegistry | None = None, misses: Path | None = None
             ) -> EvalResult:
    """Score every instruction of every scenario; see the module docstring. `misses`: a
    folder to write a picture of every instruction it got wrong into (pictures.py)."""
    if misses is not None:
        try:
            misses.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SaypickError(f"--misses {misses}: cannot make this folder ({exc})") from exc
    plugins = build_plugins(config, registry, kinds=EVAL_KINDS)
    bar = ProgressBar(len(scenarios), "eval", unit="scene") if progress else None
    records: list[dict[str, Any]] = []
    unique: list[bool] = []
    latencies: list[float] = []
    frames_detected, frames_truth, frames_ignored = [], [], []
    found, boxes, ranked = 0, 0, False
    try:
        for done, scenario in enumerate(scenarios, start=1):
            seen = observe(plugins, scenario)
            objects, slivers = seen.detection_truth()
            frames_detected.append([(d.box.as_list(), d.score) for d in seen.ranking])
            frames_truth.append(objects)
            frames_ignored.append(slivers)
            boxes += len(seen.detections)
            ranked = ranked or seen.ranking is not seen.detections
            found += sum(any(d.box.iou(BBox(*map(float, truth))) >= IOU_RIGHT
                             for d in seen.detections) for truth in objects)
            for number, spec in enumerate(scenario.instructions, start=1):
                record, ground_ms = evaluate_instruction(plugins, seen, spec, config.dialogue)
                if misses is not None and is_miss(record):
                    write_miss(misses, scenario.name, number, seen.frame.rgb,
                               [d.box.as_list() for d in seen.detections], record)
                records.append(record)
                unique.append(not spec.answers)
                latencies.append(seen.detect_ms + ground_ms)
            if bar is not None:
                bar.update(done)
    finally:
        plugins.close()
        if bar is not None:
            bar.finish()
    ap50 = (average_precision(frames_detected, frames_truth, IOU_RIGHT, ignored=frames_ignored)
            if scenarios else None)
    return EvalResult(
        summary=summarize(records, unique, ap50, latencies),
        records=records,
        scenes=len(scenarios),
        truth_objects=sum(len(t) for t in frames_truth),
        truth_found=found,
        boxes_per_scene=boxes / len(scenarios) if scenarios else 0.0,
        ranked_per_scene=(sum(len(d) for d in frames_detected) / len(scenarios)
                          if scenarios else 0.0),
        ranked=ranked,
        unique=sum(unique),
        plugins={kind: config.plugins[kind].name for kind in EVAL_KINDS},
        dialogue=config.dialogue,
    )


# --- output -------------------------------------------------------------------------


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f}%"


def format_tables(result: EvalResult) -> str:
    """The paper's Tables I and II with our figures beside them, and the latency line."""
    s, n = result.summary, result.summary["n_instructions"]
    ambiguous = sum(r["judged_ambiguous"] for r in result.records)
    rows: list[tuple[str, str | None, int | str]] = [
        ("Table I: modules", None, ""),
        ("candidate object detection (AP50)", "detection_ap50", f"{result.truth_objects} obj"),
        ("destination box selection (top-1)", "destination_top1", n),
        ("target object selection (top-1)", "target_top1", n),
        ("target object selection (top-2)", "target_top2", n),
        ("  top-1, instructions written unique", "target_top1_unique", result.unique),
        ("  top-2, instructions written unique", "target_top2_unique", result.unique),
        ("Table II: target selection, top-1", None, ""),
        ("unambiguous cases only", "target_top1_unambiguous", n - ambiguous),
        ("ambiguous cases only (top-ranked)", "target_top1_ambiguous", ambiguous),
        ("total (without clarification)", "target_top1", n),
        ("total (with clarification)", "target_top1_with_clarification", n),
        ("judged ambiguous", "judged_ambiguous_rate", n),
    ]
    p, d = result.plugins, result.dialogue
    scenes = f"{result.scenes} scene" + ("" if result.scenes == 1 else "s")
    lines = [
        f"saypick eval: {n} instructions in {scenes}; detector {p['detector']}, grounder "
        f"{p['grounder']}; margins object {d.object_margin:g}, box {d.box_margin:g}; "
        f"asks about boxes scored >= {d.ask_objectness:g}; "
        f"prefers boxes scored >= {d.firm_objectness:g} on one spot; "
        f"at most {d.max_clarifications} clarifications",
        "",
        f"{'':<40}{'ours':>8}{'paper':>8}{'n':>9}",
    ]
    for label, key, count in rows:
        if key is None:
            lines.append(label)
            continue
        paper = _percent(PAPER[key]) if key in PAPER else "-"
        lines.append(f"  {label:<38}{_percent(s[key]):>8}{paper:>8}{count!s:>9}")
    p50, p95 = s["decision_latency_ms_p50"], s["decision_latency_ms_p95"]
    latency = ("n/a" if p50 is None
               else f"p50 {p50:.1f} ms, p95 {p95:.1f} ms over {n} instructions")
    lines += ["", f"decision latency (detector on the scene + first grounding): {latency}"]
    if result.truth_objects:
        found = (f"{result.truth_found} of the {result.truth_objects} objects "
                 f"({100.0 * result.truth_found / result.truth_objects:.1f}%, IoU >= 0.5)")
        lines.append(
            f"detection: AP50 over the detector's whole ranking, {result.ranked_per_scene:.1f}"
            f" boxes per scene; the grounder gets the {result.boxes_per_scene:.1f} above "
            f"its cut, which box {found}" if result.ranked else
            f"detection: AP50 over the detector's {result.boxes_per_scene:.1f} boxes per "
            f"scene (it gives no ranking beyond them), which box {found}")
    return "\n".join(lines)


def write_json(path: str | Path, result: EvalResult) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result.as_json(), indent=2) + "\n", encoding="utf-8")
