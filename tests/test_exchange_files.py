"""The exchange files, judged by tools that are not crowdface: the Khronos glTF validator, and
pygltflib plus a hand-written accessor decoder checked against a hand-written OBJ reader.

Nothing here imports crowdface: a crowd is made with the command line and the checks read
only the files it writes, so a bug shared by crowdface's writer and its own reader cannot hide.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from scipy.spatial import cKDTree

REPO_ROOT = Path(__file__).resolve().parents[1]
VALIDATOR_SCRIPT = REPO_ROOT / "studio" / "web" / "scripts" / "validate-gltf.mjs"
VALIDATOR_PACKAGE = REPO_ROOT / "studio" / "web" / "node_modules" / "gltf-validator"

MEMBER_TOL_M = 1e-6  # float32 metres near 1.8 m step 1.2e-7; OBJ's 4 decimals in mm add 5e-8
GALLERY_TOL_M = 10e-6  # int16 over a ~0.27 m bust steps ~4 um, so rounding stays under 2.5 um
UV_TOL = 1e-6  # OBJ writes vt with 6 decimals


# --- the crowds ---------------------------------------------------------------------------


@dataclass
class Crowd:
    out: Path
    doc: dict
    head_only: bool

    @property
    def mesh_dir(self) -> Path:
        return self.out / self.doc["faces"]["mesh_dir"]

    @property
    def member_ids(self) -> list[str]:
        return [m["id"] for m in self.doc["members"]]

    def member_glbs(self) -> list[Path]:
        return [self.mesh_dir / f"{name}.glb" for name in self.member_ids]

    def all_glbs(self) -> list[Path]:
        return self.member_glbs() + [self.out / "gallery.glb"]

    def offset_m(self, fmt: str) -> float:
        return self.doc["faces"]["files"][fmt]["vertical_offset_mm"] / 1000.0


@pytest.fixture(scope="module", params=[False, True], ids=["full-body", "head-only"])
def crowd(request, tmp_path_factory) -> Crowd:
    head_only = request.param
    out = tmp_path_factory.mktemp("exchange") / ("head" if head_only else "full")
    cmd = [sys.executable, "-m", "crowdface.cli", "generate", "--out", str(out), "--size", "3", "--seed", "5",
           "--formats", "obj,glb", "--mix", "3dfn-eur=100", "--no-contact-sheet"]
    if head_only:
        cmd.append("--head-only")
    # The conftest's isolated cache lives in os.environ, which the child inherits.
    proc = subprocess.run(cmd, cwd=out.parent, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"crowdface generate failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    doc = json.loads((out / "crowd.json").read_text())
    c = Crowd(out, doc, head_only)
    for path in c.all_glbs() + [c.mesh_dir / f"{n}.obj" for n in c.member_ids]:
        assert path.is_file(), f"generate did not write {path}"
    return c


# --- a tiny OBJ reader --------------------------------------------------------------------


@dataclass
class Obj:
    v: np.ndarray  # (V, 3) file units (mm)
    vt: np.ndarray  # (T, 2) as written (OBJ's V axis: origin bottom-left)
    corner_v: np.ndarray  # (3 * triangles,) vertex index of each triangle corner, fan order
    corner_vt: np.ndarray  # (3 * triangles,) vt index of each triangle corner


def read_obj(path: Path) -> Obj:
    v, vt, cv, ct = [], [], [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vt.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            corners = []
            for token in parts[1:]:
                fields = token.split("/")
                assert len(fields) >= 2 and fields[1], f"{path}: face corner {token!r} has no vt"
                corners.append((int(fields[0]) - 1, int(fields[1]) - 1))
            # Fan triangulation of a polygon, the order a glTF writer keeps when it splits quads.
            for j in range(1, len(corners) - 1):
                for a, b in (corners[0], corners[j], corners[j + 1]):
                    cv.append(a)
                    ct.append(b)
    return Obj(np.asarray(v, float), np.asarray(vt, float), np.asarray(cv, np.int64), np.asarray(ct, np.int64))


# --- a glTF accessor decoder over pygltflib's JSON -------------------------------------------

COMPONENT_DTYPE = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
TYPE_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def load_glb(path: Path) -> tuple[pygltflib.GLTF2, bytes]:
    gltf = pygltflib.GLTF2().load_binary(str(path))
    blob = gltf.binary_blob()
    assert blob is not None, f"{path}: no BIN chunk"
    assert len(gltf.buffers) == 1 and gltf.buffers[0].uri is None, f"{path}: buffers should be the GLB's BIN chunk"
    assert gltf.buffers[0].byteLength <= len(blob)
    return gltf, blob


def accessor(gltf: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
    """Values of one accessor as float64 (normalised integers mapped as glTF 2.0 section 3.11 says)."""
    acc = gltf.accessors[index]
    assert acc.sparse is None, "sparse accessors are not expected in crowdface's output"
    view = gltf.bufferViews[acc.bufferView]
    assert view.buffer == 0
    dtype = np.dtype(COMPONENT_DTYPE[acc.componentType])
    width = TYPE_WIDTH[acc.type]
    element = dtype.itemsize * width
    stride = view.byteStride or element
    assert stride >= element
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    span = stride * (acc.count - 1) + element
    assert start + span <= (view.byteOffset or 0) + view.byteLength, f"accessor {index} overruns its bufferView"
    raw = np.zeros(stride * acc.count, np.uint8)
    raw[:span] = np.frombuffer(blob, np.uint8, count=span, offset=start)
    values = raw.reshape(acc.count, stride)[:, :element].copy().view(dtype).reshape(acc.count, width)
    if acc.normalized:
        assert dtype.kind in "iu", "only integer accessors may be normalized"
        bits = dtype.itemsize * 8
        if dtype.kind == "i":
            out = np.maximum(values / float(2 ** (bits - 1) - 1), -1.0)
        else:
            out = values / float(2 ** bits - 1)
    else:
        out = values.astype(np.float64)
    return out if width > 1 else out[:, 0]


def node_matrices(gltf: pygltflib.GLTF2) -> dict[int, np.ndarray]:
    """World matrix of every node reachable from the default scene."""
    def local(node) -> np.ndarray:
        if node.matrix is not None:
            return np.asarray(node.matrix, float).reshape(4, 4).T  # glTF stores column-major
        t = np.asarray(node.translation or [0, 0, 0], float)
        x, y, z, w = node.rotation or [0, 0, 0, 1]
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        m = np.eye(4)
        m[:3, :3] = r * np.asarray(node.scale or [1, 1, 1], float)
        m[:3, 3] = t
        return m

    world: dict[int, np.ndarray] = {}

    def walk(i: int, parent: np.ndarray) -> None:
        world[i] = parent @ local(gltf.nodes[i])
        for child in gltf.nodes[i].children or []:
            walk(child, world[i])

    for root in gltf.scenes[gltf.scene or 0].nodes:
        walk(root, np.eye(4))
    return world


@dataclass
class GlbMesh:
    name: str  # the member it shows
    positions: np.ndarray  # (G, 3) metres, node transform applied
    normals: np.ndarray  # (G, 3) as stored
    facing: np.ndarray  # (G, 3) the stored normals as world directions, not unit length
    uv: np.ndarray  # (G, 2) glTF convention
    indices: np.ndarray  # (3 * triangles,)


def glb_meshes(path: Path) -> list[GlbMesh]:
    gltf, blob = load_glb(path)
    world = node_matrices(gltf)
    out = []
    for i, m in world.items():
        node = gltf.nodes[i]
        if node.mesh is None:
            continue
        # One primitive per part (skin, eye, ...), all over one shared set of vertex attributes.
        prims = gltf.meshes[node.mesh].primitives
        prim = prims[0]
        for other in prims:
            assert other.mode in (None, pygltflib.TRIANGLES), f"{path}: primitive mode {other.mode} is not TRIANGLES"
            assert vars(other.attributes) == vars(prim.attributes), f"{path}: parts should share one vertex buffer"
        a = prim.attributes
        pos = accessor(gltf, blob, a.POSITION) @ m[:3, :3].T + m[:3, 3]
        normals = accessor(gltf, blob, a.NORMAL)
        # Directions transform with the inverse transpose (it also undoes the quantisation scale).
        facing = normals @ np.linalg.inv(m[:3, :3])
        uv = accessor(gltf, blob, a.TEXCOORD_0)
        idx = np.concatenate([accessor(gltf, blob, p.indices) for p in prims]).astype(np.int64)
        assert len(normals) == len(pos) == len(uv), f"{path}: attribute counts differ"
        name = (node.extras or {}).get("member") or node.name or gltf.meshes[node.mesh].name
        out.append(GlbMesh(name, pos, normals, facing, uv, idx))
    return out


def member_obj(crowd: Crowd, name: str) -> Obj:
    return read_obj(crowd.mesh_dir / f"{name}.obj")


# --- the Khronos validator ------------------------------------------------------------------


def test_khronos_validator_finds_no_errors_or_warnings(crowd):
    node = shutil.which("node")
    missing = None
    if node is None:
        missing = "node is not on PATH"
    elif not VALIDATOR_PACKAGE.is_dir():
        missing = f"{VALIDATOR_PACKAGE} is missing (run `npm ci` in studio/web)"
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"Khronos glTF validator unavailable in CI: {missing}")
        pytest.skip(f"Khronos glTF validator unavailable: {missing}")
    files = crowd.all_glbs()
    proc = subprocess.run([node, str(VALIDATOR_SCRIPT), *map(str, files)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=300)
    reports = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    assert len(reports) == len(files), f"validator gave {len(reports)} reports for {len(files)} files:\n{proc.stderr}"
    bad = {r["file"]: [m for m in r["messages"] if m["severity"] in ("error", "warning")]
           for r in reports if r["errors"] or r["warnings"]}
    assert not bad, "Khronos validator:\n" + json.dumps(bad, indent=1)
    assert proc.returncode == 0, proc.stderr


# --- geometry read back with pygltflib --------------------------------------------------------


def corners_by_order(obj: Obj, mesh: GlbMesh) -> tuple[np.ndarray, np.ndarray]:
    """(v, vt) of the OBJ corner each glTF vertex came from, pairing the two triangle lists
    corner by corner; each glTF vertex must come from exactly one (v, vt) pair."""
    assert len(mesh.indices) == len(obj.corner_v), "glTF and OBJ have different triangle counts"
    triples = np.unique(np.c_[mesh.indices, obj.corner_v, obj.corner_vt], axis=0)
    assert len(np.unique(triples[:, 0])) == len(triples), \
        "a glTF vertex is shared by OBJ corners with different positions or UVs"
    assert len(triples) == len(mesh.positions), "some glTF vertices are used by no triangle"
    src_v = np.empty(len(mesh.positions), np.int64)
    src_vt = np.empty(len(mesh.positions), np.int64)
    src_v[triples[:, 0]] = triples[:, 1]
    src_vt[triples[:, 0]] = triples[:, 2]
    # Splitting should add copies at UV seams only: one glTF vertex per distinct (v, vt) pair.
    assert len(np.unique(np.c_[obj.corner_v, obj.corner_vt], axis=0)) == len(mesh.positions)
    return src_v, src_vt


def corners_by_uv(obj: Obj, mesh: GlbMesh) -> tuple[np.ndarray, np.ndarray]:
    """For a gallery bust cut from a full-body member, whose triangles are a subset of the OBJ's:
    the base mesh gives nearly every (v, vt) pair its own UV, so the UV finds the corner. The
    two eyeballs share one iris layout (the same UVs on both); their corners are told apart
    by position, once the bust's grid shift is known from the unambiguous ones."""
    pairs = np.unique(np.c_[obj.corner_v, obj.corner_vt], axis=0)
    gl_uv = np.c_[obj.vt[pairs[:, 1], 0], 1.0 - obj.vt[pairs[:, 1], 1]]
    tree = cKDTree(gl_uv)
    spacing, _ = tree.query(gl_uv, k=2)
    unique_uv = spacing[:, 1] > 10 * UV_TOL
    assert unique_uv.mean() > 0.97, "the OBJ's UVs are not distinct enough to identify corners"
    tree = cKDTree(gl_uv[unique_uv])
    dist, nearest = tree.query(mesh.uv, k=1)
    found = dist <= UV_TOL
    assert found.mean() > 0.97, "too few gallery UVs match an OBJ corner"
    chosen = np.flatnonzero(unique_uv)[nearest]
    shift = np.median(mesh.positions[found] - obj.v[pairs[chosen[found], 0]] / 1000.0, axis=0)
    for g in np.flatnonzero(~found):  # an eyeball corner: the same UV on both globes
        candidates = np.flatnonzero(np.abs(gl_uv - mesh.uv[g]).max(axis=1) <= UV_TOL)
        assert len(candidates), f"gallery UV {mesh.uv[g]} matches no OBJ corner"
        gap = np.linalg.norm(obj.v[pairs[candidates, 0]] / 1000.0 + shift - mesh.positions[g], axis=1)
        chosen[g] = candidates[np.argmin(gap)]
    assert len(np.unique(chosen)) == len(chosen), "two gallery vertices claim the same OBJ corner"
    return pairs[chosen, 0], pairs[chosen, 1]


def check_against_obj(mesh: GlbMesh, obj: Obj, src_v: np.ndarray, src_vt: np.ndarray, offset_m: float,
                      tol_m: float, grid_offset: bool, head_frame: bool = False) -> np.ndarray:
    """Positions and UVs of `mesh` against the OBJ corners they came from; returns the
    horizontal offset of the mesh (non-zero only where a gallery lays busts on a grid).
    `head_frame`: the mesh is a bust of a full-body OBJ, its head brought back where its face
    put it (a body carries the head up or down), so it may also sit higher or lower."""
    expected = obj.v[src_v] / 1000.0 + np.array([0.0, offset_m, 0.0])
    diff = mesh.positions - expected
    shift = np.zeros(3)
    if grid_offset:
        # The grid cell is not recorded anywhere; it must at least be one rigid shift.
        axes = [0, 1, 2] if head_frame else [0, 2]
        shift[axes] = (diff.max(axis=0)[axes] + diff.min(axis=0)[axes]) / 2
    err = np.abs(diff - shift).max()
    assert err <= tol_m, f"{mesh.name}: positions differ from the OBJ by up to {err * 1e6:.2f} um"
    expected_uv = np.c_[obj.vt[src_vt, 0], 1.0 - obj.vt[src_vt, 1]]
    uv_err = np.abs(mesh.uv - expected_uv).max()
    assert uv_err <= UV_TOL, f"{mesh.name}: UVs differ from the OBJ corners by up to {uv_err:.2e}"
    return shift


def test_member_glb_positions_and_uvs_match_obj(crowd):
    offset = crowd.offset_m("glb") - crowd.offset_m("obj")
    assert offset == 0.0, "OBJ and GLB are documented to share one origin (the floor on y = 0)"
    for path in crowd.member_glbs():
        (mesh,) = glb_meshes(path)
        obj = member_obj(crowd, mesh.name)
        assert mesh.name == path.stem
        src_v, src_vt = corners_by_order(obj, mesh)
        check_against_obj(mesh, obj, src_v, src_vt, offset, MEMBER_TOL_M, grid_offset=False)


def test_gallery_positions_and_uvs_match_obj(crowd):
    meshes = glb_meshes(crowd.out / "gallery.glb")
    assert sorted(m.name for m in meshes) == sorted(crowd.member_ids)
    # The gallery stands busts at their height on the per-member GLB's floor; crowd.json's gallery
    # entry records no offset of its own, so the GLB one is what a reader must assume (the
    # OBJ's is the same: one origin for every format).
    offset = crowd.offset_m("glb") - crowd.offset_m("obj")
    shifts = []
    for mesh in meshes:
        obj = member_obj(crowd, mesh.name)
        if len(mesh.indices) == len(obj.corner_v):
            src_v, src_vt = corners_by_order(obj, mesh)
        else:
            assert not crowd.head_only, "a head-only crowd's gallery should hold the same bust as its OBJs"
            src_v, src_vt = corners_by_uv(obj, mesh)
        shifts.append(check_against_obj(mesh, obj, src_v, src_vt, offset, GALLERY_TOL_M, grid_offset=True,
                                        head_frame=not crowd.head_only))
    shifts = np.array(shifts)
    gaps = np.linalg.norm(shifts[:, None, [0, 2]] - shifts[None, :, [0, 2]], axis=2)
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() > 0.2, "two gallery busts share a grid cell"


@pytest.mark.parametrize("which", ["members", "gallery"])
def test_normals_unit_and_indices_in_range(crowd, which):
    paths = crowd.member_glbs() if which == "members" else [crowd.out / "gallery.glb"]
    # int8 normals round each component by up to 1/254, so a unit vector can read 0.7% off.
    tol = 1e-5 if which == "members" else 0.01
    for path in paths:
        for mesh in glb_meshes(path):
            assert len(mesh.indices) % 3 == 0
            assert mesh.indices.min() >= 0 and mesh.indices.max() < len(mesh.positions), \
                f"{path.name}/{mesh.name}: triangle index out of range"
            length = np.linalg.norm(mesh.normals, axis=1)
            assert np.abs(length - 1).max() <= tol, f"{path.name}/{mesh.name}: normal lengths {length.min()}..{length.max()}"
            # Normals should face the way the triangles wind (counter-clockwise is front in glTF).
            tri = mesh.positions[mesh.indices.reshape(-1, 3)]
            face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            agree = np.einsum("tij,tj->ti", mesh.facing[mesh.indices.reshape(-1, 3)], face)
            big = np.linalg.norm(face, axis=1) > 1e-10
            assert (agree[big] > 0).mean() > 0.99, f"{path.name}/{mesh.name}: normals disagree with the winding"


# --- glTF facts ---------------------------------------------------------------------------


def test_asset_version_and_y_up_metres(crowd):
    for path in crowd.all_glbs():
        gltf, _ = load_glb(path)
        assert gltf.asset.version == "2.0", path.name
        for mesh in glb_meshes(path):
            lo, hi = mesh.positions.min(axis=0), mesh.positions.max(axis=0)
            extent = hi - lo
            # Busts in either crowd stand at the member's height: the crown is the top of a person.
            assert 1.5 <= hi[1] <= 1.9, f"{path.name}/{mesh.name}: top at y = {hi[1]:.3f} m"
            if path.name != "gallery.glb" and not crowd.head_only:
                assert 1.5 <= extent[1] <= 1.9, f"{mesh.name}: {extent[1]:.3f} m tall; metres, Y up?"
                # The base mesh holds its arms out (about 1 m span), so height only has to lead.
                assert extent[1] > max(extent[0], extent[2]), f"{mesh.name}: extent {extent}; is Y up?"
                assert abs(lo[1]) < 0.1, f"{mesh.name}: feet at y = {lo[1]:.3f} m, not on the floor"
            else:
                assert 0.15 <= extent[1] <= 0.5, f"{path.name}/{mesh.name}: bust {extent[1]:.3f} m tall"


def test_gallery_shares_indices_and_uvs(crowd):
    gltf, _ = load_glb(crowd.out / "gallery.glb")
    prims = [p for m in gltf.meshes for p in m.primitives]
    assert len(gltf.meshes) == len(crowd.member_ids)
    parts = len(gltf.meshes[0].primitives)
    assert len({p.indices for p in prims}) == parts, "gallery meshes should share one indices accessor per part"
    assert len({p.attributes.TEXCOORD_0 for p in prims}) == 1, "gallery meshes should share one TEXCOORD_0 accessor"
    assert len({p.attributes.POSITION for p in prims}) == len(gltf.meshes), "each bust needs its own positions"
    quantised = any(gltf.accessors[p.attributes.POSITION].componentType != 5126 for p in prims)
    if quantised:
        assert "KHR_mesh_quantization" in (gltf.extensionsRequired or [])
