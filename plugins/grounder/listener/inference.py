"""A trained listener, ready to score detections and boxes for sentences."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from orchestrator.checkpoints import fold_batch_norms, read_checkpoint
from orchestrator.imaging import height_map
from plugins.grounder.listener.colours import colour_alias
from plugins.grounder.listener.features import SceneFeatures, crops, scene_features
from plugins.grounder.listener.model import (
    CHECKPOINT_FORMAT,
    Listener,
    ListenerConfig,
    SceneBatch,
    collate,
)
from plugins.grounder.listener.neighbours import WordNeighbours
from plugins.grounder.listener.ranks import lead_with, pick_by_rank, rank_phrase
from plugins.grounder.listener.sentence import SentenceEncoder, shared_encoder
from plugins.grounder.listener.text import Vocabulary

SURE_DESTINATION = 0.5  # below this the instruction's own box guess yields to the replies


def first_reading(readers: list[Callable[[str], str | None]]) -> Callable[[str], str | None]:
    """One alias reader from several, asked in turn: the first that knows the word wins."""
    def read(word: str) -> str | None:
        for reader in readers:
            meant = reader(word)
            if meant is not None:
                return meant
        return None
    return read


@dataclass
class _Seen:
    """One frame's candidates as the network read them, kept for the next sentence."""

    rgb: np.ndarray
    depth: np.ndarray
    boxes: list[list[float]]
    features: SceneFeatures
    batch: SceneBatch
    encoded: tuple[torch.Tensor, torch.Tensor]


class FrameReading:
    """What every listener reads alike of one frame and its boxes: the height map and the
    candidates' features, with crops made once per crop side asked for."""

    def __init__(self, rgb: np.ndarray, depth: np.ndarray, boxes: list[list[float]]) -> None:
        self.rgb, self.depth = rgb, depth
        self.boxes = np.asarray(boxes, np.float32)
        self._heights: np.ndarray | None = None
        self._by_crop: dict[int, SceneFeatures] = {}

    @property
    def heights(self) -> np.ndarray:
        if self._heights is None:  # made when first needed: a listener that kept this
            self._heights = height_map(self.depth)  # frame's reading needs none of it
        return self._heights

    def features(self, crop: int) -> SceneFeatures:
        if crop not in self._by_crop:
            if not self._by_crop:
                self._by_crop[crop] = scene_features(self.rgb, self.heights, self.boxes, crop)
            else:  # everything but the crops is the same at any crop side
                first = next(iter(self._by_crop.values()))
                self._by_crop[crop] = replace(first, crops=crops(self.rgb, self.heights,
                                                                 self.boxes, crop))
        return self._by_crop[crop]


@dataclass
class LoadedListener:
    model: Listener
    vocab: Vocabulary
    meta: dict
    # the pretrained sentence encoder, where the listener was trained with one
    sentences: SentenceEncoder | None = None
    # read "the second can from the left" as a rank among "the can"s (ranks.py)
    read_ranks: bool = True
    # The last frame's candidate features and vectors: a clarification grounds the same
    # frame and boxes again with one more sentence, and these are most of the cost.
    _seen: _Seen | None = field(default=None, repr=False)

    @classmethod
    def from_checkpoint(cls, path: str | Path, colour_names: bool = True,
                        neighbour_similarity: float | None = None,
                        read_ranks: bool = True) -> LoadedListener:
        """`colour_names`: read a colour name it never learnt as its palette colour's
        word (colours.py); `neighbour_similarity`: read another word it never learnt as
        the learnt word nearest in meaning, when at least this close (neighbours.py);
        `read_ranks`: read an ordinal as a rank along a side (ranks.py). The plugin does
        all three by default; with none, sentences are read exactly as in training."""
        data = read_checkpoint(path, "listener", CHECKPOINT_FORMAT)
        model = Listener(ListenerConfig(**data["config"]))
        model.load_state_dict(data["model"])
        fold_batch_norms(model.eval())
        model.cnn.channels_last()
        meta = {k: data.get(k) for k in ("epoch", "epochs", "history", "options")}
        encoder = shared_encoder() if model.config.sentence_dim else None
        readers = [colour_alias] if colour_names else []
        if neighbour_similarity is not None:
            readers.append(WordNeighbours(data["vocab"], neighbour_similarity))
        vocab = Vocabulary(data["vocab"], aliases=first_reading(readers) if readers else None)
        return cls(model, vocab, meta, encoder, read_ranks)

    @torch.no_grad()
    def ground(self, sentences: list[str], rgb: np.ndarray, depth: np.ndarray,
               boxes: list[list[float]], read: FrameReading | None = None
               ) -> tuple[list[float], list[float]]:
        """Summed cosine scores per box, and destination probabilities (tl tr bl br).
        `read`: the frame's features as another listener read them, to share."""
        if not sentences:
            raise ValueError("listener: no sentence to ground")
        if not boxes:
            return [], [0.25] * 4
        seen = self._read(rgb, depth, boxes, read)
        features, batch = seen.features, seen.batch
        phrases = [rank_phrase(s) for s in sentences] if self.read_ranks else []
        ranked = [(i, p) for i, p in enumerate(phrases) if p is not None]
        # each ranked sentence is scored again without its rank words: that is its group
        texts = sentences + [p.rest for _, p in ranked]
        ids, grams = self.vocab.encode(texts)
        vectors = self.sentences.encode(texts) if self.sentences is not None else None
        scores = self.model.scores(batch, ids[None], grams[None], seen.encoded,
                                   vectors[None] if vectors is not None else None)[0]
        scores, rests = scores[:len(sentences)].numpy(), scores[len(sentences):].numpy()
        pixels = np.asarray(boxes, np.float32)
        for (i, phrase), rest in zip(ranked, rests, strict=True):
            picked = pick_by_rank(phrase, rest, scores[i], pixels)
            if picked is not None:
                scores[i] = lead_with(scores[i], *picked)
        ids, grams = ids[:len(sentences)], grams[:len(sentences)]
        if vectors is not None:
            vectors = vectors[:len(sentences)]
        total = torch.from_numpy(scores.sum(0))
        best = int(total.argmax())
        where = features.quadrant[best].repeat(len(sentences))
        probs = torch.softmax(self.model.destination_logits(ids, grams, where, vectors), -1)
        # The instruction names the destination; a reply ("the one in the left box") is
        # about the target, so it counts only when the instruction left the box open.
        destination = probs[0]
        if len(sentences) > 1 and float(destination.max()) < SURE_DESTINATION:
            destination = torch.softmax(torch.log(probs.clamp(min=1e-6)).sum(0), -1)
        return [float(s) for s in total], [float(p) for p in destination]

    def _read(self, rgb: np.ndarray, depth: np.ndarray, boxes: list[list[float]],
              read: FrameReading | None = None) -> _Seen:
        """The candidates' features and vectors, reused when the same frame arrays (the
        very objects, not equal copies: a frame is never changed once taken) come back
        with the same boxes."""
        seen = self._seen
        if (seen is not None and seen.rgb is rgb and seen.depth is depth
                and seen.boxes == boxes):
            return seen
        features = (read or FrameReading(rgb, depth, boxes)).features(self.model.config.crop)
        batch = collate([features])
        seen = _Seen(rgb, depth, [list(b) for b in boxes], features, batch,
                     self.model.objects(batch))
        self._seen = seen
        return seen


@dataclass
class ListenerEnsemble:
    """Several listeners read as one: the mean of their target scores (each the sum over
    the sentences, so still a cosine scale) and of their destination probabilities.
    Listeners trained apart make different mistakes, and the mean makes fewer."""

    members: list[LoadedListener]

    def ground(self, sentences: list[str], rgb: np.ndarray, depth: np.ndarray,
               boxes: list[list[float]]) -> tuple[list[float], list[float]]:
        """As LoadedListener.ground, averaged over the members."""
        read = FrameReading(rgb, depth, boxes) if boxes else None
        readings = [member.ground(sentences, rgb, depth, boxes, read)
                    for member in self.members]
        if len(readings) == 1:
            return readings[0]
        objects = np.mean([r[0] for r in readings], axis=0) if boxes else np.zeros(0)
        destinations = np.mean([r[1] for r in readings], axis=0)
        return [float(v) for v in objects], [float(v) for v in destinations]
