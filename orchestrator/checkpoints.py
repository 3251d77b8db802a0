"""What every trained plugin does with its checkpoints and its training device."""

from __future__ import annotations

import os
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


def read_checkpoint(path: str | Path, kind: str, version: int) -> dict[str, Any]:
    """A checkpoint's contents, after checking it is `kind` in format `version`."""
    data = torch.load(Path(path), map_location="cpu", weights_only=False)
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
    except (OSError, ValueError, RuntimeError) as exc:  # torch.load: RuntimeError on junk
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
    saved = torch.load(path, map_location="cpu", weights_only=False)
    return saved["optimizer"] if saved.get("epoch") == epoch else None
