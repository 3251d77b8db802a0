from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "scenarios"


@pytest.fixture
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def generated_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six generated training scenes (256 px), with `val/` pointing at the same ones:
    what the training commands read, made once for every test that trains."""
    from training.generate import generate

    root = tmp_path_factory.mktemp("scenes")
    generate(root, "train", 6, seed=1, image_size=256, progress=False)
    (root / "val").symlink_to(root / "train", target_is_directory=True)
    return root
