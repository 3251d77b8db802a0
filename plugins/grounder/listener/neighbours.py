"""Words the listener never learnt, read as the learnt word nearest in meaning.

The listener learns words from the generated instructions only. A word no generator
wrote ("the tumbler", "the telephone", "the massive one") is UNK to it, plus letter
trigrams that carry spelling, not meaning. The pretrained sentence encoder
(all-MiniLM-L6-v2, shipped inside a PyPI package: `sentence.py`) does know what such a
word means, so an unknown word is read as the learnt word whose encoder vector is
nearest to its own ("tumbler" -> "mug", "novel" -> "book", "telephone" -> "phone"),
with that word's id and trigrams, when the two are close enough. Three rules keep it
from doing harm:

* a word within one letter of a learnt word (one added, dropped, changed or two swapped)
  is most likely a misspelling, which the trigrams already carry: it is left alone;
* only learnt words that are whole words to the encoder (one word piece) are targets:
  the learnt vocabulary also holds the generator's misspellings ("phne"), which the
  encoder splits into pieces and places by their fragments;
* colour names are neither read here nor targets: the colour table (`colours.py`) reads
  them, and the encoder places colours poorly ("crimson" nearest "purple").

Only unknown words come here (the vocabulary memoizes each), so the encoder is loaded
when the first one arrives, not with the plugin.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from plugins.grounder.listener.colours import COLOUR_NAMES

if TYPE_CHECKING:  # torch is imported when the plugin is built, not when it is listed
    import torch

    from plugins.grounder.listener.sentence import SentenceEncoder

log = logging.getLogger("saypick")

DEFAULT_SIMILARITY = 0.55  # docs/grounder.md: where right readings give way to wrong ones
MIN_LETTERS = 3  # "a", "ok": too short to mean anything alone


def one_edit_apart(a: str, b: str) -> bool:
    """True when b is a with one letter added, dropped or changed, or two neighbours
    swapped (the optimal-string-alignment distance is at most 1)."""
    if a == b:
        return True
    if abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        diff = [i for i in range(len(a)) if a[i] != b[i]]
        return len(diff) == 1 or (len(diff) == 2 and diff[1] == diff[0] + 1
                                  and a[diff[0]] == b[diff[1]] and a[diff[1]] == b[diff[0]])
    short, long = (a, b) if len(a) < len(b) else (b, a)
    return any(long[:i] + long[i + 1:] == short for i in range(len(long)))


class WordNeighbours:
    """`neighbours(word)` -> the learnt word it most likely means, or None."""

    def __init__(self, learnt: list[str], similarity: float = DEFAULT_SIMILARITY) -> None:
        self.learnt = set(learnt)
        self.similarity = similarity
        self._spelled = [w for w in learnt if w.isalpha()]
        self._words = [w for w in self._spelled if len(w) >= MIN_LETTERS]
        self._targets: list[str] | None = None  # with their vectors, once loaded
        self._vectors: torch.Tensor | None = None
        self._encoder: SentenceEncoder | None = None

    def _load(self) -> None:
        from plugins.grounder.listener.sentence import SentenceEncoderError, shared_encoder

        self._targets = []
        try:
            encoder = shared_encoder()
        except SentenceEncoderError as exc:
            # unreadable encoder files: the words stay unknown and the robot goes on
            log.warning("listener: unknown words are read as they are: %s", exc)
            return
        colours = set(COLOUR_NAMES) | set(COLOUR_NAMES.values())
        self._targets = [
            w for w in self._words if w not in colours
            and len(encoder.tokenizer.encode(w, add_special_tokens=False).ids) == 1]
        if self._targets:
            self._encoder, self._vectors = encoder, encoder.encode(self._targets)

    def __call__(self, word: str) -> str | None:
        if (word in self.learnt or not word.isalpha() or len(word) < MIN_LETTERS
                or word in COLOUR_NAMES):
            return None
        if any(one_edit_apart(word, w) for w in self._spelled):
            return None
        if self._targets is None:
            self._load()
        if self._encoder is None or self._vectors is None:  # nothing to read it as
            return None
        closeness = self._vectors @ self._encoder.encode([word])[0]
        best = int(closeness.argmax())
        return self._targets[best] if float(closeness[best]) >= self.similarity else None
