"""A trained listener, ready to score detections and boxes for sentences."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from orchestrator.checkpoints import read_checkpoint
from orchestrator.imaging import height_map
from plugins.grounder.listener.features import SceneFeatures, scene_features
from plugins.grounder.listener.model import (
    CHECKPOINT_FORMAT,
    Listener,
    ListenerConfig,
    SceneBatch,
    collate,
)
from plugins.grounder.listener.sentence import SentenceEncoder, shared_encoder
from plugins.grounder.listener.text import Vocabulary

SURE_DESTINATION = 0.5  # below this the instruction's own box guess yields to the replies


@dataclass
class _Seen:
    """One frame's candidates as the network read them, kept for the next sentence."""

    rgb: np.ndarray
    depth: np.ndarray
    boxes: list[list[float]]
    features: SceneFeatures
    batch: SceneBatch
    encoded: tuple[torch.Tensor, torch.Tensor]


@dataclass
class LoadedListener:
    model: Listener
    vocab: Vocabulary
    meta: dict
    # the pretrained sentence encoder, where the listener was trained with one
    sentences: SentenceEncoder | None = None
    # The last frame's candidate features and vectors: a clarification grounds the same
    # frame and boxes again with one more sentence, and these are most of the cost.
    _seen: _Seen | None = field(default=None, repr=False)

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> LoadedListener:
        data = read_checkpoint(path, "listener", CHECKPOINT_FORMAT)
        model = Listener(ListenerConfig(**data["config"]))
        model.load_state_dict(data["model"])
        model.eval()
        meta = {k: data.get(k) for k in ("epoch", "epochs", "history", "options")}
        encoder = shared_encoder() if model.config.sentence_dim else None
        return cls(model, Vocabulary(data["vocab"]), meta, encoder)

    @torch.no_grad()
    def ground(self, sentences: list[str], rgb: np.ndarray, depth: np.ndarray,
               boxes: list[list[float]]) -> tuple[list[float], list[float]]:
        """Summed cosine scores per box, and destination probabilities (tl tr bl br)."""
        if not sentences:
            raise ValueError("listener: no sentence to ground")
        if not boxes:
            return [], [0.25] * 4
        seen = self._read(rgb, depth, boxes)
        features, batch = seen.features, seen.batch
        ids, grams = self.vocab.encode(sentences)
        vectors = self.sentences.encode(sentences) if self.sentences is not None else None
        scores = self.model.scores(batch, ids[None], grams[None], seen.encoded,
                                   vectors[None] if vectors is not None else None)[0]  # (S, N)
        total = scores.sum(0)
        best = int(total.argmax())
        where = features.quadrant[best].repeat(len(sentences))
        probs = torch.softmax(self.model.destination_logits(ids, grams, where, vectors), -1)
        # The instruction names the destination; a reply ("the one in the left box") is
        # about the target, so it counts only when the instruction left the box open.
        destination = probs[0]
        if len(sentences) > 1 and float(destination.max()) < SURE_DESTINATION:
            destination = torch.softmax(torch.log(probs.clamp(min=1e-6)).sum(0), -1)
        return [float(s) for s in total], [float(p) for p in destination]

    def _read(self, rgb: np.ndarray, depth: np.ndarray, boxes: list[list[float]]) -> _Seen:
        """The candidates' features and vectors, reused when the same frame arrays (the
        very objects, not equal copies: a frame is never changed once taken) come back
        with the same boxes."""
        seen = self._seen
        if (seen is not None and seen.rgb is rgb and seen.depth is depth
                and seen.boxes == boxes):
            return seen
        features = scene_features(rgb, height_map(depth), np.asarray(boxes, np.float32),
                                  self.model.config.crop)
        batch = collate([features])
        seen = _Seen(rgb, depth, [list(b) for b in boxes], features, batch,
                     self.model.objects(batch))
        self._seen = seen
        return seen
