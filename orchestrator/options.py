"""Checks every plugin's options share, so all of them refuse a typo the same way."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def reject_unknown(owner: str, options: Mapping[str, Any] | None, allowed: Iterable[str]) -> None:
    """Raise ValueError naming the first key not in `allowed`, and the allowed ones."""
    known = sorted(allowed)
    for key in options or {}:
        if key not in known:
            raise ValueError(f"{owner}: unknown option '{key}' (allowed: {', '.join(known)})")


def number_option(owner: str, options: Mapping[str, Any], defaults: Mapping[str, Any],
                  key: str, low: float, high: float) -> float:
    """options[key] (or its default) as a float in [low, high], else a ValueError saying so."""
    value = options.get(key, defaults[key])
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= value <= high:
        raise ValueError(f"{owner}: '{key}' must be a number in [{low:g}, {high:g}], "
                         f"not {value!r}")
    return float(value)


def flag_option(owner: str, options: Mapping[str, Any], defaults: Mapping[str, Any],
                key: str) -> bool:
    """options[key] (or its default) as true or false, else a ValueError saying so."""
    value = options.get(key, defaults[key])
    if not isinstance(value, bool):
        raise ValueError(f"{owner}: '{key}' must be true or false, not {value!r}")
    return value


def file_option(owner: str, options: Mapping[str, Any], defaults: Mapping[str, Any],
                key: str) -> Path:
    """A file path option: relative paths are looked up in the working directory first,
    then in the project root (where the shipped models live)."""
    given = options.get(key, defaults[key])
    if not isinstance(given, str | Path) or not str(given):
        raise ValueError(f"{owner}: '{key}' must be a file path, not {given!r}")
    candidate = Path(given).expanduser()
    if candidate.is_absolute() or candidate.exists():
        return candidate
    return PROJECT_ROOT / candidate
