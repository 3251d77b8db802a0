"""`saypick train grounder`: train the listener on generated scenes (docs/grounder.md).

Reads `DATA/train/` (and `DATA/val/` for per-epoch figures): each scene's picture, depth,
the objects' ground-truth boxes and the instructions with their candidates and answers.
Training boxes are jittered the way a detector's boxes differ from the truth.

Loss (the paper's): a hinge with margin m = 0.1 between the right sentence-object pair
and (a) the same sentence with a wrong object, (b) a wrong sentence with the right
object. A sentence written to be ambiguous has no wrong objects among the ones it fits:
those are left out of (a), which is what teaches the scores of look-alikes to stay
within the margin. (c) The same hinge on the summed scores of an ambiguous sentence and
one of its clarifying answers, against every other object: how clarification is used.
(d) Not in the paper: an ambiguous sentence's look-alikes may score at most
LOOKALIKE_GAP below its target, since leaving them out of (a) alone let the network rank
one of them first by a wide gap and so answer without asking. The destination
classifier is trained with cross-entropy.

Auxiliary (training only): each candidate's vector also predicts the object's kind and
colours, which the generator knows. The hinge alone teaches "the toy duck" slowly, from
which of twenty crops it beat; naming the kind of every object in every picture gives the
crop CNN a direct signal, so the vectors the cosine compares carry what the nouns and
colour words need.

Candidate boxes: the ground truth, jittered like a detector's; and with `--detector`,
for half the pictures of every batch, the boxes that detector finds in them (at its
loosest setting, PROPOSAL_THRESHOLD / PROPOSAL_NMS). At run time the listener scores the
detector's boxes, not the truth: half boxes, one box over two objects, a second box on
one object. Trained on the truth alone it never saw those, and every extra box the
detector kept misled it (docs/grounder.md). A detector box stands for the object it
overlaps with IoU >= 0.5 (the best such box per object; further ones are duplicates,
neither right nor wrong); boxes on no object are wrong for every sentence; an object the
detector missed keeps its ground-truth box, so every sentence still has its target.

Teachers (`--teacher`, distill.py): trained listeners read every batch too, and the
student also learns to rank the candidates as their mean does.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import yaml
from torch import nn
from torch.nn import functional as F

from orchestrator.checkpoints import (
    load_resume_state,
    read_training_checkpoint,
    save_checkpoint,
    save_resume_state,
    training_device,
)
from orchestrator.errors import TrainingError
from orchestrator.imaging import height_map
from orchestrator.progress import ProgressBar
from orchestrator.scenario import PALETTE
from orchestrator.types import BOX_CODES
from plugins.grounder.listener.distill import (
    DESTINATION_WEIGHT,
    Teachers,
    TeacherTargets,
    destination_loss,
    ranking_loss,
)
from plugins.grounder.listener.features import CROP, SceneFeatures, scene_features
from plugins.grounder.listener.model import (
    CHECKPOINT_FORMAT,
    Listener,
    ListenerConfig,
    SceneBatch,
    collate,
)
from plugins.grounder.listener.sentence import DIM as SENTENCE_DIM
from plugins.grounder.listener.sentence import SentenceTable
from plugins.grounder.listener.text import SentenceVectors, Vocabulary, encode_grid, vector_grid
from training.generate import read_depth, scene_records
from training.scenes import KINDS

MARGIN = 0.1  # the paper's training margin; the ambiguity margins are measured against it
DESTINATION_SENTENCES = 8  # per picture and step, for the destination classifier
HARDEST_WEIGHT = 0.5  # of the hardest wrong pair's hinge, reached after HARDEST_RAMP epochs
HARDEST_RAMP = 3  # the hardest-pair term from the first step collapses every score to one
ATTRIBUTE_WEIGHT = 0.3  # of the kind and colour losses beside the hinges
LOOKALIKE_GAP = 0.02  # under the default ambiguity margin (0.05): look-alikes are asked about
PROPOSAL_THRESHOLD = 0.05  # the detector's loosest useful setting: all the weak boxes too
PROPOSAL_NMS = 0.55
PROPOSAL_FLIP = False  # one reading: the detector's default, and how the shipped listener
# was trained
PROPOSAL_SHARE = 0.5  # of the pictures of a batch that use detector boxes, with --detector
PROPOSAL_IOU = 0.5  # a detector box at this IoU with an object stands for it (eval's rule)
SENTENCE_CACHE = "sentence-vectors.pt"  # under --data: the pretrained encoder's vectors
KIND_NAMES = tuple(k.name for k in KINDS)
COLOR_NAMES = tuple(PALETTE)


@dataclass
class GrounderTrainOptions:
    data: str
    out: str = "models/grounder.pt"
    epochs: int = 30
    scenes_per_batch: int = 8
    sentences_per_scene: int = 24
    seed: int = 0
    resume: bool = False
    max_minutes: float | None = None
    max_scenes: int | None = None  # use only the first N training scenes (quick runs, tests)
    init: str | None = None  # start from this listener's weights (a new run, new vocabulary)
    detector: str | None = None  # also train on this ssd-objectness checkpoint's boxes
    lr: float = 2e-3
    # read each sentence with the pretrained encoder too (sentence.py); with --init, adds
    # it to a listener that had none
    sentence_encoder: bool = False
    # share of the words the LSTM loses in training (the config's 0.1 when None); with
    # the sentence encoder, a dropped word is one only the encoder can still read
    word_dropout: float | None = None
    crop: int | None = None  # crop side for the CNN (the config's 32 when None)
    # listeners whose mean scores the student also learns to give (distill.py)
    teachers: list[str] = field(default_factory=list)
    distill_weight: float = 1.0
    # weight of the hinge over wrong objects of the target's colour and another kind
    # (colour_mates); 0 trains as the shipped runs were trained
    colour_weight: float = 0.0
    weight_decay: float = 1e-4
    min_pixels: int = 30
    progress: bool = True


# --- data ---------------------------------------------------------------------------


@dataclass
class Sentence:
    text: str
    target: int  # index into the scene's objects
    destination: int  # index into BOX_CODES
    candidates: list[int]  # objects the sentence fits (the target first)
    answers: list[str]
    unique: bool


@dataclass
class Scene:
    name: str
    rgb: np.ndarray  # (H, W, 3) uint8
    heights: np.ndarray  # (H, W) float16
    boxes: np.ndarray  # (N, 4) [x, y, w, h] px
    kinds: np.ndarray  # (N,) index into KIND_NAMES
    colors: np.ndarray  # (N, len(COLOR_NAMES)) 0/1; all -1 where the object keeps its look
    sentences: list[Sentence] = field(default_factory=list)
    proposals: np.ndarray | None = None  # (M, 4) [x, y, w, h] px: a detector's boxes


# (rgb, depth in metres) -> the detector's boxes [x, y, w, h] px, best first
Proposer = Callable[[np.ndarray, np.ndarray], list[list[float]]]


def load_split(folder: str | Path, min_pixels: int = 30, limit: int | None = None,
               progress: bool = True, proposer: Proposer | None = None) -> list[Scene]:
    """Every generated scene of a split folder (NAME.json + .png + .depth.npz + .yaml);
    with a `proposer`, each scene also keeps the boxes it finds in the picture."""
    folder = Path(folder)
    records = scene_records(folder)[:limit]
    label = f"loading {folder.name}" + (" + detecting" if proposer else "")
    bar = ProgressBar(len(records), label, unit="scene", enabled=progress)
    scenes = []
    for count, path in enumerate(records, start=1):
        scenes.append(_load_scene(folder, path, min_pixels, proposer))
        bar.update(count)
    bar.finish()
    return scenes


def detector_proposer(checkpoint: str | Path) -> Proposer:
    """An ssd-objectness checkpoint's boxes at its loosest setting (PROPOSAL_*)."""
    from plugins.detector.ssd.detect import LoadedDetector

    try:
        detector = LoadedDetector.from_checkpoint(checkpoint)
    except (OSError, RuntimeError, KeyError, ValueError) as exc:
        raise TrainingError(f"--detector {checkpoint}: {exc}") from exc

    def propose(rgb: np.ndarray, depth: np.ndarray) -> list[list[float]]:
        found = detector.detect(rgb, PROPOSAL_THRESHOLD, PROPOSAL_NMS, depth=depth,
                                flip=PROPOSAL_FLIP)
        return [box for box, _ in found]

    return propose


def _load_scene(folder: Path, path: Path, min_pixels: int,
                proposer: Proposer | None = None) -> Scene:
    record = json.loads(path.read_text(encoding="utf-8"))
    image = folder / record.get("image", f"{path.stem}.png")
    bgr = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise TrainingError(f"{image}: missing or unreadable image for {path.name}")
    depth_file = folder / record.get("depth", f"{path.stem}.depth.npz")
    depth = read_depth(depth_file, path.name)
    scenario = folder / f"{path.stem}.yaml"
    try:
        answers = [list(i.get("answers") or []) for i in
                   yaml.safe_load(scenario.read_text(encoding="utf-8"))["instructions"]]
    except (OSError, KeyError, TypeError, yaml.YAMLError) as exc:
        raise TrainingError(f"{scenario}: missing or unreadable scenario for {path.name} "
                            f"({exc})") from exc
    height, width = bgr.shape[:2]
    least = min_pixels * width * height / (512 * 512)
    index: dict[str, int] = {}
    boxes, kinds, colors = [], [], []
    for obj in record["objects"]:
        if obj.get("bbox") is not None and obj.get("visible_px", 0) >= least:
            index[obj["id"]] = len(boxes)
            boxes.append(obj["bbox"])
            if obj.get("kind") not in KIND_NAMES:
                raise TrainingError(f"{path.name}: object '{obj['id']}' has kind "
                                    f"{obj.get('kind')!r}, not one of training.scenes.KINDS")
            kinds.append(KIND_NAMES.index(obj["kind"]))
            named = obj.get("colors")
            colors.append([float(c in named) for c in COLOR_NAMES] if named
                          else [-1.0] * len(COLOR_NAMES))
    scene = Scene(path.stem, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                  height_map(depth).astype(np.float16), np.asarray(boxes, np.float32),
                  np.asarray(kinds, np.int64), np.asarray(colors, np.float32).reshape(
                      len(boxes), len(COLOR_NAMES)))
    if proposer is not None:
        found = proposer(scene.rgb, depth)
        scene.proposals = np.asarray(found, np.float32).reshape(len(found), 4)
    instructions = record["instructions"]
    if len(answers) != len(instructions):
        raise TrainingError(f"{scenario}: {len(answers)} instructions, but {path.name} has "
                            f"{len(instructions)}")
    for spec, replies in zip(instructions, answers, strict=True):
        if spec["target"] not in index:
            continue
        others = [index[c] for c in spec.get("candidates", []) if c in index]
        target = index[spec["target"]]
        scene.sentences.append(Sentence(
            spec["text"], target, BOX_CODES.index(spec["destination"]),
            [target] + [c for c in others if c != target], replies, not spec.get("ambiguous")))
    return scene


def jitter_boxes(boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shift and scale boxes about as much as a detector's boxes differ from the truth."""
    x, y, w, h = boxes.T
    cx = x + w / 2 + rng.normal(0, 0.05, len(boxes)) * w
    cy = y + h / 2 + rng.normal(0, 0.05, len(boxes)) * h
    w = w * np.exp(rng.normal(0, 0.08, len(boxes)))
    h = h * np.exp(rng.normal(0, 0.08, len(boxes)))
    return np.column_stack([cx - w / 2, cy - h / 2, w, h]).astype(np.float32)


def _iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of (P, 4) and (N, 4) [x, y, w, h] boxes -> (P, N)."""
    ix = np.clip(np.minimum(a[:, None, 0] + a[:, None, 2], b[None, :, 0] + b[None, :, 2])
                 - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 1] + a[:, None, 3], b[None, :, 1] + b[None, :, 3])
                 - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)


@dataclass
class Candidates:
    """The boxes a picture's sentences are trained against, and what each one boxes."""

    boxes: np.ndarray  # (M, 4) [x, y, w, h] px
    primary: np.ndarray  # (N,) per object, the index of the box that stands for it
    owner: np.ndarray  # (M,) the object a box is on (IoU >= PROPOSAL_IOU), or -1


def ground_truth_candidates(scene: Scene, rng: np.random.Generator | None) -> Candidates:
    """One box per object, jittered like a detector's when given a generator."""
    n = len(scene.boxes)
    boxes = jitter_boxes(scene.boxes, rng) if rng is not None else scene.boxes
    return Candidates(boxes, np.arange(n), np.arange(n))


def detector_candidates(scene: Scene, proposals: np.ndarray) -> Candidates:
    """The detector's boxes, each object standing on its best-overlapping one (greedy, by
    IoU), then the ground-truth boxes of the objects no detector box covers."""
    n = len(scene.boxes)
    iou = (_iou_matrix(proposals, scene.boxes) if len(proposals) and n
           else np.zeros((len(proposals), n)))
    primary = np.full(n, -1, np.int64)
    taken = np.zeros(len(proposals), bool)
    for flat in np.argsort(-iou, axis=None):
        box, obj = divmod(int(flat), n)
        if iou[box, obj] < PROPOSAL_IOU:
            break
        if primary[obj] < 0 and not taken[box]:
            primary[obj], taken[box] = box, True
    owner = np.where(iou.max(1, initial=0.0) >= PROPOSAL_IOU, iou.argmax(1) if n else -1, -1)
    owner[primary[primary >= 0]] = np.flatnonzero(primary >= 0)
    missed = np.flatnonzero(primary < 0)
    primary[missed] = len(proposals) + np.arange(len(missed))
    boxes = np.concatenate([proposals.reshape(-1, 4), scene.boxes[missed]]).astype(np.float32)
    return Candidates(boxes, primary, np.concatenate([owner, missed]).astype(np.int64))


# --- loss ---------------------------------------------------------------------------


def _hinge(positive: torch.Tensor, negative: torch.Tensor, mask: torch.Tensor,
           hardest: float) -> torch.Tensor:
    """Mean hinge per row over every wrong pair, plus `hardest` x the worst one's."""
    losses = F.relu(MARGIN - positive[..., None] + negative) * mask
    count = mask.sum(-1).clamp(min=1)
    per_row = losses.sum(-1) / count + hardest * losses.amax(-1)
    rows = mask.any(-1)
    return (per_row * rows).sum() / rows.sum().clamp(min=1)


@dataclass
class Batch:
    scenes: SceneBatch
    ids: torch.Tensor  # (B, K, L)
    grams: torch.Tensor
    answer_ids: torch.Tensor  # (B, A, L): one answer for each sentence that has some
    answer_grams: torch.Tensor
    answer_of: torch.Tensor  # (B, A) long: the sentence (index into K) each answers
    answer_valid: torch.Tensor  # (B, A) bool
    valid: torch.Tensor  # (B, K) bool
    target: torch.Tensor  # (B, K) long
    destination: torch.Tensor  # (B, K) long
    fits: torch.Tensor  # (B, K, N) bool: the sentence fits this object (target included)
    neutral: torch.Tensor  # (B, K, N) bool: a second box on an object the sentence fits
    quadrant: torch.Tensor  # (B, K) long: the target's box
    kinds: torch.Tensor  # (B, N) long, -100 on padding
    colors: torch.Tensor  # (B, N, C) 0/1, -1 where unknown or padding
    vectors: torch.Tensor | None = None  # (B, K, D) pretrained sentence vectors, if read
    answer_vectors: torch.Tensor | None = None  # (B, A, D)
    # what the batch was made from, for teachers that read it again (distill.py)
    texts: list[list[str]] = field(default_factory=list)  # (B, K) sentences, '' padding
    replies: list[list[str]] = field(default_factory=list)  # (B, A) answers
    features: list[SceneFeatures] = field(default_factory=list)  # per picture
    sources: list[Scene] = field(default_factory=list)
    candidates: list[Candidates] = field(default_factory=list)


def make_batch(scenes: list[Scene], vocab: Vocabulary, per_scene: int,
               rng: np.random.Generator, jitter: bool,
               table: SentenceVectors | None = None, crop: int = CROP) -> Batch:
    """Sentences of `scenes` against their candidates: ground truth (jittered when
    `jitter`), or for PROPOSAL_SHARE of the scenes with proposals, the detector's boxes."""
    features, chosen, sets = [], [], []
    for scene in scenes:
        if scene.proposals is not None and rng.random() < PROPOSAL_SHARE:
            found = detector_candidates(scene, scene.proposals)
        else:
            found = ground_truth_candidates(scene, rng if jitter else None)
        sets.append(found)
        features.append(scene_features(scene.rgb, scene.heights.astype(np.float32),
                                       found.boxes, crop))
        picks = rng.choice(len(scene.sentences), min(per_scene, len(scene.sentences)),
                           replace=False)
        chosen.append([scene.sentences[i] for i in picks])
    batch = collate(features)
    b, n = batch.mask.shape
    k = max(len(c) for c in chosen)
    texts = [[s.text for s in c] for c in chosen]
    ids, grams = encode_grid(vocab, texts)
    # only sentences with answers get one (a quarter of them): no LSTM time on padding
    answered = [[j for j, s in enumerate(c) if s.answers] or [0] for c in chosen]
    replies = [[(c[j].answers[int(rng.integers(len(c[j].answers)))] if c[j].answers else "")
                for j in rows] for c, rows in zip(chosen, answered, strict=True)]
    answer_ids, answer_grams = encode_grid(vocab, replies)
    vectors, answer_vectors = vector_grid(table, texts), vector_grid(table, replies)
    width = answer_ids.shape[1]
    answer_of = torch.tensor([rows + [0] * (width - len(rows)) for rows in answered])
    answer_valid = torch.tensor([[bool(r) for r in row + [""] * (width - len(row))]
                                 for row in replies])
    valid = torch.zeros(b, k, dtype=torch.bool)
    target = torch.zeros(b, k, dtype=torch.long)
    destination = torch.zeros(b, k, dtype=torch.long)
    fits = torch.zeros(b, k, n, dtype=torch.bool)
    neutral = torch.zeros(b, k, n, dtype=torch.bool)
    quadrant = torch.zeros(b, k, dtype=torch.long)
    for i, (c, f, found) in enumerate(zip(chosen, features, sets, strict=True)):
        for j, s in enumerate(c):
            valid[i, j] = True
            target[i, j], destination[i, j] = int(found.primary[s.target]), s.destination
            fits[i, j, found.primary[s.candidates]] = True
            covers = np.isin(found.owner, s.candidates)
            covers[found.primary[s.candidates]] = False
            neutral[i, j, :len(covers)] = torch.from_numpy(covers)
            quadrant[i, j] = f.quadrant[target[i, j]]
    kinds = torch.full((b, n), -100, dtype=torch.long)
    colors = torch.full((b, n, len(COLOR_NAMES)), -1.0)
    for i, (scene, found) in enumerate(zip(scenes, sets, strict=True)):
        on = np.flatnonzero(found.owner >= 0)  # boxes on no object have neither
        kinds[i, on] = torch.from_numpy(scene.kinds[found.owner[on]])
        colors[i, on] = torch.from_numpy(scene.colors[found.owner[on]])
    return Batch(batch, ids, grams, answer_ids, answer_grams, answer_of, answer_valid, valid,
                 target, destination, fits, neutral, quadrant, kinds, colors, vectors,
                 answer_vectors, texts, replies, features, list(scenes), sets)


class AttributeHeads(nn.Module):
    """Training only: an object's kind and colours, read linearly from its vector."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.kind = nn.Linear(dim, len(KIND_NAMES))
        self.color = nn.Linear(dim, len(COLOR_NAMES))

    def loss(self, vectors: torch.Tensor, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        kind = F.cross_entropy(self.kind(vectors).flatten(0, 1), batch.kinds.flatten(),
                               ignore_index=-100)
        known = batch.colors >= 0
        color = F.binary_cross_entropy_with_logits(self.color(vectors), batch.colors.clamp(min=0),
                                                   reduction="none")
        return kind, (color * known).sum() / known.sum().clamp(min=1)


def lookalike_loss(scores: torch.Tensor, target: torch.Tensor, fits: torch.Tensor
                   ) -> torch.Tensor:
    """(d): a sentence written ambiguous fits its look-alikes as well as its target, so
    their scores (B, K, N) may fall at most LOOKALIKE_GAP below the target's: then the
    margin rule sees the ambiguity. Mean over the look-alike pairs; 0 when there are none."""
    lookalike = fits.clone()
    lookalike.scatter_(2, target[..., None], False)
    positive = scores.gather(2, target[..., None])
    gaps = F.relu(positive - scores - LOOKALIKE_GAP) * lookalike
    return gaps.sum() / lookalike.sum().clamp(min=1)


def colour_mates(batch: Batch, wrong_object: torch.Tensor) -> torch.Tensor:
    """(B, K, N): the wrong objects of each sentence that share a colour with its target
    and are another kind (a red box beside the red duck asked for). The object hinge
    averages them with every other wrong object, and the network learnt to let colour
    outweigh kind: on the public files such a pair scored within 0.01-0.04."""
    target_kind = batch.kinds.gather(1, batch.target)  # (B, K)
    other_kind = (batch.kinds[:, None, :] != target_kind[..., None]) & \
        (batch.kinds[:, None, :] >= 0)
    c = batch.colors.shape[2]
    target_colours = batch.colors.gather(1, batch.target[..., None].expand(-1, -1, c))
    shared = ((batch.colors[:, None, :, :] > 0) & (target_colours[:, :, None, :] > 0)).any(-1)
    return wrong_object & other_kind & shared


def batch_loss(model: Listener, batch: Batch, hardest: float = HARDEST_WEIGHT,
               attributes: AttributeHeads | None = None,
               teacher: TeacherTargets | None = None, distill_weight: float = 1.0,
               colour_weight: float = 0.0,
               ) -> tuple[torch.Tensor, dict[str, float]]:
    encoded = model.objects(batch.scenes)
    scores = model.scores(batch.scenes, batch.ids, batch.grams, encoded,
                          batch.vectors)  # (B, K, N)
    mask = batch.scenes.mask
    positive = scores.gather(2, batch.target[..., None])[..., 0]  # (B, K)
    valid = batch.valid
    # (a) wrong objects: real candidates the sentence does not fit
    wrong_object = mask[:, None, :] & ~batch.fits & ~batch.neutral & valid[..., None]
    loss_object = _hinge(positive, scores, wrong_object, hardest)
    # (b) wrong sentences: another sentence of the picture that does not fit this target
    k = scores.shape[1]
    at_target = scores.gather(2, batch.target[:, None, :].expand(-1, k, -1))  # [b, k', k]
    fits_target = batch.fits.gather(2, batch.target[:, None, :].expand(-1, k, -1))
    wrong_sentence = (valid[:, :, None] & valid[:, None, :] & ~fits_target).transpose(1, 2)
    loss_sentence = _hinge(positive, at_target.transpose(1, 2), wrong_sentence, hardest)
    # (c) a sentence and its clarifying answer together single the target out
    replies = model.scores(batch.scenes, batch.answer_ids, batch.answer_grams, encoded,
                           batch.answer_vectors)
    n = scores.shape[2]
    index = batch.answer_of[..., None].expand(-1, -1, n)
    summed = scores.gather(1, index) + replies  # (B, A, N)
    target = batch.target.gather(1, batch.answer_of)
    summed_positive = summed.gather(2, target[..., None])[..., 0]
    others = mask[:, None, :] & ~batch.neutral.gather(1, batch.answer_of[..., None].expand(
        -1, -1, n))
    others.scatter_(2, target[..., None], False)
    loss_clarified = _hinge(summed_positive, summed, others & batch.answer_valid[..., None],
                            hardest)
    # destination: cross-entropy over the four boxes, on the first DESTINATION_SENTENCES
    # sentences of each picture (an easier task than the target; it needs fewer examples)
    d = max(1, min(k, DESTINATION_SENTENCES))
    b, length = batch.ids.shape[0], batch.ids.shape[2]
    logits = model.destination_logits(
        batch.ids[:, :d].reshape(b * d, length), batch.grams[:, :d].reshape(b * d, length, -1),
        batch.quadrant[:, :d].reshape(-1),
        batch.vectors[:, :d].reshape(b * d, -1) if batch.vectors is not None else None)
    ce = F.cross_entropy(logits, batch.destination[:, :d].reshape(-1), reduction="none")
    picked = valid[:, :d].reshape(-1)
    loss_destination = (ce * picked).sum() / picked.sum().clamp(min=1)
    loss_lookalike = lookalike_loss(scores, batch.target, batch.fits & valid[..., None])
    total = (loss_object + loss_sentence + loss_clarified + loss_lookalike
             + 0.5 * loss_destination)
    parts = {"object": loss_object, "sentence": loss_sentence,
             "clarified": loss_clarified, "lookalike": loss_lookalike,
             "destination": loss_destination}
    if colour_weight:  # (e) a colour-mate of another kind, weighed on its own
        parts["colour_mates"] = _hinge(positive, scores, colour_mates(batch, wrong_object),
                                       hardest)
        total = total + colour_weight * parts["colour_mates"]
    if teacher is not None:  # the teachers' rankings (distill.py)
        real = mask[:, None, :]
        parts["taught"] = ranking_loss(scores, teacher.scores, valid[..., None] & real)
        taught_sum = teacher.scores.gather(1, index) + teacher.replies
        parts["taught_clarified"] = ranking_loss(summed, taught_sum,
                                                 batch.answer_valid[..., None] & real)
        parts["taught_destination"] = destination_loss(
            logits, teacher.destination[:, :d].reshape(-1, 4), picked)
        total = total + distill_weight * (parts["taught"] + parts["taught_clarified"]
                                          + DESTINATION_WEIGHT * parts["taught_destination"])
    if attributes is not None:
        parts["kind"], parts["color"] = attributes.loss(encoded[0], batch)
        total = total + ATTRIBUTE_WEIGHT * (parts["kind"] + parts["color"])
    return total, {k: float(v.detach()) for k, v in parts.items()}


# --- evaluation ---------------------------------------------------------------------


@torch.no_grad()
def score_split(model: Listener, vocab: Vocabulary, scenes: list[Scene],
                table: SentenceVectors | None = None) -> list[dict[str, Any]]:
    """Per sentence, on ground-truth boxes: its scores, its first answer's scores (or
    None), the target, whether it was written ambiguous, and the destination guess."""
    was_training = model.training
    model.eval()
    rows = []
    for scene in scenes:
        batch = collate([scene_features(scene.rgb, scene.heights.astype(np.float32),
                                        scene.boxes, model.config.crop)])
        encoded = model.objects(batch)
        texts = [s.text for s in scene.sentences]
        ids, grams = vocab.encode(texts)
        vectors = table(texts) if table is not None else None
        scores = model.scores(batch, ids[None], grams[None], encoded,
                              vectors[None] if vectors is not None else None)[0]
        best = scores.argmax(-1)
        logits = model.destination_logits(ids, grams, scene_quadrants(scene)[best], vectors)
        answered = [j for j, s in enumerate(scene.sentences) if s.answers]
        replies = {}
        if answered:
            a_texts = [scene.sentences[j].answers[0] for j in answered]
            a_ids, a_grams = vocab.encode(a_texts)
            a_vectors = table(a_texts)[None] if table is not None else None
            reply_scores = model.scores(batch, a_ids[None], a_grams[None], encoded,
                                        a_vectors)[0]
            replies = dict(zip(answered, reply_scores, strict=True))
        for j, s in enumerate(scene.sentences):
            rows.append({"scores": scores[j], "reply": replies.get(j), "target": s.target,
                         "unique": s.unique, "destination_hit":
                         int(logits[j].argmax()) == s.destination})
    model.train(was_training)
    return rows


def summarize_margin(rows: list[dict[str, Any]], margin: float) -> dict[str, float]:
    """The margin rule's figures: top-1, the share judged ambiguous, how often it asks
    about sentences written unique / ambiguous, and top-1 after one answer."""
    def share(flags: list[bool]) -> float:
        return sum(flags) / len(flags) if flags else float("nan")

    hits, judged, clarified = [], [], []
    for r in rows:
        row = r["scores"]
        hit = int(row.argmax()) == r["target"]
        ask = int((row >= row.max() - margin).sum()) > 1
        hits.append(hit)
        judged.append(ask)
        if ask and r["reply"] is not None:
            hit = int((row + r["reply"]).argmax()) == r["target"]
        clarified.append(hit)
    unique = [r["unique"] for r in rows]
    return {
        "top1": share(hits),
        "top1_unique": share([h for h, u in zip(hits, unique, strict=True) if u]),
        "destination": share([r["destination_hit"] for r in rows]),
        "ambiguous": share(judged),
        "asks_unique": share([a for a, u in zip(judged, unique, strict=True) if u]),
        "asks_ambiguous": share([a for a, u in zip(judged, unique, strict=True) if not u]),
        "top1_judged_unambiguous": share([h for h, a in zip(hits, judged, strict=True)
                                          if not a]),
        "clarified": share(clarified),
    }


def evaluate(model: Listener, vocab: Vocabulary, scenes: list[Scene],
             margin: float = MARGIN, table: SentenceVectors | None = None) -> dict[str, float]:
    """The per-epoch validation figures (ground-truth boxes, the given margin)."""
    figures = summarize_margin(score_split(model, vocab, scenes, table), margin)
    keep = ("top1", "top1_unique", "destination", "ambiguous", "clarified")
    return {k: figures[k] for k in keep}


def transfer_weights(model: Listener, start: dict[str, Any], vocab: Vocabulary) -> None:
    """Load another listener's weights; word embeddings move to the new vocabulary
    (words it did not know keep their fresh vectors, and their trigrams are known)."""
    old = start["model"]
    old_index = {w: i for i, w in enumerate(start["vocab"])}
    shared = [(i, old_index[w]) for i, w in enumerate(vocab.words) if w in old_index]
    new_ids = torch.tensor([i for i, _ in shared])
    old_ids = torch.tensor([j for _, j in shared])
    own = model.state_dict()
    for name, value in old.items():
        if name.endswith("words.weight"):
            own[name][new_ids] = value[old_ids]
        elif name in own and own[name].shape == value.shape:
            own[name] = value
        else:
            raise TrainingError(f"{name}: the --init listener's layout differs from this "
                                f"version's ({tuple(value.shape)} vs "
                                f"{tuple(own[name].shape) if name in own else 'absent'})")
    model.load_state_dict(own)


def scene_quadrants(scene: Scene) -> torch.Tensor:
    height, width = scene.rgb.shape[:2]
    cx = (scene.boxes[:, 0] + scene.boxes[:, 2] / 2) >= width / 2
    cy = (scene.boxes[:, 1] + scene.boxes[:, 3] / 2) >= height / 2
    return torch.from_numpy(2 * cy.astype(np.int64) + cx.astype(np.int64))


# --- the loop -----------------------------------------------------------------------


def _validate(options: GrounderTrainOptions) -> None:
    if not 0.0 < options.lr <= 1.0:
        raise TrainingError(f"--lr must be in (0, 1], not {options.lr}")
    if options.epochs < 1 or options.scenes_per_batch < 1 or options.sentences_per_scene < 1:
        raise TrainingError("--epochs, --scenes-per-batch and --sentences-per-scene must be "
                            "at least 1")
    if options.word_dropout is not None and not 0.0 <= options.word_dropout < 1.0:
        raise TrainingError(f"--word-dropout must be in [0, 1), not {options.word_dropout}")
    if options.distill_weight < 0 or not math.isfinite(options.distill_weight):
        raise TrainingError(f"--distill-weight must be 0 or more, not {options.distill_weight}")
    if options.colour_weight < 0 or not math.isfinite(options.colour_weight):
        raise TrainingError(f"--colour-weight must be 0 or more, not {options.colour_weight}")
    if options.crop is not None and not 8 <= options.crop <= 128:
        raise TrainingError(f"--crop must be 8 to 128 pixels, not {options.crop}")
    if not (Path(options.data) / "train").is_dir():
        raise TrainingError(f"{options.data}/train: no such folder; make training data with "
                            f"`saypick data generate --out {options.data} --split train`")


def train(options: GrounderTrainOptions, log: Any = None) -> dict[str, Any]:
    """Train (or resume) and return the last checkpoint's contents."""
    _validate(options)
    out = Path(options.out)
    device = training_device()
    state: dict[str, Any] | None = None
    if options.resume and out.is_file():
        state = read_training_checkpoint(out, "listener", CHECKPOINT_FORMAT, "--resume")
        # a resumed run goes on with the boxes it began with, whatever the command says
        options.detector = state["options"].get("detector") or options.detector
        options.teachers = list(state["options"].get("teachers") or options.teachers)
        options.distill_weight = state["options"].get("distill_weight",
                                                      options.distill_weight)
        options.colour_weight = state["options"].get("colour_weight", options.colour_weight)
    proposer = detector_proposer(options.detector) if options.detector else None
    teachers = Teachers(options.teachers) if options.teachers else None
    scenes = load_split(Path(options.data) / "train", options.min_pixels, options.max_scenes,
                        options.progress, proposer)
    val_dir = Path(options.data) / "val"
    val = load_split(val_dir, options.min_pixels, 60, options.progress) \
        if val_dir.is_dir() else []
    start: dict[str, Any] | None = None
    if state is not None:
        vocab = Vocabulary(state["vocab"])
        config = ListenerConfig(**state["config"])
    else:
        texts = [t for sc in scenes for s in sc.sentences for t in [s.text, *s.answers]]
        vocab = Vocabulary.build(texts)
        if options.init:
            start = read_training_checkpoint(options.init, "listener", CHECKPOINT_FORMAT,
                                             "--init")
            config = ListenerConfig(**{**start["config"], "vocab_size": len(vocab)})
            if options.sentence_encoder:
                config.sentence_dim = SENTENCE_DIM
        else:
            config = ListenerConfig(vocab_size=len(vocab), sentence_dim=SENTENCE_DIM
                                    if options.sentence_encoder else 0)
        if options.word_dropout is not None:
            config.word_dropout = options.word_dropout
        if options.crop is not None:
            config.crop = options.crop
    table: SentenceTable | None = None
    if config.sentence_dim:
        every = [t for part in (scenes, val) for sc in part for s in sc.sentences
                 for t in [s.text, *s.answers]]
        table = SentenceTable(every, Path(options.data) / SENTENCE_CACHE, options.progress)
    torch.manual_seed(options.seed)
    model = Listener(config).to(device)
    heads = AttributeHeads(config.joint_dim).to(device)
    if start is not None:
        transfer_weights(model, start, vocab)
    optimizer = torch.optim.AdamW([*model.parameters(), *heads.parameters()], lr=options.lr,
                                  weight_decay=options.weight_decay)
    history: list[dict[str, Any]] = []
    start_epoch = 0
    if state is not None:
        model.load_state_dict(state["model"])
        if state.get("attributes"):
            heads.load_state_dict(state["attributes"])
        saved = state.get("optimizer") or load_resume_state(out, int(state["epoch"]))
        if saved:
            optimizer.load_state_dict(saved)
        history, start_epoch = list(state.get("history", [])), int(state["epoch"])
    origin: list[dict[str, Any]] | None = start.get("history", []) if start else None
    if state is not None and state["options"].get("init"):
        # a resumed run keeps where it started from, whatever the resuming command says
        options.init, origin = state["options"]["init"], state.get("init_history", [])
    steps_per_epoch = math.ceil(len(scenes) / options.scenes_per_batch)
    total_steps = steps_per_epoch * options.epochs
    started = time.perf_counter()
    for epoch in range(start_epoch, options.epochs):
        if options.max_minutes is not None and history:
            per_epoch = history[-1]["seconds"]
            if time.perf_counter() - started + per_epoch > 60 * options.max_minutes:
                break
        t0 = time.perf_counter()
        rng = np.random.default_rng([options.seed, epoch])
        torch.manual_seed(options.seed * 1000 + epoch)
        order = rng.permutation(len(scenes))
        model.train()
        bar = ProgressBar(steps_per_epoch, f"epoch {epoch + 1}/{options.epochs}",
                          enabled=options.progress)
        sums: dict[str, float] = {}
        for step in range(steps_per_epoch):
            global_step = epoch * steps_per_epoch + step
            lr = options.lr * min(1.0, (global_step + 1) / 100) * \
                0.5 * (1 + math.cos(math.pi * global_step / total_steps))
            for group in optimizer.param_groups:
                group["lr"] = lr
            picked = [scenes[i] for i in order[step * options.scenes_per_batch:
                                                (step + 1) * options.scenes_per_batch]]
            batch = make_batch(picked, vocab, options.sentences_per_scene, rng, jitter=True,
                               table=table, crop=config.crop)
            # from trained weights there is no collapse to fear: the hardest pair at once
            ramp = 1.0 if options.init else \
                min(1.0, global_step / (HARDEST_RAMP * steps_per_epoch))
            taught = teachers.read(batch) if teachers is not None else None
            loss, parts = batch_loss(model, batch, HARDEST_WEIGHT * ramp, heads, taught,
                                     options.distill_weight, options.colour_weight)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            for key, value in {"loss": float(loss.detach()), **parts}.items():
                sums[key] = sums.get(key, 0.0) + value
            bar.update(step + 1, loss=sums["loss"] / (step + 1))
        bar.finish()
        figures = evaluate(model, vocab, val, table=table) if val else {}
        entry = {"epoch": epoch + 1, **{k: v / steps_per_epoch for k, v in sums.items()},
                 **{f"val_{k}": v for k, v in figures.items()},
                 "seconds": time.perf_counter() - t0}
        history.append(entry)
        shown = "  ".join(f"{k} {v:.3f}" for k, v in entry.items()
                          if k not in ("epoch", "seconds"))
        print(f"epoch {epoch + 1}/{options.epochs}  {shown}  {entry['seconds']:.0f} s",
              file=log, flush=True)
        last = epoch + 1 == options.epochs
        state = {"kind": "listener", "format": CHECKPOINT_FORMAT, "config": config.to_dict(),
                 "vocab": vocab.words, "model": model.state_dict(), "epoch": epoch + 1,
                 "epochs": options.epochs, "history": history, "options": asdict(options),
                 "attributes": heads.state_dict(), "optimizer": None}
        if origin is not None:  # the history of the weights it started from
            state["init_history"] = origin
        save_checkpoint(out, state)
        # the optimizer's moments would triple the file: they go beside it
        save_resume_state(out, epoch + 1, None if last else optimizer.state_dict())
    if state is None:
        raise TrainingError(f"{out}: nothing trained (already at {start_epoch} epochs)")
    return state

