"""What every trained plugin does with its checkpoints and its training device."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from orchestrator.errors import TrainingError


def training_device() -> torch.device:
    """CUDA when present; else the CPU with every core this process may use, unless
    OMP_NUM_THREADS sets an explicit thread budget."""
    if torch.cuda.is_available():
        return torch.device("cuda")
    if not os.environ.get("OMP_NUM_THREADS"):
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
            else os.cpu_count()
        torch.set_num_threads(max(1, cores or 1))
    return torch.device("cpu")


def fold_batch_norms(model: torch.nn.Module) -> torch.nn.Module:
    """For inference only: every Conv2d followed by a BatchNorm2d in a Sequential becomes
    one Conv2d that computes both (the norm's running statistics folded into the
    weights), the norm an Identity. The same outputs to float rounding, one pass over
    the feature map fewer per layer. The model must be in eval mode and stay there."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    if model.training:
        raise ValueError("fold_batch_norms: the model is in training mode")
    for module in model.modules():
        if isinstance(module, torch.nn.Sequential):
            for i in range(len(module) - 1):
                conv, norm = module[i], module[i + 1]
                if isinstance(conv, torch.nn.Conv2d) and isinstance(norm, torch.nn.BatchNorm2d):
                    module[i] = fuse_conv_bn_eval(conv, norm)
                    module[i + 1] = torch.nn.Identity()
    return model


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write atomically: a run killed mid-save keeps the previous checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    torch.save(state, partial)
    partial.replace(path)


def load_file(path: str | Path) -> Any:
    """What torch saved in `path`. A file torch cannot read back (text, an image, a save
    cut short) is a ValueError that names it; a missing one stays an OSError."""
    try:
        return torch.load(Path(path), map_location="cpu", weights_only=False)
    except (pickle.UnpicklingError, EOFError, RuntimeError) as exc:
        raise ValueError(f"{path}: not a file torch saved ({exc})") from exc


def read_checkpoint(path: str | Path, kind: str, version: int) -> dict[str, Any]:
    """A checkpoint's contents, after checking it is `kind` in format `version`."""
    data = load_file(path)
    if not isinstance(data, dict) or data.get("kind") != kind:
        raise ValueError(f"{path}: not a checkpoint of the {kind} model")
    if data.get("format") != version:
        raise ValueError(f"{path}: checkpoint format {data.get('format')!r}, this version "
                         f"reads format {version}")
    return data


def read_training_checkpoint(path: str | Path, kind: str, version: int,
                             flag: str) -> dict[str, Any]:
    """`read_checkpoint` for a trainer's `--resume` / `--init`: a missing, unreadable or
    foreign file is a TrainingError that names the option and the file."""
    try:
        return read_checkpoint(path, kind, version)
    except (OSError, ValueError) as exc:
        raise TrainingError(f"{flag} {path}: {exc}") from exc


def resume_path(out: Path) -> Path:
    """Where a run keeps its optimizer state until its last planned epoch: beside the
    checkpoint (git-ignored), so the checkpoint itself stays small enough to ship."""
    return out.with_name(out.stem + ".resume" + out.suffix)


def save_resume_state(out: Path, epoch: int, optimizer_state: dict[str, Any] | None) -> None:
    """Keep the optimizer state of `epoch` beside `out`; None (the last epoch) removes it."""
    if optimizer_state is None:
        resume_path(out).unlink(missing_ok=True)
    else:
        save_checkpoint(resume_path(out), {"optimizer": optimizer_state, "epoch": epoch})


def load_resume_state(out: Path, epoch: int) -> dict[str, Any] | None:
    """The optimizer state saved with the checkpoint's epoch; None (a fresh optimizer)
    for a finished or copied checkpoint, or one whose state belongs to another epoch."""
    path = resume_path(out)
    if not path.is_file():
        return None
    try:
        saved = load_file(path)
    except ValueError as exc:  # the training command's error, not a traceback
        raise TrainingError(f"{exc}; delete it to resume {out} with a fresh optimizer"
                            ) from exc
    if not isinstance(saved, dict) or "optimizer" not in saved:
        raise TrainingError(f"{path}: not an optimizer state; delete it to resume {out} "
                            "with a fresh optimizer")
    return saved["optimizer"] if saved.get("epoch") == epoch else None


# The parts of a checkpoint that hold weights; the rest (history, options) is the first's.
WEIGHT_PARTS = ("model", "attributes")


def average_checkpoints(paths: list[str | Path], weights: list[float] | None = None
                        ) -> dict[str, Any]:
    """One checkpoint whose every weight is the weighted mean of the given ones' (a
    "model soup"). It only makes sense for networks trained from one another (`--init`),
    which stay in one basin of the loss; networks trained apart average to noise.

    A listener's word embeddings are matched by word, not by row: the vocabulary is the
    union of the members', and each word's vector the mean over the members that learnt
    it. Weights default to equal and are normalised to sum to 1."""
    if len(paths) < 2:
        raise TrainingError("averaging needs two checkpoints or more")
    weights = [1.0] * len(paths) if weights is None else [float(w) for w in weights]
    if len(weights) != len(paths):
        raise TrainingError(f"{len(weights)} weights for {len(paths)} checkpoints: give one "
                            "weight per checkpoint")
    if any(not w > 0 for w in weights):
        raise TrainingError(f"weights {weights}: every weight must be above 0")
    total = sum(weights)
    weights = [w / total for w in weights]
    members = [_averaging_member(path) for path in paths]
    first = members[0]
    for path, data in zip(paths[1:], members[1:], strict=True):
        _check_same_network(paths[0], first, path, data)
    vocab = _union_vocabulary(members)
    out = {key: value for key, value in first.items() if key != "optimizer"}
    for part in WEIGHT_PARTS:
        if part in first:
            out[part] = _average_part(part, members, weights, vocab)
    if vocab is not None:
        out["vocab"] = vocab
        out["config"] = {**first["config"], "vocab_size": len(vocab)}
    out["averaged_from"] = [{"checkpoint": str(path), "weight": weight,
                             "epoch": data.get("epoch")}
                            for path, weight, data in zip(paths, weights, members, strict=True)]
    return out


def _averaging_member(path: str | Path) -> dict[str, Any]:
    try:
        data = load_file(path)
    except OSError as exc:
        raise TrainingError(f"{path}: not a readable checkpoint ({exc})") from exc
    except ValueError as exc:  # it names the file
        raise TrainingError(str(exc)) from exc
    if not isinstance(data, dict) or not isinstance(data.get("model"), dict):
        raise TrainingError(f"{path}: not a checkpoint of a trained model")
    return data


def _check_same_network(first_path: str | Path, first: dict[str, Any], path: str | Path,
                        data: dict[str, Any]) -> None:
    """The same kind, format and configuration (but for the vocabulary's size), so that
    every weight has a counterpart of the same shape."""
    for key in ("kind", "format"):
        if data.get(key) != first.get(key):
            raise TrainingError(f"{path}: {key} {data.get(key)!r}, but {first_path} has "
                                f"{first.get(key)!r}: only checkpoints of one model average")
    mine, theirs = dict(first.get("config") or {}), dict(data.get("config") or {})
    mine.pop("vocab_size", None)
    theirs.pop("vocab_size", None)
    differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if differ:
        raise TrainingError(f"{path}: its network differs from {first_path}'s in "
                            f"{', '.join(differ)}: only one network's weights average")
    for part in WEIGHT_PARTS:
        if (part in first) != (part in data):
            raise TrainingError(f"{path}: has {'no ' if part in first else ''}{part} weights, "
                                f"unlike {first_path}")
        if part in first and set(first[part]) != set(data[part]):
            raise TrainingError(f"{path}: its {part} weights are named differently from "
                                f"{first_path}'s")


def _union_vocabulary(members: list[dict[str, Any]]) -> list[str] | None:
    if "vocab" not in members[0]:
        return None
    vocab, seen = [], set()
    for data in members:
        for word in data["vocab"]:
            if word not in seen:
                seen.add(word)
                vocab.append(word)
    return vocab


def _is_word_table(name: str) -> bool:
    return name.endswith("words.weight")


def _average_part(part: str, members: list[dict[str, Any]], weights: list[float],
                  vocab: list[str] | None) -> dict[str, torch.Tensor]:
    first = members[0][part]
    out: dict[str, torch.Tensor] = {}
    for name, value in first.items():
        tensors = [data[part][name] for data in members]
        if vocab is not None and _is_word_table(name):
            out[name] = _average_word_table(tensors, [data["vocab"] for data in members],
                                            weights, vocab)
            continue
        if any(t.shape != value.shape for t in tensors):
            raise TrainingError(f"{part}.{name}: shapes {[tuple(t.shape) for t in tensors]} "
                                "differ: only one network's weights average")
        if value.is_floating_point():
            out[name] = sum(w * t.float() for w, t in zip(weights, tensors, strict=True)
                            ).to(value.dtype)
        else:  # counters such as a batch norm's batches seen
            out[name] = value.clone()
    return out


def _average_word_table(tables: list[torch.Tensor], vocabs: list[list[str]],
                        weights: list[float], vocab: list[str]) -> torch.Tensor:
    """Each word's row: the weighted mean of the rows of the members that learnt it."""
    total = torch.zeros(len(vocab), tables[0].shape[1])
    mass = torch.zeros(len(vocab), 1)
    position = {word: i for i, word in enumerate(vocab)}
    for table, words, weight in zip(tables, vocabs, weights, strict=True):
        rows = torch.tensor([position[w] for w in words])
        total[rows] += weight * table.float()
        mass[rows] += weight
    return (total / mass).to(tables[0].dtype)
