"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """../shared/data beside the checkout (CI lays a copy of shared/ beside its clone)."""
    for candidate in (REPO.parent / "shared" / "data", REPO / "shared" / "data"):
        if candidate.is_dir():
            return candidate
    pytest.skip("shared/data is not beside this checkout")
    raise AssertionError("unreachable")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return shared_data_dir()
