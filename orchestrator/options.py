"""Checks every plugin's options share, so all of them refuse a typo the same way."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def reject_unknown(owner: str, options: Mapping[str, Any] | None, allowed: Iterable[str]) -> None:
    """Raise ValueError naming the first key not in `allowed`, and the allowed ones."""
    known = sorted(allowed)
    for key in options or {}:
        if key not in known:
            raise ValueError(f"{owner}: unknown option '{key}' (allowed: {', '.join(known)})")
