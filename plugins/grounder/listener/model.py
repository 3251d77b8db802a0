"""The listener network (paper section III-B), with the destination classifier.

Image side, per candidate: a small CNN over the crop (colour + height), an MLP over the
box's geometry, and the paper's relational features (pooled differences to all other
objects). Text side: word + character-trigram embeddings, a bidirectional LSTM and
attention pooling. The target score is the cosine between the sentence vector and the
candidate vector, in [-1, 1].

Two text-conditioned additions let a sentence speak about *other* objects, which the
pooled features alone cannot: a "group" query weighs every object by how well it fits
the description, so a candidate can count the fitting objects left of it or behind it
("the second can from the left", "the bigger one"); a "landmark" query attends to the
object a relation names ("next to the duck") and brings in where that object is.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from plugins.grounder.listener.features import (
    CROP,
    GEOMETRY_DIM,
    INDICATOR_DIM,
    PAIR_DIM,
    POOLED_DIM,
    SceneFeatures,
)
from plugins.grounder.listener.text import NGRAM_BUCKETS, UNK

CHECKPOINT_FORMAT = 1  # what a saved listener holds; bump when its layout changes


@dataclass
class ListenerConfig:
    vocab_size: int
    embed_dim: int = 64
    hidden: int = 96
    joint_dim: int = 128
    relation_dim: int = 32
    word_dropout: float = 0.1
    geometry_dim: int = GEOMETRY_DIM
    # width of a pretrained sentence vector read beside the LSTM (sentence.py); 0: none
    sentence_dim: int = 0
    # crop side the CNN reads; it pools globally, so a listener can be retrained at another
    crop: int = CROP

    def to_dict(self) -> dict:
        return asdict(self)


def drop_words(ids: torch.Tensor, grams: torch.Tensor, dropped: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Word ids (..., L) and trigrams (..., L, G) with the words where `dropped` (..., L)
    is true dropped, as the word dropout drops them in training and the dropped-word
    readings at run time (inference.py): the id read as UNK, the trigrams gone."""
    return (torch.where(dropped, torch.full_like(ids, UNK), ids),
            grams.masked_fill(dropped[..., None], 0))


class TextEncoder(nn.Module):
    """Word ids (S, L) + trigram ids (S, L, G) -> `heads` attention-pooled vectors."""

    def __init__(self, config: ListenerConfig, heads: int) -> None:
        super().__init__()
        self.words = nn.Embedding(config.vocab_size, config.embed_dim, padding_idx=0)
        self.grams = nn.EmbeddingBag(NGRAM_BUCKETS, config.embed_dim, mode="mean",
                                     padding_idx=0)
        self.lstm = nn.LSTM(config.embed_dim, config.hidden, batch_first=True,
                            bidirectional=True)
        self.attention = nn.Linear(2 * config.hidden, heads)
        self.word_dropout = config.word_dropout
        self.out_dim = 2 * config.hidden
        self.heads = heads
        self.sentence: nn.Linear | None = None
        if config.sentence_dim:
            # zero at first: a listener extended from a trained one starts as that one
            self.sentence = nn.Linear(config.sentence_dim, heads * self.out_dim)
            nn.init.zeros_(self.sentence.weight)
            nn.init.zeros_(self.sentence.bias)

    def forward(self, ids: torch.Tensor, grams: torch.Tensor,
                vectors: torch.Tensor | None = None) -> torch.Tensor:
        """`vectors` (S, sentence_dim): the pretrained encoder's, where the config has one."""
        present = ids > 0
        if self.training and self.word_dropout > 0:
            # a dropped word loses its id and its spelling: the sentence must still be read
            dropped = (torch.rand(ids.shape, device=ids.device) < self.word_dropout) & present
            ids, grams = drop_words(ids, grams, dropped)
        s, length, g = grams.shape
        gram_vectors = self.grams(grams.reshape(-1, g)).reshape(s, length, -1)
        x = self.words(ids) + gram_vectors
        # packed: the backward direction must start at each sentence's own last word, or
        # a sentence would read differently depending on how long its batch-mates are
        lengths = present.sum(1).clamp(min=1).cpu()
        packed = nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True,
                                                   enforce_sorted=False)
        hidden, _ = self.lstm(packed)
        hidden, _ = nn.utils.rnn.pad_packed_sequence(hidden, batch_first=True,
                                                     total_length=length)
        weights = self.attention(hidden).masked_fill(~present[..., None], float("-inf"))
        weights = torch.softmax(weights, dim=1)  # over the words, per head
        pooled = torch.einsum("slh,sld->shd", weights, hidden)
        if self.sentence is not None:
            if vectors is None:
                raise ValueError("this listener reads pretrained sentence vectors; none given")
            pooled = pooled + self.sentence(vectors).reshape(s, self.heads, self.out_dim)
        return pooled


def _conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class CropCNN(nn.Module):
    """(M, 4, side, side) crops -> (M, out) vectors (global pooling: any side)."""

    def __init__(self, out: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            _conv(4, 16), nn.MaxPool2d(2),
            _conv(16, 32), _conv(32, 32), nn.MaxPool2d(2),
            _conv(32, 64), nn.MaxPool2d(2),
            _conv(64, out),
        )
        self.last = False  # channels-last input (channels_last())

    def channels_last(self) -> CropCNN:
        """Run on channels-last tensors: for the few crops of one frame on a CPU, the
        convolutions and pooling take about a quarter less time (same results)."""
        self.to(memory_format=torch.channels_last)
        self.last = True
        return self

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        if self.last:
            crops = crops.contiguous(memory_format=torch.channels_last)
        x = self.layers(crops)
        return x.mean((2, 3)) + x.amax((2, 3))


@dataclass
class SceneBatch:
    """B pictures padded to N candidates each."""

    crops: torch.Tensor  # (B, N, 4, 32, 32)
    geometry: torch.Tensor  # (B, N, GEOMETRY_DIM)
    pooled: torch.Tensor  # (B, N, POOLED_DIM)
    pairs: torch.Tensor  # (B, N, N, PAIR_DIM)
    indicators: torch.Tensor  # (B, N, N, INDICATOR_DIM)
    mask: torch.Tensor  # (B, N) bool: a real candidate


def collate(features: list[SceneFeatures]) -> SceneBatch:
    """Pad B pictures' features to the most candidates among them."""
    b, n = len(features), max(len(f.quadrant) for f in features)
    first = features[0]
    crops = torch.zeros(b, n, *first.crops.shape[1:])
    geometry = torch.zeros(b, n, first.geometry.shape[1])
    pooled = torch.zeros(b, n, first.pooled.shape[1])
    pairs = torch.zeros(b, n, n, first.pairs.shape[2])
    indicators = torch.zeros(b, n, n, first.indicators.shape[2])
    mask = torch.zeros(b, n, dtype=torch.bool)
    for i, f in enumerate(features):
        m = len(f.quadrant)
        crops[i, :m], geometry[i, :m], pooled[i, :m] = f.crops, f.geometry, f.pooled
        pairs[i, :m, :m], indicators[i, :m, :m] = f.pairs, f.indicators
        mask[i, :m] = True
    return SceneBatch(crops, geometry, pooled, pairs, indicators, mask)


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    logits = logits.masked_fill(~mask, float("-inf"))
    out = torch.softmax(logits, dim=dim)
    return torch.nan_to_num(out, nan=0.0)  # rows with nothing to attend to


def _centred(vectors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Vectors minus their mean over the picture's candidates (dim -2).

    What all candidates share says nothing about which one is meant; left in, it grows
    during training until every cosine is the same (a collapse seen without this)."""
    mask = mask.to(vectors.dtype)
    mean = (vectors * mask).sum(-2, keepdim=True) / mask.sum(-2, keepdim=True).clamp(min=1)
    return vectors - mean


class Listener(nn.Module):
    def __init__(self, config: ListenerConfig) -> None:
        super().__init__()
        self.config = config
        d, r = config.joint_dim, config.relation_dim
        self.text = TextEncoder(config, heads=3)  # group, landmark, target
        t = self.text.out_dim
        self.group_query = nn.Linear(t, d)
        self.landmark_query = nn.Linear(t, d)
        self.target_query = nn.Sequential(nn.Linear(t, d), nn.ReLU(), nn.Linear(d, d))
        self.cnn = CropCNN(d)
        self.geometry = nn.Sequential(nn.Linear(config.geometry_dim, 32), nn.ReLU())
        self.object = nn.Sequential(nn.Linear(d + 32 + POOLED_DIM, d), nn.ReLU(),
                                    nn.Linear(d, d))
        self.relation = nn.Sequential(nn.Linear(PAIR_DIM, r), nn.ReLU(), nn.Linear(r, r))
        self.fuse = nn.Sequential(nn.Linear(d + INDICATOR_DIM + r, d + r), nn.ReLU(),
                                  nn.Linear(d + r, d))
        self.group_scale = nn.Parameter(torch.tensor(5.0))
        self.group_bias = nn.Parameter(torch.tensor(0.0))
        self.landmark_scale = nn.Parameter(torch.tensor(10.0))
        # destination classifier: the same text architecture, its own weights
        self.destination_text = TextEncoder(config, heads=1)
        self.destination = nn.Sequential(nn.Linear(t + 4, d), nn.ReLU(), nn.Linear(d, 4))

    def objects(self, scenes: SceneBatch, other_views: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per candidate vectors (B, N, d) and relation codes (B, N, N, r). With
        `other_views` (V, B, N, C, S, S), more crops of each candidate (the box shifted a
        little), a candidate's vector is the mean of its vectors from every crop."""
        b, n = scenes.mask.shape
        crops = scenes.crops[None]
        if other_views is not None:
            crops = torch.cat([crops, other_views.to(crops.dtype)])
        views = crops.shape[0]
        visual = self.cnn(crops.reshape(views * b * n, *crops.shape[3:])).reshape(views, b, n, -1)
        rest = torch.cat([self.geometry(scenes.geometry), scenes.pooled], -1)
        vectors = self.object(torch.cat([visual, rest.expand(views, -1, -1, -1)], -1))
        return vectors.mean(0), self.relation(scenes.pairs)

    def scores(self, scenes: SceneBatch, ids: torch.Tensor, grams: torch.Tensor,
               encoded: tuple[torch.Tensor, torch.Tensor] | None = None,
               sentence_vectors: torch.Tensor | None = None) -> torch.Tensor:
        """Cosine scores (B, K, N) of K sentences per picture (ids (B, K, L), pretrained
        `sentence_vectors` (B, K, D) where the config has them) for each candidate;
        padded candidates score -2."""
        b, k, length = ids.shape
        vectors, relations = encoded if encoded is not None else self.objects(scenes)
        flat = sentence_vectors.reshape(b * k, -1) if sentence_vectors is not None else None
        pooled = self.text(ids.reshape(b * k, length), grams.reshape(b * k, length, -1), flat)
        pooled = pooled.reshape(b, k, 3, -1)
        mask = scenes.mask
        n = mask.shape[1]
        unit = F.normalize(_centred(vectors, mask[..., None]), dim=-1)  # (B, N, d)

        group = F.normalize(self.group_query(pooled[:, :, 0]), dim=-1)  # (B, K, d)
        fit = torch.sigmoid(self.group_scale * torch.einsum("bkd,bnd->bkn", group, unit)
                            + self.group_bias) * mask[:, None, :]
        counts = torch.einsum("bkj,bijc->bkic", fit, scenes.indicators) / 5.0

        landmark = F.normalize(self.landmark_query(pooled[:, :, 1]), dim=-1)
        logits = self.landmark_scale * torch.einsum("bkd,bnd->bkn", landmark, unit)
        others = ~torch.eye(n, dtype=torch.bool, device=mask.device)
        allowed = (others[None] & mask[:, None, :])[:, None]  # (B, 1, Ni, Nj)
        attend = masked_softmax(logits[:, :, None, :].expand(b, k, n, n), allowed, dim=-1)
        context = torch.einsum("bkij,bijr->bkir", attend, relations)

        fused = self.fuse(torch.cat([vectors[:, None].expand(b, k, n, -1), counts, context], -1))
        target = F.normalize(self.target_query(pooled[:, :, 2]), dim=-1)
        fused = F.normalize(_centred(fused, mask[:, None, :, None]), dim=-1)
        cosine = torch.einsum("bkd,bknd->bkn", target, fused)
        return cosine.masked_fill(~mask[:, None, :], -2.0)

    def destination_logits(self, ids: torch.Tensor, grams: torch.Tensor,
                           target_quadrant: torch.Tensor,
                           sentence_vectors: torch.Tensor | None = None) -> torch.Tensor:
        """(S, 4) logits over tl tr bl br; the target's own box resolves relative names
        ("the box diagonally opposite", "the other top box")."""
        pooled = self.destination_text(ids, grams, sentence_vectors)[:, 0]
        where = F.one_hot(target_quadrant, 4).float()
        return self.destination(torch.cat([pooled, where], -1))
