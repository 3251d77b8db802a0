"""A trained listener, ready to score detections and boxes for sentences."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from orchestrator.checkpoints import read_checkpoint
from orchestrator.imaging import height_map
from plugins.grounder.listener.features import scene_features
from plugins.grounder.listener.model import CHECKPOINT_FORMAT, Listener, ListenerConfig, collate
from plugins.grounder.listener.text import Vocabulary

SURE_DESTINATION = 0.5  # below this the instruction's own box guess yields to the replies


@dataclass
class LoadedListener:
    model: Listener
    vocab: Vocabulary
    meta: dict

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> LoadedListener:
        data = read_checkpoint(path, "listener", CHECKPOINT_FORMAT)
        model = Listener(ListenerConfig(**data["config"]))
        model.load_state_dict(data["model"])
        model.eval()
        meta = {k: data.get(k) for k in ("epoch", "epochs", "history", "options")}
        return cls(model, Vocabulary(data["vocab"]), meta)

    @torch.no_grad()
    def ground(self, sentences: list[str], rgb: np.ndarray, depth: np.ndarray,
               boxes: list[list[float]]) -> tuple[list[float], list[float]]:
        """Summed cosine scores per box, and destination probabilities (tl tr bl br)."""
        if not sentences:
            raise ValueError("listener: no sentence to ground")
        if not boxes:
            return [], [0.25] * 4
        features = scene_features(rgb, height_map(depth), np.asarray(boxes, np.float32))
        batch = collate([features])
        ids, grams = self.vocab.encode(sentences)
        scores = self.model.scores(batch, ids[None], grams[None])[0]  # (S, N)
        total = scores.sum(0)
        best = int(total.argmax())
        where = features.quadrant[best].repeat(len(sentences))
        probs = torch.softmax(self.model.destination_logits(ids, grams, where), -1)
        # The instruction names the destination; a reply ("the one in the left box") is
        # about the target, so it counts only when the instruction left the box open.
        destination = probs[0]
        if len(sentences) > 1 and float(destination.max()) < SURE_DESTINATION:
            destination = torch.softmax(torch.log(probs.clamp(min=1e-6)).sum(0), -1)
        return [float(s) for s in total], [float(p) for p in destination]
