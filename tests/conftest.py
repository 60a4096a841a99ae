"""Shared fixtures: an isolated cache and population directory, and one small crowd with meshes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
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
    from crowdface.crowd import Crowd, CrowdSpec
    from crowdface.pipeline import generate_crowd

    out = tmp_path_factory.mktemp("crowd") / "plaza"
    spec = CrowdSpec(name="plaza", size=12, female_percent=50, seed=7,
                     mix={"3dfn-eur": 40, "ansur2-black": 35, "niosh2003-hispanic": 25})
    generate_crowd(spec, out, formats=["obj", "glb"])
    return out, Crowd.load(out)


def write_obj(path, obj, positions, faces=None):
    """An OBJ with the groups of `obj` (an exchange.obj.ObjMesh), its UVs and these positions,
    written at full float precision so it reads back bit for bit."""
    faces = obj.faces if faces is None else faces
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(positions, dtype=float).tolist()]
    lines += [f"vt {u!r} {v!r}" for u, v in obj.uvs.tolist()]
    current = None
    for f, t, g in zip(faces, obj.face_uvs, obj.face_groups):
        if g != current:
            lines.append(f"g {obj.group_names[g]}")
            current = g
        lines.append("f " + " ".join(f"{a + 1}/{b + 1}" for a, b in zip(f, t)))
    path.write_text("\n".join(lines) + "\n")
