"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = (ROOT / ".." / "shared" / "data" / "real").resolve()


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """``../shared/data/real`` (read-only real media); tests using it skip if it is absent."""
    if not REAL.is_dir():
        pytest.skip("../shared/data/real is not available")
    return REAL
