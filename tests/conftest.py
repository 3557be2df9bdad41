"""Shared pytest configuration: where test artifacts (screenshots, figures) go."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def artifact_dir() -> Path:
    """Directory for files a human may want to look at after the run (kept, not in git)."""
    path = Path(os.environ.get("APETUNE_TEST_ARTIFACTS", "test-artifacts"))
    path.mkdir(parents=True, exist_ok=True)
    return path
