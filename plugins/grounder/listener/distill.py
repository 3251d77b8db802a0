"""Teachers for `saypick train grounder --teacher`: several trained listeners read as one
(the ensemble the plugin makes of a checkpoint list), whose scores a student learns to
reproduce (docs/grounder.md, "One listener taught by three").

The ensemble is better than each of its listeners, but it reads every frame once per
listener. A student trained to give the ensemble's scores, beside the usual hinges, keeps
much of its judgement at one listener's cost. What is matched is the ranking: the scores
of one sentence over its candidates, as a softmax at a temperature of half the training
margin (a gap of one margin is a factor e^2), so the student learns which objects the
teachers find close and which far, not only which one wins; the summed scores of a
sentence and its answer likewise; and the destination probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch.nn import functional as F

from orchestrator.errors import TrainingError
from plugins.grounder.listener.features import crops
from plugins.grounder.listener.inference import LoadedListener
from plugins.grounder.listener.model import SceneBatch, collate
from plugins.grounder.listener.text import encode_grid, vector_grid

if TYPE_CHECKING:
    from plugins.grounder.listener.train import Batch

TEMPERATURE = 0.05  # half the training margin (MARGIN in train.py)
DESTINATION_WEIGHT = 0.5  # as the destination cross-entropy's weight in the loss


@dataclass
class TeacherTargets:
    """The teachers' mean readings of one batch."""

    scores: torch.Tensor  # (B, K, N) each sentence's cosine scores
    replies: torch.Tensor  # (B, A, N) each answer's scores
    destination: torch.Tensor  # (B, K, 4) destination probabilities


class Teachers:
    """Trained listeners whose mean scores a student is taught to give."""

    def __init__(self, paths: list[str]) -> None:
        if not paths:
            raise TrainingError("--teacher: no checkpoint given")
        missing = [p for p in paths if not Path(p).is_file()]
        if missing:
            raise TrainingError(f"--teacher {missing[0]}: no such file")
        self.paths = list(paths)
        self.members: list[LoadedListener] = []
        for path in paths:
            try:
                # read as the plugin reads them (colour names on), so the student learns
                # the scores the ensemble gives at inference
                self.members.append(LoadedListener.from_checkpoint(path))
            except (OSError, RuntimeError, KeyError, ValueError) as exc:
                raise TrainingError(f"--teacher {path}: {exc}") from exc

    @torch.no_grad()
    def read(self, batch: Batch) -> TeacherTargets:
        """The mean of the teachers' scores for a training batch, each
        teacher reading the same candidates with crops cut at its own side."""
        scores, replies, destination = [], [], []
        read_at: dict[int, SceneBatch] = {}  # crop side -> the batch collated at that side
        for teacher in self.members:
            side = teacher.model.config.crop
            if side not in read_at:  # teachers sharing a crop side share its crops
                features = [f if f.crops.shape[-1] == side else
                            replace(f, crops=crops(s.rgb, s.heights.astype(np.float32),
                                                   c.boxes, side))
                            for f, s, c in zip(batch.features, batch.sources,
                                               batch.candidates, strict=True)]
                read_at[side] = collate(features)
            scenes = read_at[side]
            encoded = teacher.model.objects(scenes)
            table = teacher.sentences.encode if teacher.sentences is not None else None
            ids, grams = encode_grid(teacher.vocab, batch.texts)
            vectors = vector_grid(table, batch.texts)
            scores.append(teacher.model.scores(scenes, ids, grams, encoded, vectors))
            a_ids, a_grams = encode_grid(teacher.vocab, batch.replies)
            replies.append(teacher.model.scores(scenes, a_ids, a_grams, encoded,
                                                vector_grid(table, batch.replies)))
            b, k, length = ids.shape
            logits = teacher.model.destination_logits(
                ids.reshape(b * k, length), grams.reshape(b * k, length, -1),
                batch.quadrant.reshape(-1),
                vectors.reshape(b * k, -1) if vectors is not None else None)
            destination.append(torch.softmax(logits, -1).reshape(b, k, 4))
        return TeacherTargets(torch.stack(scores).mean(0), torch.stack(replies).mean(0),
                              torch.stack(destination).mean(0))


def ranking_loss(student: torch.Tensor, teacher: torch.Tensor, mask: torch.Tensor
                 ) -> torch.Tensor:
    """KL(teacher || student) of the softmax over the candidates at TEMPERATURE, per row of
    (B, R, N) scores where `mask` (B, R, N) marks the real candidates; mean over the rows
    with at least two candidates (one alone has no ranking to learn)."""
    rows = mask.sum(-1) >= 2
    hidden = torch.finfo(student.dtype).min
    log_s = F.log_softmax((student / TEMPERATURE).masked_fill(~mask, hidden), -1)
    p_t = F.softmax((teacher / TEMPERATURE).masked_fill(~mask, hidden), -1)
    log_t = torch.log(p_t.clamp(min=1e-12))
    kl = (p_t * (log_t - log_s) * mask).sum(-1)
    return (kl * rows).sum() / rows.sum().clamp(min=1)


def destination_loss(logits: torch.Tensor, teacher: torch.Tensor, valid: torch.Tensor
                     ) -> torch.Tensor:
    """KL(teacher || student) over the four boxes; logits (S, 4), teacher probabilities
    (S, 4), valid (S,)."""
    kl = (teacher * (torch.log(teacher.clamp(min=1e-12)) - F.log_softmax(logits, -1))).sum(-1)
    return (kl * valid).sum() / valid.sum().clamp(min=1)
