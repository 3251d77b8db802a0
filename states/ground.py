"""ground: find the target object and the destination box the sentences describe.

Candidates scoring within a margin of the best are indistinguishable (the paper's rule),
so more than one of them means asking, unless the others' boxes are ones the detector
itself doubts (`dialogue.ask_objectness`). Among boxes on one spot that the grounder
cannot tell apart, the one the detector is sure of goes first
(`dialogue.firm_objectness`).
"""

from __future__ import annotations

import math
import time

from orchestrator.config import DialogueConfig
from orchestrator.context import Outcome, TaskContext
from orchestrator.types import BOX_CODES, BOX_NAMES, Detection

NAME = "ground"
OUTCOMES = {
    "grounded": "plan",
    "ambiguous": "clarify",
    "gave_up": "listen",
    "no_target": "listen",
}
CONDITIONS = {"ambiguous": "can_clarify"}


def run(ctx: TaskContext) -> Outcome:
    if not ctx.sentences or not ctx.sentences[0]:
        ctx.finish("gave_up", "empty instruction")
        return Outcome("gave_up", "empty instruction")
    if ctx.frame is None:  # the scene does not change while we talk about it
        ctx.frame = ctx.plugins.robot.robot_capture()
        ctx.detections = list(ctx.plugins.detector.detector_detect(frame=ctx.frame))
    if not ctx.detections:
        ctx.say("I can't see any object.")
        ctx.finish("no_target", "the detector found no object")
        return Outcome("no_target", "no object detected")
    grounding = ctx.plugins.grounder.grounder_ground(
        sentences=list(ctx.sentences), frame=ctx.frame, detections=list(ctx.detections)
    )
    if len(grounding.object_scores) != len(ctx.detections):
        raise ValueError(
            f"grounder returned {len(grounding.object_scores)} scores for "
            f"{len(ctx.detections)} detections"
        )
    ctx.grounding = grounding
    margins = ctx.config.dialogue
    objects = shortlist(list(grounding.object_scores), ctx.detections, margins)
    box_scores = [grounding.destination_scores.get(code, float("-inf")) for code in BOX_CODES]
    boxes = [BOX_CODES[i] for i in candidates(box_scores, margins.box_margin)]
    ctx.target_index = objects[0]
    ctx.candidates = objects
    ctx.destination = boxes[0]
    ctx.events.emit("perception", perception_payload(ctx, objects, boxes))

    if len(objects) == 1 and len(boxes) == 1:
        return Outcome("grounded", f"target #{objects[0]}, destination {boxes[0]}")
    what = f"{len(objects)} candidate objects" if len(objects) > 1 else ""
    if len(boxes) > 1:
        what = (what + " and " if what else "") + f"{len(boxes)} candidate boxes"
    if ctx.clarifications >= margins.max_clarifications:
        ctx.say(f"I'm still not sure: {what}. I'll skip this instruction.")
        ctx.finish("gave_up", f"still ambiguous after {ctx.clarifications} clarifications")
        return Outcome("gave_up", f"{what} after {ctx.clarifications} clarifications")
    ctx.pending_question = question(ctx, objects, boxes)
    return Outcome("ambiguous", what)


def candidates(scores: list[float], margin: float) -> list[int]:
    """Indices scoring within `margin` of the best, best first."""
    best = max(scores)
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    return [i for i in order if scores[i] >= best - margin]


def ranking(scores: list[float], detections: list[Detection],
            dialogue: DialogueConfig) -> list[int]:
    """Every detection, in the order the robot would choose it: best score first, with a
    sure box before a weak one on its spot (`firm_first`)."""
    return firm_first(candidates(scores, math.inf), scores, detections,
                      dialogue.object_margin, dialogue.firm_objectness)


def shortlist(scores: list[float], detections: list[Detection],
              dialogue: DialogueConfig) -> list[int]:
    """The candidates the robot would ask about, its choice first (one: no question)."""
    near = candidates(scores, dialogue.object_margin)
    return asked_about(firm_first(near, scores, detections, dialogue.object_margin,
                                  dialogue.firm_objectness),
                       detections, dialogue.ask_objectness)


FIRM_OVERLAP = 0.5  # of the smaller box: a half box, or a second box on the same object


def firm_first(objects: list[int], scores: list[float], detections: list[Detection],
               margin: float, firm: float, overlap: float = FIRM_OVERLAP) -> list[int]:
    """`objects` (best first), with a sure box put first where the best is a weak one: a
    box the detector scored at least `firm`, scoring within `margin` of a best box it
    scored under `firm`, that covers at least `overlap` of the smaller of the two.
    The demoting NMS keeps half boxes and second boxes so that a pile's objects can be
    chosen, and the grounder scores them much as the object under them; where it cannot
    tell the two apart, the box the detector is sure of is the better one to pick by."""
    if firm <= 0 or len(objects) < 2 or detections[objects[0]].score >= firm:
        return list(objects)
    best = objects[0]
    for other in objects[1:]:
        if scores[other] < scores[best] - margin:
            break
        if detections[other].score >= firm and \
                detections[best].box.cover(detections[other].box) >= overlap:
            return [other] + [i for i in objects if i != other]
    return list(objects)


def asked_about(objects: list[int], detections: list[Detection], floor: float) -> list[int]:
    """Of the candidates `objects` (best first), the ones worth a question: the best, and
    each other whose box the detector scored at least `floor`, or at least the best's
    score where that is lower. The detector keeps second boxes on an object and half
    boxes, demoted, so that a pile's objects can still be chosen; asking which of two
    boxes on one object is meant wastes the operator's answer, and where a file gives
    none, the instruction."""
    if len(objects) < 2:
        return list(objects)
    bar = min(floor, detections[objects[0]].score)
    return [objects[0]] + [i for i in objects[1:] if detections[i].score >= bar]


def question(ctx: TaskContext, objects: list[int], boxes: list[str]) -> str:
    """An object-specific question, which operators find far more useful than 'which one?'."""
    assert ctx.frame is not None
    if len(objects) > 1:
        places = [where(ctx, i) for i in objects[:4]]
        if len(set(places)) == len(places):
            return "Do you mean " + ", or ".join(places) + "?"
        return f"Which one do you mean? I marked {len(objects)} candidates."
    names = [f"the {BOX_NAMES[b]} box" for b in boxes]
    return "Where should it go: " + ", or ".join(names) + "?"


def where(ctx: TaskContext, index: int) -> str:
    """'the one in the top left box', from the detection's image position."""
    assert ctx.frame is not None
    u, v = ctx.detections[index].box.center
    side = "left" if u < ctx.frame.camera.width / 2 else "right"
    level = "top" if v < ctx.frame.camera.height / 2 else "bottom"
    return f"the one in the {level} {side} box"


def perception_payload(ctx: TaskContext, objects: list[int], boxes: list[str]) -> dict:
    assert ctx.grounding is not None
    return {
        "episode": ctx.episode,
        "sentences": list(ctx.sentences),
        "detections": [
            {"box": d.box.as_list(), "objectness": round(d.score, 4), "score": round(s, 4)}
            for d, s in zip(ctx.detections, ctx.grounding.object_scores, strict=True)
        ],
        "destination_scores": {k: round(v, 4) for k, v in ctx.grounding.destination_scores.items()},
        "target_candidates": objects,
        "box_candidates": boxes,
        "t": time.time(),
    }
