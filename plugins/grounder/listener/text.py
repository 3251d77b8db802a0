"""Words to ids for the listener's text encoder.

Every word gets two kinds of ids: its own (words seen fewer than `min_count` times in
training become UNK) and the hashed character trigrams of `<word>`. The trigrams give a
misspelt or never-seen word ("yelow", "squishy") most of the vector of the words it
resembles, where a word id alone would have nothing but UNK.
"""

from __future__ import annotations

import re
import zlib
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch

PAD, UNK = 0, 1
NGRAM_BUCKETS = 8192
MAX_NGRAMS = 12  # trigrams kept per word: enough for words of up to ten letters
MAX_TOKENS = 40  # words kept per sentence; instructions are far shorter

_WORD = re.compile(r"[a-z]+|[0-9]+")
_ORDINAL = re.compile(r"\b([0-9]{1,2})(?:st|nd|rd|th)\b")
ORDINALS = ("zeroth", "first", "second", "third", "fourth", "fifth", "sixth", "seventh",
            "eighth", "ninth", "tenth")


def tokenize(sentence: str) -> list[str]:
    """Lowercase words and numbers; punctuation and apostrophes split words. An ordinal
    in digits reads as its word ("the 2nd can" as "the second can"): people write both,
    and split at the digits it would be two words the listener never learnt."""
    text = _ORDINAL.sub(lambda m: ORDINALS[int(m[1])] if int(m[1]) < len(ORDINALS)
                        else m[0], sentence.lower())
    return _WORD.findall(text)[:MAX_TOKENS] or ["<empty>"]


# Sounds people make while they think of the next word; never an object, box or place.
HESITATIONS = frozenset({"uh", "uhh", "uhm", "um", "umm", "er", "erm", "hm", "hmm", "mm"})
# Words people say twice while they think ("put the the can"). A doubled content word can
# be meant ("on the right right away", "knocked over over to"), so only these collapse.
FALTERING_WORDS = frozenset({"a", "an", "the", "this", "that", "it", "i", "to", "in",
                             "into", "of", "and", "from", "at", "with", "is"})


def without_hesitations(sentence: str) -> str:
    """The sentence as it would have been typed: hesitation sounds and "you know" left
    out, and a small word said twice in a row kept once ("put the uh the the red can" ->
    "put the red can"). Spoken instructions carry these, and the listener learnt from
    typed ones, where an unknown "uh" or a doubled "the" reads as more words to match. A
    sentence of nothing else is returned as it is."""
    pieces = sentence.split()
    bare = [piece.strip(".,;:!?").lower() for piece in pieces]
    kept: list[str] = []
    last = ""
    i = 0
    while i < len(pieces):
        if bare[i] == "you" and i + 1 < len(pieces) and bare[i + 1] == "know":
            i += 2
            continue
        if not (bare[i] in HESITATIONS or (bare[i] == last and bare[i] in FALTERING_WORDS)):
            kept.append(pieces[i])
            last = bare[i]
        i += 1
    return " ".join(kept) if kept else sentence


def word_ngrams(word: str) -> list[int]:
    """Hashed character trigrams of `<word>`, as bucket ids >= 1 (0 pads)."""
    marked = f"<{word}>"
    grams = [marked[i:i + 3] for i in range(len(marked) - 2)][:MAX_NGRAMS]
    return [1 + zlib.crc32(g.encode()) % (NGRAM_BUCKETS - 1) for g in grams]


@dataclass
class Vocabulary:
    words: list[str]  # index = id; 0 is <pad>, 1 is <unk>
    # A word not learnt, read as a learnt word that means the same (colours.colour_alias:
    # "crimson" -> "red"): its id and trigrams. None in training, where every word the
    # batches hold is either learnt or meant to be UNK.
    aliases: Callable[[str], str | None] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        self.index = {w: i for i, w in enumerate(self.words)}
        self._cache: dict[str, tuple[int, list[int]]] = {}

    def _word(self, word: str) -> tuple[int, list[int]]:
        known = self._cache.get(word)
        if known is None:
            meant = self.aliases(word) if self.aliases and word not in self.index else None
            if meant is not None and meant in self.index:
                known = self._word(meant)
            else:
                grams = word_ngrams(word)
                known = (self.index.get(word, UNK), grams + [0] * (MAX_NGRAMS - len(grams)))
            self._cache[word] = known
        return known

    @classmethod
    def build(cls, sentences: Iterable[str], min_count: int = 2) -> Vocabulary:
        counts = Counter(w for s in sentences for w in tokenize(s))
        kept = sorted(w for w, c in counts.items() if c >= min_count)
        return cls(["<pad>", "<unk>", *kept])

    def __len__(self) -> int:
        return len(self.words)

    def encode(self, sentences: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Word ids (S, L) and trigram ids (S, L, MAX_NGRAMS), padded with 0."""
        tokens = [[self._word(w) for w in tokenize(s)] for s in sentences]
        length = max(len(t) for t in tokens)
        pad = (PAD, [0] * MAX_NGRAMS)
        rows = [t + [pad] * (length - len(t)) for t in tokens]
        ids = torch.tensor([[w[0] for w in row] for row in rows], dtype=torch.long)
        grams = torch.tensor([[w[1] for w in row] for row in rows], dtype=torch.long)
        return ids, grams


# --- grids: B pictures with up to K sentences each, as training batches hold them --------

SentenceVectors = Callable[[list[str]], torch.Tensor]  # texts -> (S, D); '' -> zeros


def flat_grid(texts: list[list[str]]) -> tuple[int, list[str]]:
    """B lists of up to K sentences -> K and the B * K sentences, '' where a row is short."""
    k = max(len(t) for t in texts)
    return k, [t for row in texts for t in row + [""] * (k - len(row))]


def encode_grid(vocab: Vocabulary, texts: list[list[str]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Sentences per picture (B lists of K, '' for none) -> ids (B, K, L), grams."""
    b, (k, flat) = len(texts), flat_grid(texts)
    ids, grams = vocab.encode([t or "<pad>" for t in flat])
    empty = torch.tensor([not t for t in flat])
    ids[empty], grams[empty] = 0, 0
    ids[empty, 0] = 1  # an empty slot reads as one UNK word so the LSTM has something
    return ids.reshape(b, k, -1), grams.reshape(b, k, *grams.shape[1:])


def vector_grid(table: SentenceVectors | None, texts: list[list[str]]
                ) -> torch.Tensor | None:
    """The pretrained encoder's vectors (B, K, D) of a grid of sentences, if it reads them."""
    if table is None:
        return None
    k, flat = flat_grid(texts)
    return table(flat).reshape(len(texts), k, -1)
