"""listen: take the next instruction and turn it into text."""

from __future__ import annotations

from orchestrator.context import STOP_WORDS, Outcome, TaskContext

NAME = "listen"
OUTCOMES = {"heard": "ground", "finish": "done"}


def run(ctx: TaskContext) -> Outcome:
    instruction = ctx.inbox.get(ctx.cancel)
    if instruction is None:
        return Outcome("finish", "no more instructions")
    transcript = ctx.plugins.asr.asr_transcribe(utterance=instruction.utterance)
    text = transcript.text.strip()
    ctx.begin(instruction, text)
    ctx.heard(text)
    if text.lower().strip(" .!") in STOP_WORDS:
        ctx.finish("aborted", "the operator said stop")
        return Outcome("abort", f"the operator said {text!r}")
    if not text:
        ctx.finish("gave_up", "heard nothing")
        return Outcome("heard", "empty instruction")
    return Outcome("heard", text)
