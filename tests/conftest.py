"""Shared test paths: the read-only ../shared folder beside the repository."""

from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
SHARED = next((p / "shared" for p in _REPO.parents if (p / "shared" / "datasets").is_dir()),
              _REPO.parent / "shared")
CALITERRA = SHARED / "datasets" / "caliterra" / "images"
