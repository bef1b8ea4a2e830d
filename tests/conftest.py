"""Shared test fixtures: the read-only real data in ../shared/data (skip when absent)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from models.runtime import LLFEModel

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present: {SHARED_DATA} (see README, 'Data')")
    return SHARED_DATA


def load_shipped(**options: object) -> LLFEModel:
    """The default shipped model with ``options`` for ``models.runtime.load_model`` (skip
    when its weights are absent)."""
    from models.registry import DEFAULT_MODEL, MODELS
    from models.runtime import load_model

    if not MODELS[DEFAULT_MODEL].path.exists():
        pytest.skip("default model weights not shipped yet")
    return load_model(DEFAULT_MODEL, **options)  # type: ignore[arg-type]
