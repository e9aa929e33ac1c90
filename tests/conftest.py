"""Shared test helpers."""

from __future__ import annotations

from pathlib import Path

import pytest

# Real KITTI files live beside the project, never inside it: ../shared/data.
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data_path(*parts: str) -> Path:
    """SHARED_DATA/parts..., or skip the calling test with a clear message when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not found at {path} (expected ../shared/data beside the project)")
    return path


@pytest.fixture
def shared_data() -> Path:
    """The shared real-data folder (see its README.md); skips the test when absent."""
    return shared_data_path()
