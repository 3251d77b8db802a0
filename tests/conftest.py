from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PUBLIC = ROOT.parent / "shared" / "benchmark" / "public"
EXAMPLES = ROOT / "examples" / "scenarios"


@pytest.fixture
def root() -> Path:
    return ROOT
