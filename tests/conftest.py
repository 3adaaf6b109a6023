"""Shared fixtures: one tiny built-in dataset per test session (generated for real)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path in ../shared, or skip the test (a user's clone has no ../shared)."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs ../shared/{'/'.join(parts)} (not present in this checkout)")
    return p


@pytest.fixture
def shared_data():
    """``shared_data(*parts)``: a path under ../shared/data, or skip the test."""
    return lambda *parts: shared_path("data", *parts)


@pytest.fixture
def shared_robots():
    """``shared_robots(*parts)``: a path under ../shared/robots, or skip the test."""
    return lambda *parts: shared_path("robots", *parts)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    from assets.generator.build import generate_profile
    from assets.generator.profiles import get_profile

    out = tmp_path_factory.mktemp("recordings")
    generate_profile(get_profile("tiny"), out, workers=1)
    return out / "tiny"


@pytest.fixture(scope="session")
def tiny_labels(tiny_dataset) -> dict:
    """Ground-truth labels of the tiny dataset, by episode id."""
    import json

    out = {}
    for f in tiny_dataset.glob("*/labels.jsonl"):
        for line in f.read_text().splitlines():
            d = json.loads(line)
            out[d["episode_id"]] = d
    return out
