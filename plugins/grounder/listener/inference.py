"""A trained listener, ready to score detections and boxes for sentences."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from orchestrator.checkpoints import fold_batch_norms, read_checkpoint
from orchestrator.imaging import height_map
from orchestrator.types import BOX_CODES
from plugins.grounder.listener.colours import colour_alias
from plugins.grounder.listener.features import SceneFeatures, crops, scene_features
from plugins.grounder.listener.model import (
    CHECKPOINT_FORMAT,
    Listener,
    ListenerConfig,
    SceneBatch,
    collate,
    drop_words,
)
from plugins.grounder.listener.neighbours import WordNeighbours
from plugins.grounder.listener.places import source_box
from plugins.grounder.listener.ranks import (
    RankPhrase,
    lead_with,
    pick_by_rank,
    rank_phrase,
    reply_scores,
)
from plugins.grounder.listener.relations import (
    RelationPhrase,
    box_tops,
    relation_fits,
    relation_phrase,
)
from plugins.grounder.listener.sentence import SentenceEncoder, shared_encoder
from plugins.grounder.listener.text import Vocabulary

SURE_DESTINATION = 0.5  # below this the instruction's own box guess yields to the replies
# A sentence that says which box its target lies in ("the one in the bottom right box")
# names the surest thing people say about a place: the candidates in the other boxes
# lose this much on that sentence's score, twice the training margin, so a strong colour
# or neighbour word elsewhere in it cannot outweigh the box (docs/grounder.md, "The box
# the target lies in")
SOURCE_BOX_COST = 0.2
# How much a group member's relation to the neighbour weighs beside the network's own
# score: each member loses twice its fit's shortfall from the best-fitting member's
# (measured against 1.0 and the rank's way of leading, docs/grounder.md)
RELATION_WEIGHT = 2.0
# Other looks at each candidate: its box shifted by this share of its width or height,
# left, right, up and down. Training jitters boxes about as much (train.jitter_boxes), so
# each look is one the network knows; the mean vector depends less on where the detector
# happened to put the box (docs/grounder.md, "Shifted crops").
VIEW_SHIFTS = ((0.05, 0.0), (-0.05, 0.0), (0.0, 0.05), (0.0, -0.05))
# Other readings of each sentence: it again with each word in turn dropped as training's
# word dropout drops one (model.drop_words: its id read as UNK, its trigrams gone). The
# score is the mean over the readings, so no one word decides a choice alone
# (docs/grounder.md, "Dropped-word readings"). Shorter sentences are read only as said:
# without one of two words, too little is left to read.
DROPPED_WORDS_MIN_LENGTH = 3


def dropped_word_readings(ids: torch.Tensor, grams: torch.Tensor, first: int
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Texts' word ids (T, L) and trigrams (T, L, G) -> the rows to read: every text as
    it is, then, for each of the `first` texts that has at least DROPPED_WORDS_MIN_LENGTH
    words, once per word with that word dropped; and each row's text (R,)."""
    rows_ids, rows_grams, owners = [ids], [grams], [torch.arange(len(ids))]
    for text, length in enumerate((ids[:first] > 0).sum(1).tolist()):
        if length < DROPPED_WORDS_MIN_LENGTH:
            continue
        # row k drops word k: the first `length` columns of an identity matrix
        dropped = torch.eye(length, ids.shape[1], dtype=torch.bool)
        dropped_ids, dropped_grams = drop_words(ids[text].expand(length, -1),
                                                grams[text].expand(length, -1, -1), dropped)
        rows_ids.append(dropped_ids)
        rows_grams.append(dropped_grams)
        owners.append(torch.full((length,), text))
    return torch.cat(rows_ids), torch.cat(rows_grams), torch.cat(owners)


def mean_by_text(scores: torch.Tensor, owners: torch.Tensor, texts: int) -> torch.Tensor:
    """Rows' scores (R, N) -> each text's mean over its rows (texts, N)."""
    total = torch.zeros((texts, scores.shape[1]), dtype=scores.dtype).index_add_(0, owners,
                                                                                 scores)
    return total / torch.bincount(owners, minlength=texts)[:, None].to(scores.dtype)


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
    boxes: np.ndarray  # (N, 4) pixels, as FrameReading.boxes
    features: SceneFeatures
    batch: SceneBatch
    encoded: tuple[torch.Tensor, torch.Tensor]


@dataclass
class SentenceReading:
    """One listener's reading of the sentences about one frame, before ranks are read."""

    scores: np.ndarray  # (sentences, boxes): each sentence's cosine score per candidate
    rests: np.ndarray  # (ranked sentences, boxes): each ranked one without its rank words
    extra: np.ndarray  # (extra texts, boxes): the relations' parts (relations.py)
    ids: torch.Tensor  # the sentences' words and trigrams, for the destination head
    grams: torch.Tensor
    vectors: torch.Tensor | None  # the sentence encoder's, where the listener has one
    quadrant: torch.Tensor  # each candidate's box quadrant


class FrameReading:
    """What every listener reads alike of one frame and its boxes: the height map and the
    candidates' features, with crops made once per crop side asked for."""

    def __init__(self, rgb: np.ndarray, depth: np.ndarray, boxes: list[list[float]]) -> None:
        self.rgb, self.depth = rgb, depth
        self.boxes = np.asarray(boxes, np.float32)
        self._heights: np.ndarray | None = None
        self._by_crop: dict[int, SceneFeatures] = {}
        self._views: dict[int, torch.Tensor] = {}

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

    def shifted_crops(self, crop: int) -> torch.Tensor:
        """(V, 1, N, 4, crop, crop): each box's crop again with the box moved by each of
        VIEW_SHIFTS, all cut in one pass."""
        if crop not in self._views:
            x, y, w, h = self.boxes.T
            moved = [np.column_stack([x + dx * w, y + dy * h, w, h]) for dx, dy in VIEW_SHIFTS]
            cut = crops(self.rgb, self.heights, np.concatenate(moved).astype(np.float32), crop)
            self._views[crop] = cut.reshape(len(VIEW_SHIFTS), 1, len(self.boxes), *cut.shape[1:])
        return self._views[crop]


@dataclass
class LoadedListener:
    model: Listener
    vocab: Vocabulary
    meta: dict
    # the pretrained sentence encoder, where the listener was trained with one
    sentences: SentenceEncoder | None = None
    # read "the second can from the left" as a rank among "the can"s (ranks.py)
    read_ranks: bool = True
    # read "the can next to the mug" as the can beside what "the mug" fits (relations.py)
    read_relations: bool = True
    # read each candidate's crop at VIEW_SHIFTS too, and average the vectors
    shifted_views: bool = False
    # read each sentence with each word dropped in turn too, and average the scores
    dropped_words: bool = False
    # read the box a sentence says its target lies in, and keep the target to it
    read_source_box: bool = False
    # The last frame's candidate features and vectors: a clarification grounds the same
    # frame and boxes again with one more sentence, and these are most of the cost.
    _seen: _Seen | None = field(default=None, repr=False)

    @classmethod
    def from_checkpoint(cls, path: str | Path, colour_names: bool = True,
                        neighbour_similarity: float | None = None,
                        read_ranks: bool = True, read_relations: bool = True,
                        shifted_views: bool = False, dropped_words: bool = False,
                        read_source_box: bool = False) -> LoadedListener:
        """`colour_names`: read a colour name it never learnt as its palette colour's
        word (colours.py); `neighbour_similarity`: read another word it never learnt as
        the learnt word nearest in meaning, when at least this close (neighbours.py);
        `read_ranks`: read an ordinal as a rank along a side (ranks.py);
        `read_relations`: read a relation to a neighbour as the group member beside what
        the neighbour's words fit (relations.py); `shifted_views`: read each candidate's
        crop at VIEW_SHIFTS too and average its vectors; `dropped_words`: read each
        sentence with each word dropped in turn too (dropped_word_readings) and average
        the scores; `read_source_box`: read the box a sentence says its target lies in
        (places.py) and keep its rank, relation and score to that box (located). The
        plugin does all of these by default; with none, sentences and crops are read
        exactly as in training."""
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
        return cls(model, vocab, meta, encoder, read_ranks, read_relations, shifted_views,
                   dropped_words, read_source_box)

    def ground(self, sentences: list[str], rgb: np.ndarray, depth: np.ndarray,
               boxes: list[list[float]]) -> tuple[list[float], list[float]]:
        """Summed cosine scores per box, and destination probabilities (tl tr bl br)."""
        return ground_together([self], sentences, rgb, depth, boxes)

    @torch.no_grad()
    def read_sentences(self, sentences: list[str], phrases: list[RankPhrase | None],
                       read: FrameReading, extra: list[str] | None = None
                       ) -> SentenceReading:
        """The network's scores of every sentence, of every ranked one again without
        its rank words (`phrases`, one per sentence), and of the `extra` texts, for the
        frame and boxes of `read`."""
        seen = self._read(read)
        rests = [p.rest for p in phrases if p is not None]
        texts = sentences + rests + list(extra or [])
        ids, grams = self.vocab.encode(texts)
        vectors = self.sentences.encode(texts) if self.sentences is not None else None
        n, r = len(sentences), len(sentences) + len(rests)
        rows_ids, rows_grams, owners = ids, grams, torch.arange(len(texts))
        if self.dropped_words:
            # the sentences only: a rank's or relation's parts are phrases cut out of one,
            # read as they are to weigh where each part's own words fit
            rows_ids, rows_grams, owners = dropped_word_readings(ids, grams, n)
        # a pretrained sentence vector is the sentence's as said: training drops no
        # word from it either (model.TextEncoder)
        row_vectors = vectors[owners] if vectors is not None else None
        scores = self.model.scores(seen.batch, rows_ids[None], rows_grams[None], seen.encoded,
                                   row_vectors[None] if row_vectors is not None else None)[0]
        scores = mean_by_text(scores, owners, len(texts)).numpy()
        return SentenceReading(scores[:n], scores[n:r], scores[r:], ids[:n], grams[:n],
                               vectors[:n] if vectors is not None else None,
                               seen.features.quadrant)

    @torch.no_grad()
    def destinations(self, reading: SentenceReading, best: int) -> np.ndarray:
        """Each sentence's destination probabilities (sentences, 4), the target being
        candidate `best`."""
        where = reading.quadrant[best].repeat(len(reading.ids))
        logits = self.model.destination_logits(reading.ids, reading.grams, where,
                                               reading.vectors)
        return torch.softmax(logits, -1).numpy()

    def _read(self, read: FrameReading) -> _Seen:
        """The candidates' features and vectors, reused when the same frame arrays (the
        very objects, not equal copies: a frame is never changed once taken) come back
        with the same boxes."""
        seen = self._seen
        if (seen is not None and seen.rgb is read.rgb and seen.depth is read.depth
                and np.array_equal(seen.boxes, read.boxes)):
            return seen
        features = read.features(self.model.config.crop)
        batch = collate([features])
        views = read.shifted_crops(self.model.config.crop) if self.shifted_views else None
        seen = _Seen(read.rgb, read.depth, read.boxes, features, batch,
                     self.model.objects(batch, views))
        self._seen = seen
        return seen


@dataclass
class ListenerEnsemble:
    """Several listeners read as one: the mean of their scores for each sentence (a
    cosine scale still) and of their destination probabilities. Listeners trained apart
    make different mistakes, and the mean makes fewer."""

    members: list[LoadedListener]

    def ground(self, sentences: list[str], rgb: np.ndarray, depth: np.ndarray,
               boxes: list[list[float]]) -> tuple[list[float], list[float]]:
        """As LoadedListener.ground, with the members' mean scores."""
        return ground_together(self.members, sentences, rgb, depth, boxes)


def ground_together(members: list[LoadedListener], sentences: list[str], rgb: np.ndarray,
                    depth: np.ndarray, boxes: list[list[float]]
                    ) -> tuple[list[float], list[float]]:
    """Summed cosine scores per box and destination probabilities (tl tr bl br), the
    members' mean. Ranks are read once, on the mean scores (ranks.py); the members read
    the frame's features once between them (FrameReading)."""
    if not sentences:
        raise ValueError("listener: no sentence to ground")
    if not boxes:
        return [], [0.25] * 4
    read = FrameReading(rgb, depth, boxes)
    phrases = ([rank_phrase(s) for s in sentences] if members[0].read_ranks
               else [None] * len(sentences))
    # a sentence's relation to a neighbour, where it names no rank (relations.py)
    related = [relation_phrase(s) if members[0].read_relations and p is None else None
               for s, p in zip(sentences, phrases, strict=True)]
    extra = [t for r in related if r is not None for t in (r.rest, r.anchor)]
    readings = [member.read_sentences(sentences, phrases, read, extra) for member in members]
    scores = np.mean([r.scores for r in readings], axis=0).astype(np.float32)
    rests = np.mean([r.rests for r in readings], axis=0).astype(np.float32)
    # the destination head is told the best candidate's box; read it once for the best
    # so far, which names each sentence's source box, and again only if the best moves
    first = int(scores.sum(0).argmax())
    heads = read_destinations(members, readings, first) if members[0].read_source_box else None
    inside = (source_boxes(sentences, heads, readings[0].quadrant.numpy())
              if heads is not None else [None] * len(sentences))
    scores = ranks_read(phrases, scores, rests, read.boxes, inside)
    if extra:
        parts = np.mean([r.extra for r in readings], axis=0).astype(np.float32)
        scores = relations_read(related, scores, parts, read, inside)
    scores = located(scores, inside)
    total = scores.sum(0)
    best = int(total.argmax())
    probs = (heads if heads is not None and best == first
             else read_destinations(members, readings, best))
    # The instruction names the destination; a reply ("the one in the left box") is
    # about the target, so it counts only when the instruction left the box open.
    destination = torch.from_numpy(probs[0])
    if len(sentences) > 1 and float(destination.max()) < SURE_DESTINATION:
        logs = torch.log(torch.from_numpy(probs).clamp(min=1e-6)).sum(0)
        destination = torch.softmax(logs, -1)
    return [float(v) for v in total], [float(v) for v in destination]


def read_destinations(members: list[LoadedListener], readings: list[SentenceReading],
                      best: int) -> np.ndarray:
    """Each sentence's destination probabilities (sentences, 4), the members' mean, the
    target being candidate `best`."""
    return np.mean([m.destinations(r, best) for m, r in zip(members, readings, strict=True)],
                   axis=0)


def source_boxes(sentences: list[str], heads: np.ndarray, quadrant: np.ndarray
                 ) -> list[np.ndarray | None]:
    """For each sentence, which candidates (by `quadrant`, BOX_CODES order) lie in the
    box it says its target lies in (places.source_box: a box it names other than its
    destination, the argmax of its row of `heads`), or None where it names no such box
    or no candidate lies there."""
    inside: list[np.ndarray | None] = []
    for sentence, head in zip(sentences, heads, strict=True):
        named = source_box(sentence, BOX_CODES[int(head.argmax())])
        mask = quadrant == BOX_CODES.index(named) if named is not None else None
        inside.append(mask if mask is not None and mask.any() else None)
    return inside


def located(scores: np.ndarray, inside: list[np.ndarray | None]) -> np.ndarray:
    """Each sentence's scores less SOURCE_BOX_COST for the candidates outside the box it
    says its target lies in (`inside`, from source_boxes)."""
    scores = scores.copy()
    for i, mask in enumerate(inside):
        if mask is not None:
            scores[i] -= SOURCE_BOX_COST * (~mask)
    return scores


def within(rest: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """A sentence's scores without its rank or relation, for forming the group, kept to
    the box the sentence names (`mask`): "the second toy from the top in the upper right
    tray" counts that tray's toys."""
    return rest if mask is None else np.where(mask, rest, -np.inf).astype(np.float32)


def relations_read(related: list[RelationPhrase | None], scores: np.ndarray,
                   parts: np.ndarray, read: FrameReading,
                   inside: list[np.ndarray | None]) -> np.ndarray:
    """Each sentence's scores with its relation to a neighbour read (relations.py):
    `parts` holds, in order, the scores of each related sentence without the relation
    and of the neighbour's words; the group is kept to the box each sentence names
    (`inside`, from source_boxes)."""
    scores = scores.copy()
    tops = box_tops(read.heights, read.boxes)
    found = [(i, r) for i, r in enumerate(related) if r is not None]
    for k, (i, phrase) in enumerate(found):
        fitted = relation_fits(phrase, within(parts[2 * k], inside[i]), parts[2 * k + 1],
                               read.boxes, tops)
        if fitted is None:
            continue
        group, fit = fitted
        scores[i][group] += RELATION_WEIGHT * (fit - fit.max())
    return scores


def ranks_read(phrases: list[RankPhrase | None], scores: np.ndarray, rests: np.ndarray,
               boxes: np.ndarray, inside: list[np.ndarray | None]) -> np.ndarray:
    """Each sentence's scores (sentences, boxes) with its rank read (ranks.py): `rests`
    holds the scores of each ranked sentence without its rank words, in order; the
    group is kept to the box each sentence names (`inside`, from source_boxes)."""
    scores = scores.copy()
    ranked = [(i, p) for i, p in enumerate(phrases) if p is not None]
    for (i, phrase), rest in zip(ranked, rests, strict=True):
        # in order: a reply's rank may count among what the sentences before it fit
        replied = (reply_scores(phrase, scores[:i].sum(0), rest, scores[i], boxes)
                   if i > 0 else None)
        if replied is not None:
            scores[i] = replied
            continue
        picked = pick_by_rank(phrase, within(rest, inside[i]), scores[i], boxes)
        if picked is not None:
            scores[i] = lead_with(scores[i], *picked)
    return scores
