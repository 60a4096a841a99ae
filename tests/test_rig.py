"""Rigged members: MakeHuman's skeletons refitted to each member, skinned in its GLB."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import blender_json, node_json
from crowdface.crowd import BaseMeshRef, CrowdSpec
from crowdface.errors import CrowdfaceError
from crowdface.exchange.gltf import glb_accessor, read_glb
from crowdface.geometry.engine import face_engine
from crowdface.geometry.skeleton import MAX_INFLUENCES, load_skeleton, vec_roll_to_mat3
from crowdface.exchange.topology import full_topology
from crowdface.pipeline import generate_crowd, resolve_rig


@pytest.fixture(scope="module")
def engine():
    return face_engine()


@pytest.fixture(scope="module")
def rigged(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "crowd"
    crowd, _ = generate_crowd(CrowdSpec(name="rig", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=9), out,
                              formats=["glb"], gallery=False, contact_sheet=False)
    return crowd, out


def node_worlds(gltf: dict) -> dict[int, np.ndarray]:
    """World matrix of every node of the default scene, from its translation and rotation."""
    def local(node):
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(node.get("rotation", [0, 0, 0, 1])).as_matrix()
        m[:3, 3] = node.get("translation", [0, 0, 0])
        return m

    world = {}

    def visit(i, parent):
        world[i] = parent @ local(gltf["nodes"][i])
        for child in gltf["nodes"][i].get("children", []):
            visit(child, world[i])

    for root in gltf["scenes"][0]["nodes"]:
        visit(root, np.eye(4))
    return world


def skinned(gltf: dict, blob: bytes, posed: dict[int, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rest POSITION, skinned positions) of the member, as glTF 2.0 section 3.7.3 skins them,
    with `posed` replacing some joints' local matrices."""
    prim = gltf["meshes"][0]["primitives"][0]["attributes"]
    pos = glb_accessor(gltf, blob, prim["POSITION"]).astype(float)
    joints = glb_accessor(gltf, blob, prim["JOINTS_0"]).astype(int)
    weights = glb_accessor(gltf, blob, prim["WEIGHTS_0"]).astype(float)
    skin = gltf["skins"][0]
    ibm = glb_accessor(gltf, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    if posed:
        for i, m in posed.items():
            node = gltf["nodes"][i]
            node["rotation"] = Rotation.from_matrix(m[:3, :3]).as_quat().tolist()
    world = node_worlds(gltf)
    mats = np.array([world[j] for j in skin["joints"]]) @ ibm
    homo = np.c_[pos, np.ones(len(pos))]
    out = np.zeros_like(pos)
    for k in range(joints.shape[1]):
        out += weights[:, k, None] * np.einsum("vij,vj->vi", mats[joints[:, k]], homo)[:, :3]
    return pos, out


def test_a_member_glb_carries_its_rig_and_its_rest_pose_is_the_mesh(rigged):
    crowd, out = rigged
    assert crowd.exports.rig == "game_engine"
    for member_id in crowd.ids:
        gltf, blob = read_glb((out / "meshes" / f"{member_id}.glb").read_bytes())
        skin = gltf["skins"][0]
        assert len(skin["joints"]) == 56  # the game_engine rig's 53 and crowdface's jaw and eyes
        names = {gltf["nodes"][j]["name"] for j in skin["joints"]}
        assert {"head", "neck_01", "pelvis", "foot_l", "hand_r"} <= names
        attrs = gltf["meshes"][0]["primitives"][0]["attributes"]
        weights = glb_accessor(gltf, blob, attrs["WEIGHTS_0"])
        assert weights.shape[1] == MAX_INFLUENCES and weights.min() >= 0
        assert np.abs(weights.sum(axis=1, dtype=np.float64) - 1).max() < 1e-6
        rest, posed = skinned(gltf, blob)
        assert np.abs(posed - rest).max() < 1e-5  # metres: float32 matrices round to ~1e-7 m


def test_posing_the_head_turns_the_head_and_leaves_the_feet(rigged):
    crowd, out = rigged
    gltf, blob = read_glb((out / "meshes" / f"{crowd.ids[0]}.glb").read_bytes())
    head = next(i for i in gltf["skins"][0]["joints"] if gltf["nodes"][i]["name"] == "head")
    node = gltf["nodes"][head]
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_quat(node["rotation"]).as_matrix() @ Rotation.from_euler("x", 30, degrees=True).as_matrix()
    rest, posed = skinned(gltf, blob, {head: turn})
    moved = np.linalg.norm(posed - rest, axis=1)
    top = rest[:, 1] > rest[:, 1].max() - 0.05  # the crown, metres
    feet = rest[:, 1] < 0.05
    assert moved[top].min() > 0.03  # a 30 degree nod carries the crown several centimetres (a small head less)
    assert moved[feet].max() < 1e-6  # untouched but for float32 matrices
    # The crown keeps its distance from the head joint: a rotation about it, not a stretch.
    pivot = node_worlds(gltf)[head][:3, 3]
    np.testing.assert_allclose(np.linalg.norm(posed[top] - pivot, axis=1),
                               np.linalg.norm(rest[top] - pivot, axis=1), atol=1e-5)


def test_the_skeleton_follows_the_mesh(engine):
    """Bone points follow the mesh exactly where it moves affinely, and an eye joint stays at
    its globe's centre in a member."""
    skeleton = load_skeleton(engine, "default")
    base = engine.base.positions
    heads, tails = skeleton.heads_tails(base)
    A = np.array([[1.08, 0.02, 0.0], [0.0, 0.95, 0.03], [0.01, 0.0, 1.1]])
    shift = np.array([3.0, -40.0, 7.0])
    moved_heads, moved_tails = skeleton.heads_tails(base @ A.T + shift)
    np.testing.assert_allclose(moved_heads, heads @ A.T + shift, atol=1e-6)
    np.testing.assert_allclose(moved_tails, tails @ A.T + shift, atol=1e-6)
    rng = np.random.default_rng(2)
    model_member = engine.deform((engine.base_landmarks + rng.normal(0, 1.5, engine.base_landmarks.shape))[None])[0]
    member_heads, _ = skeleton.heads_tails(model_member)
    for side, part in (("L", "helper-l-eye"), ("R", "helper-r-eye")):
        verts = engine.base.rigid_parts[part]
        centre = (model_member[verts].min(axis=0) + model_member[verts].max(axis=0)) / 2
        np.testing.assert_allclose(member_heads[skeleton.bones.index(f"eye.{side}")], centre, atol=0.5)


def test_bone_frames_are_blenders():
    """vec_roll_to_mat3: Y along the bone, a proper rotation, roll turning X about Y."""
    for axis in ([0, 1, 0], [0, -1, 0], [1, 0, 0], [0.3, -0.2, 0.93]):
        nor = np.asarray(axis, float) / np.linalg.norm(axis)
        for roll in (0.0, 0.7):
            R = vec_roll_to_mat3(nor, roll)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.isclose(np.linalg.det(R), 1.0)
            np.testing.assert_allclose(R[:, 1], nor, atol=1e-12)
    R0, R1 = vec_roll_to_mat3(np.array([0.0, 0.0, 1.0]), 0.0), vec_roll_to_mat3(np.array([0.0, 0.0, 1.0]), 0.5)
    assert np.isclose(R0[:, 0] @ R1[:, 0], np.cos(0.5))


def test_rig_choices_are_checked(tmp_path):
    spec = CrowdSpec(name="r", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    with pytest.raises(CrowdfaceError, match="--rig: unknown rig 'mixamoo'"):
        generate_crowd(spec, tmp_path / "a", formats=["glb"], rig="mixamoo")
    assert not (tmp_path / "a").exists()
    crowd, _ = generate_crowd(spec, tmp_path / "b", formats=["glb"], gallery=False, contact_sheet=False, rig="none")
    gltf, _ = read_glb((tmp_path / "b" / "meshes" / f"{crowd.ids[0]}.glb").read_bytes())
    assert "skins" not in gltf and crowd.exports.rig == "none"
    custom = BaseMeshRef(tmp_path / "head.obj", tmp_path / "head.json")
    assert resolve_rig(custom, None) == "none"
    with pytest.raises(CrowdfaceError, match="--rig game_engine: MakeHuman's rigs fit MakeHuman's base mesh only"):
        resolve_rig(custom, "game_engine")


def test_three_js_loads_the_rig_and_nods_the_head(rigged):
    """three.js's GLTFLoader in node: the skinned rest pose is the mesh, a head nod moves the
    head and not the feet."""
    crowd, out = rigged
    report = node_json("pose-rigged.mjs", out / "meshes" / f"{crowd.ids[0]}.glb", "head", "30")
    assert report["bones"] == 56
    assert report["restError"] < 1e-6  # metres
    assert report["maxFeet"] < 1e-6
    assert report["maxMove"] > 0.05 and report["moved"] > 1000


def test_blender_imports_the_rig_and_nods_the_head(rigged):
    """Blender 5.0 (the bpy wheel in .venv-blender, which `make test` installs): one armature
    of 56 bones driving the mesh, rest pose the static mesh, a head nod moving the head only."""
    crowd, out = rigged
    report = blender_json("blender_inspect.py", out / "meshes" / f"{crowd.ids[0]}.glb")
    assert report["armatures"] == 1 and report["skinned_meshes"] == 1, report
    assert report["bones"] == 56 and report["vertex_groups"] == 56
    assert report["rest_error_m"] < 1e-5
    assert 1.5 < report["height_m"] < 2.0  # metres, as the GLB says, not millimetres
    assert report["moved"] > 1000 and report["max_move_m"] > 0.05
    assert report["feet_move_m"] < 1e-6


def test_the_mixamo_rig_is_offered_by_name(tmp_path):
    """--rig mixamo: MPFB2's Mixamo-named skeleton (52 bones, `mixamorig:Hips` ...), refitted and
    skinned like the others, its rest pose the mesh."""
    spec = CrowdSpec(name="x", size=1, female_percent=100, mix={"3dfn-eur": 100}, seed=4)
    crowd, _ = generate_crowd(spec, tmp_path / "x", formats=["glb"], gallery=False, contact_sheet=False,
                              rig="mixamo", morphs=["none"], lods=1)
    gltf, blob = read_glb((tmp_path / "x" / "meshes" / f"{crowd.ids[0]}.glb").read_bytes())
    names = [gltf["nodes"][j]["name"] for j in gltf["skins"][0]["joints"]]
    assert len(names) == 52 and {"mixamorig:Hips", "mixamorig:Head", "mixamorig:LeftHand"} <= set(names)
    rest, posed = skinned(gltf, blob)
    assert np.abs(posed - rest).max() < 1e-5
    assert crowd.exports.rig == "mixamo"


def test_the_game_engine_rig_gains_a_jaw_and_eyes_that_move_their_own_parts(rigged, engine):
    """crowdface's face joints on the game_engine rig: the jaw (from the default rig's jaw,
    lower lip and tongue weights) opens the lower teeth and leaves the upper ones; an eye joint
    sits at its globe's centre and turns that globe alone."""
    crowd, out = rigged
    gltf, blob = read_glb((out / "meshes" / f"{crowd.ids[0]}.glb").read_bytes())
    joint = {gltf["nodes"][j]["name"]: j for j in gltf["skins"][0]["joints"]}
    assert {"jaw", "eye_l", "eye_r"} <= set(joint)
    assert all(gltf["nodes"][joint["head"]]["children"].count(joint[j]) == 1 for j in ("jaw", "eye_l", "eye_r"))
    prims = {gltf["materials"][p["material"]]["name"]: np.unique(glb_accessor(gltf, blob, p["indices"]))
             for p in gltf["meshes"][0]["primitives"]}
    base_of = full_topology(engine).vertices[full_topology(engine).gl_source]
    upper = np.isin(base_of, np.flatnonzero(group_mask(engine, "helper-upper-teeth")))
    lower = np.isin(base_of, np.flatnonzero(group_mask(engine, "helper-lower-teeth")))
    for name, degrees, moves, stays in (("jaw", 15, lower, upper),
                                        ("eye_l", 20, np.isin(base_of, engine.base.rigid_parts["helper-l-eye"]),
                                         np.isin(base_of, engine.base.rigid_parts["helper-r-eye"]))):
        node = gltf["nodes"][joint[name]]
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_quat(node["rotation"]).as_matrix() @ \
            Rotation.from_euler("x", degrees, degrees=True).as_matrix()
        rest, posed = skinned(gltf, blob, {joint[name]: turn})
        moved = np.linalg.norm(posed - rest, axis=1)
        # Every vertex of the part moves (the eye's nearest to its turning axis by half a
        # millimetre: the axis follows the member's gaze), the other part not at all.
        assert moved[moves].min() > 0.0005 and moved[stays].max() < 1e-6, name
        assert moved[prims["crowdface_skin"]].max() > (0.005 if name == "jaw" else 0)


def group_mask(engine, group: str) -> np.ndarray:
    """Kept vertices of one OBJ group of the base mesh."""
    from crowdface.geometry.objfile import read_obj

    obj = read_obj(engine.base.mesh_file)
    gid = obj.group_names.index(group)
    ids = np.unique(np.concatenate([f for f, g in zip(obj.faces, obj.face_groups) if g == gid]))
    return np.isin(engine.base.obj_vertex, ids)
