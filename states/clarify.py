"""clarify: ask the operator about the candidates and take the reply as one more sentence."""

from __future__ import annotations

import queue

from orchestrator.context import STOP_WORDS, Outcome, TaskContext
from orchestrator.types import CandidateView, Utterance

NAME = "clarify"
OUTCOMES = {"answered": "ground", "no_answer": "listen"}


def run(ctx: TaskContext) -> Outcome:
    assert ctx.instruction is not None and ctx.frame is not None
    question = ctx.pending_question or "Which one do you mean?"
    ctx.say(question, kind="asked")
    ctx.plugins.feedback.feedback_show(
        view=CandidateView(ctx.frame, list(ctx.detections), list(ctx.candidates), question)
    )
    reply = next_reply(ctx)
    if ctx.cancel.cancelled:
        return Outcome("abort", ctx.cancel.reason or "abort requested")
    if reply is None:
        ctx.say("I got no answer, so I'll skip this instruction.")
        ctx.finish("no_answer", "the operator gave no answer")
        return Outcome("no_answer", "no reply")
    text = ctx.plugins.asr.asr_transcribe(utterance=reply).text.strip()
    ctx.heard(text)
    if text.lower().strip(" .!") in STOP_WORDS:
        ctx.finish("aborted", "the operator said stop")
        return Outcome("abort", f"the operator said {text!r}")
    ctx.clarifications += 1
    ctx.sentences.append(text)
    return Outcome("answered", text)


def next_reply(ctx: TaskContext) -> Utterance | None:
    """The scripted reply if there is one, else (when serving) the next one from the bus."""
    assert ctx.instruction is not None
    if ctx.instruction.answers:
        return ctx.instruction.answers.pop(0)
    if ctx.answers_from_bus is None:
        return None
    waited = 0.0
    while waited < ctx.config.dialogue.answer_timeout_s and not ctx.cancel.cancelled:
        try:
            return ctx.answers_from_bus.get(timeout=0.1)
        except queue.Empty:
            waited += 0.1
    return None
