"""`asr: text` — typed instructions, passed through as they are."""

from __future__ import annotations

from typing import Any

from orchestrator.hookspecs import hookimpl
from orchestrator.types import Transcript, Utterance


class TextAsr:
    name = "text"
    kind = "asr"

    def __init__(self, options: dict[str, Any]) -> None:
        if options:
            raise ValueError(f"the text ASR takes no options (got {', '.join(options)})")

    @hookimpl
    def asr_transcribe(self, utterance: Utterance) -> Transcript:
        if utterance.text is None:
            raise ValueError(
                "asr 'text' takes typed text only; "
                "select a speech plugin under plugins.asr for audio"
            )
        return Transcript(" ".join(utterance.text.split()))


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(TextAsr)
