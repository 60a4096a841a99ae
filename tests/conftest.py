"""Shared fixtures: an isolated cache and population directory, and one small crowd with meshes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session", autouse=True)
def isolated_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("env")
    os.environ["CROWDFACE_CACHE"] = str(root / "cache")
    os.environ["XDG_DATA_HOME"] = str(root / "data")
    os.environ.pop("CROWDFACE_POPULATIONS", None)
    yield root


@pytest.fixture(scope="session")
def small_crowd(tmp_path_factory):
    """12 members from three populations, meshes in both formats (the default sampler and solver)."""
    from crowdface.crowd import CrowdSpec, read_crowd
    from crowdface.pipeline import generate_crowd

    out = tmp_path_factory.mktemp("crowd") / "plaza"
    spec = CrowdSpec(name="plaza", size=12, female_percent=50, seed=7,
                     mix={"3dfn-eur": 40, "ansur2-black": 35, "niosh2003-hispanic": 25})
    generate_crowd(spec, out, formats=["obj", "glb"])
    return out, read_crowd(out)
