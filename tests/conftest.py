"""Shared fixtures: an isolated cache and population directory, and one small crowd with meshes;
the external tools that judge the exports (node's three.js and Khronos validator, Blender)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
WEB = Path(__file__).resolve().parents[1] / "studio" / "web"
VALIDATOR_SCRIPT = WEB / "scripts" / "validate-gltf.mjs"


def node_tool(name: str) -> str:
    """node, where studio/web/node_modules has `name`; a skip here, a failure in CI."""
    node = shutil.which("node")
    if node is None or not (WEB / "node_modules" / name).is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{name} check unavailable in CI: node or studio/web/node_modules/{name} is missing")
        pytest.skip(f"node or {name} missing (run `npm ci` in studio/web)")
    return node


def node_json(script: str, *args) -> dict:
    """The one JSON line a studio/web/scripts node script prints (three.js's loader in node)."""
    proc = subprocess.run([node_tool("three"), str(WEB / "scripts" / script), *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=WEB)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


def validator_reports(*files) -> list[dict]:
    """The Khronos glTF validator's report on each file."""
    proc = subprocess.run([node_tool("gltf-validator"), str(VALIDATOR_SCRIPT), *map(str, files)], capture_output=True,
                          text=True, timeout=300, cwd=WEB)
    return [json.loads(line) for line in proc.stdout.splitlines()]


def blender_python() -> str:
    """The Python with Blender's bpy (CROWDFACE_BLENDER_PYTHON); a skip here, a failure in CI."""
    python = os.environ.get("CROWDFACE_BLENDER_PYTHON", "")
    if not Path(python).is_file():
        if os.environ.get("CI"):
            pytest.fail("Blender check unavailable in CI: CROWDFACE_BLENDER_PYTHON names no Python with bpy")
        pytest.skip("no Blender Python (run the tests through `make test`)")
    return python


def blender_json(script: str, *args) -> dict:
    """The last JSON line a tests/ script run by Blender's Python prints."""
    proc = subprocess.run([blender_python(), str(Path(__file__).with_name(script)), *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def pytest_configure(config):
    """The suite's own cache and data folders, set before any test module is collected: a module
    that builds the engine at import (test_ages) otherwise built it from the user's cache, and a
    Dask worker, which starts later, from the suite's (their files then differed)."""
    root = Path(tempfile.mkdtemp(prefix="crowdface-tests-"))
    config._crowdface_env = root
    os.environ["CROWDFACE_CACHE"] = str(root / "cache")
    os.environ["XDG_DATA_HOME"] = str(root / "data")
    os.environ.pop("CROWDFACE_POPULATIONS", None)


def pytest_unconfigure(config):
    root = getattr(config, "_crowdface_env", None)
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session", autouse=True)
def isolated_dirs(pytestconfig):
    yield pytestconfig._crowdface_env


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
