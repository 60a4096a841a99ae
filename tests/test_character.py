"""Engine-ready members: ARKit face shapes fitted to each face, measurement morphs, parts with
their own materials and colours, one origin across formats, and the gallery's encodings."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import blender_json, blender_python, node_json, validator_reports
from crowdface.appearance import MONK_SKIN_TONES, Palette, member_look
from crowdface.crowd import CrowdSpec
from crowdface.errors import CrowdfaceError
from crowdface.exchange.gltf import glb_accessor, read_glb
from crowdface.geometry.faceshapes import ARKIT_SHAPES, face_units, member_shapes
from crowdface.geometry.morphs import MORPH_PREFIX
from crowdface.pipeline import generate_crowd, resolve_morphs

PARTS = {"crowdface_skin", "crowdface_eye", "crowdface_lashes", "crowdface_teeth", "crowdface_tongue"}


@pytest.fixture(scope="module")
def characters(tmp_path_factory):
    """Two members of different populations with every morph group, the default rig (jaw,
    eyes), OBJ beside GLB, and a palette that gives one population its own skin tones."""
    out = tmp_path_factory.mktemp("characters") / "crowd"
    palette = Palette.from_json({"populations": {"ansur2-black": {"skin": ["#604134", "#3a312a"]}}})
    spec = CrowdSpec(name="c", size=2, female_percent=50, mix={"3dfn-eur": 50, "ansur2-black": 50}, seed=21,
                     palette=palette)
    crowd, _ = generate_crowd(spec, out, formats=["obj", "glb"], contact_sheet=False, rig="default",
                              morphs=["arkit", "measures"], gallery_encoding="quantized")
    return crowd, out


def member_file(out: Path, crowd, i: int, ext: str) -> Path:
    return out / "meshes" / f"{crowd.ids[i]}.{ext}"


def target_offsets(gltf: dict, blob: bytes, name: str) -> np.ndarray:
    """The named morph target's offsets (G, 3) metres, sparse accessor expanded."""
    k = gltf["meshes"][0]["extras"]["targetNames"].index(name)
    acc = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["targets"][k]["POSITION"]]
    sparse = acc["sparse"]
    view = gltf["bufferViews"][sparse["indices"]["bufferView"]]
    dtype = np.uint16 if sparse["indices"]["componentType"] == 5123 else np.uint32
    rows = np.frombuffer(blob, dtype, sparse["count"], view["byteOffset"])
    view = gltf["bufferViews"][sparse["values"]["bufferView"]]
    values = np.frombuffer(blob, np.float32, sparse["count"] * 3, view["byteOffset"]).reshape(-1, 3)
    out = np.zeros((acc["count"], 3))
    out[rows] = values
    return out


def landmark_points(doc: dict, positions: np.ndarray) -> dict[str, np.ndarray]:
    out = {}
    for lid, spec in doc["landmarks"].items():
        if "vertex" in spec:
            out[lid] = positions[spec["vertex"]]
        else:
            out[lid] = (positions[spec["vertices"]] * np.asarray(spec["weights"])[:, None]).sum(0)
    return out


def test_every_member_carries_the_52_arkit_shapes_named_as_arkit_names_them(characters):
    crowd, out = characters
    for i in range(len(crowd)):
        gltf, _ = read_glb(member_file(out, crowd, i, "glb").read_bytes())
        mesh = gltf["meshes"][0]
        names = mesh["extras"]["targetNames"]
        assert names[:52] == list(ARKIT_SHAPES) and len(set(names)) == len(names)
        assert len(mesh["weights"]) == len(names)
        for prim in mesh["primitives"]:
            assert len(prim["targets"]) == len(names)  # glTF: every primitive has every target
            assert set(prim["targets"][0]) == {"POSITION"}


def test_a_blink_closes_the_members_own_lids_without_entering_its_eye(characters):
    """eyeBlink, at weight 1 on each member's own face: the upper lid margin (ps) comes down
    to the lower (pi), and no lid vertex of any of the 52 shapes goes into its globe deeper
    than it sits at rest."""
    crowd, _ = characters
    engine = crowd.engine
    units = face_units(engine)
    for i in range(len(crowd)):
        rest = np.asarray(crowd.geometry(i).positions)
        shapes = {s.name: s for s in member_shapes(engine, rest)}
        for side, name in (("l", "eyeBlinkLeft"), ("r", "eyeBlinkRight")):
            posed = rest.copy()
            posed[shapes[name].vertices] += shapes[name].offsets
            lm = {k: engine.base.landmarks[k] for k in (f"ps_{side}", f"pi_{side}")}
            gap = {label: [(P[m.vertices] * m.weights[:, None]).sum(0) for m in lm.values()] for label, P in
                   (("rest", rest), ("blink", posed))}
            assert gap["rest"][0][1] - gap["rest"][1][1] > 5.0  # mm: the fissure is open at rest
            # and shut by the blink: the lids meet, the upper one a little past the lower, as
            # MakeHuman's own blink passes it by 1.0 mm on its base mesh.
            assert -2.0 < gap["blink"][0][1] - gap["blink"][1][1] < 0.5
        for shape in shapes.values():
            posed = rest.copy()
            posed[shape.vertices] += shape.offsets
            for ball, lid in units.lids:
                centre_rest, centre = rest[ball].mean(0), posed[ball].mean(0)
                radius = np.linalg.norm(rest[ball] - centre_rest, axis=1).mean()
                at_rest = np.linalg.norm(rest[lid] - centre_rest, axis=1)
                posed_d = np.linalg.norm(posed[lid] - centre, axis=1)
                assert (posed_d >= np.minimum(at_rest, radius) - 1e-4).all(), shape.name


def test_a_wide_mouths_smile_spans_its_own_mouth(characters):
    """The smile carried through the member's deformation: the mouth corner's sideways travel
    keeps its proportion to the mouth's width (ch-ch), where the base's raw offsets would not."""
    crowd, _ = characters
    engine = crowd.engine
    base = engine.base
    ch = base.landmarks["ch_l"]
    raw = next(s for s in face_units(engine).shapes if s.name == "mouthSmileLeft")

    def point(P, lid):
        lm = base.landmarks[lid]
        return (P[lm.vertices] * lm.weights[:, None]).sum(0)

    def corner_travel(shape):
        dense = np.zeros((len(base.positions), 3))
        dense[shape.vertices] = shape.offsets
        return (dense[ch.vertices] * ch.weights[:, None]).sum(0)[0]

    def mouth_width(P):
        return np.linalg.norm(point(P, "ch_l") - point(P, "ch_r"))

    wide = base.positions.copy()
    wide[:, 0] *= 1.2  # a face 20 % wider: its mouth too
    smile = next(s for s in member_shapes(engine, wide) if s.name == "mouthSmileLeft")
    base_ratio = corner_travel(raw) / mouth_width(base.unrefit_positions)
    wide_ratio = corner_travel(smile) / mouth_width(wide)
    assert wide_ratio == pytest.approx(base_ratio, rel=0.05)
    assert corner_travel(smile) == pytest.approx(1.2 * corner_travel(raw), rel=0.05)


def test_jaw_open_carries_the_lower_teeth_and_tongue(characters):
    crowd, out = characters
    gltf, blob = read_glb(member_file(out, crowd, 0, "glb").read_bytes())
    jaw = np.linalg.norm(target_offsets(gltf, blob, "jawOpen"), axis=1)
    moved = {}
    for prim in gltf["meshes"][0]["primitives"]:
        used = np.unique(glb_accessor(gltf, blob, prim["indices"]))
        moved[gltf["materials"][prim["material"]]["name"]] = jaw[used].max()
    assert moved["crowdface_teeth"] > 0.01 and moved["crowdface_tongue"] > 0.01  # metres
    assert moved["crowdface_skin"] > 0.01 and moved["crowdface_eye"] == 0


def test_a_measure_morph_at_weight_1_changes_its_measurement_by_its_mm_per_unit(characters):
    """Re-measured on the exported GLB through its landmark file: rest value + the morph at
    weight 1 changes the measurement by the millimetres its extras state (0.05 mm)."""
    crowd, out = characters
    doc = json.loads((out / "meshes" / "landmarks_glb.json").read_text())
    mset = crowd.mset_of(0)
    gltf, blob = read_glb(member_file(out, crowd, 0, "glb").read_bytes())
    attrs = gltf["meshes"][0]["primitives"][0]["attributes"]
    positions = glb_accessor(gltf, blob, attrs["POSITION"]).astype(float)
    assert "glTF" in doc["vertex_numbering"]  # glTF vertices, as an engine reads them

    def measure(P):
        points = landmark_points(doc, P * 1000.0)
        return mset.measure(np.array([points[lid] for lid in mset.landmark_ids])[None])[0]

    rest = measure(positions)
    names = gltf["meshes"][0]["extras"]["targetNames"]
    measured = [n for n in names if n.startswith(MORPH_PREFIX)]
    assert len(measured) == len(mset.ids)
    for name in measured:
        k = names.index(name)
        extras = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["targets"][k]["POSITION"]]["extras"]
        col = mset.ids.index(extras["measurement"])
        change = measure(positions + target_offsets(gltf, blob, name))[col] - rest[col]
        assert change == pytest.approx(extras["mm_per_unit_weight"], abs=0.05), name
        assert extras["mm_per_unit_weight"] == pytest.approx(1.0, abs=0.05), name


def test_parts_have_their_own_materials_and_members_their_own_colours(characters):
    crowd, out = characters
    for i in range(len(crowd)):
        look = crowd.look(i)
        gltf, blob = read_glb(member_file(out, crowd, i, "glb").read_bytes())
        materials = {m["name"]: m for m in gltf["materials"]}
        assert set(materials) == PARTS
        assert len(gltf["meshes"][0]["primitives"]) == len(PARTS)
        assert materials["crowdface_skin"]["extras"]["srgb"] == look.skin
        assert materials["crowdface_eye"]["extras"]["iris_srgb"] == look.iris
        image = gltf["images"][gltf["textures"][materials["crowdface_eye"]["pbrMetallicRoughness"]
                                                ["baseColorTexture"]["index"]]["source"]]
        view = gltf["bufferViews"][image["bufferView"]]
        png = blob[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
        assert image["mimeType"] == "image/png" and png[:8] == b"\x89PNG\r\n\x1a\n"
        if crowd.member_populations[i] == "ansur2-black":
            assert look.skin in ("#604134", "#3a312a")  # the population's own palette
        else:
            assert look.skin in MONK_SKIN_TONES
        mtl = (out / "meshes" / "crowd.mtl").read_text()
        obj = member_file(out, crowd, i, "obj").read_text()
        assert f"usemtl crowdface_skin_{look.skin[1:]}" in obj and f"newmtl crowdface_skin_{look.skin[1:]}" in mtl
        assert (out / "meshes" / f"eye_{look.iris[1:]}.png").is_file()


def test_a_members_look_depends_on_seed_index_and_population_only():
    palette = Palette()
    looks = [member_look(palette, 5, i, "3dfn-eur") for i in range(200)]
    assert looks == [member_look(palette, 5, i, "3dfn-eur") for i in range(200)]
    assert len({look.skin for look in looks}) == len(MONK_SKIN_TONES)  # every tone is drawn


@pytest.mark.parametrize("doc, field", [
    ({"skin": []}, "palette.skin"),
    ({"skin": ["#12345"]}, "palette.skin"),
    ({"iris": "blue"}, "palette.iris"),
    ({"eyes": ["#123456"]}, "unknown field"),
    ({"populations": {"3dfn-eur": {"skin": ["red"]}}}, "palette.populations.3dfn-eur.skin"),
])
def test_a_bad_palette_is_refused_by_field(doc, field):
    with pytest.raises(CrowdfaceError, match=field.replace(".", r"\.")):
        Palette.from_json(doc)


def test_a_palette_for_an_unknown_population_is_refused_and_nothing_is_written(tmp_path):
    spec = CrowdSpec(name="p", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1,
                     palette=Palette.from_json({"populations": {"martians": {"skin": ["#112233"]}}}))
    with pytest.raises(CrowdfaceError, match="palette.populations: unknown population"):
        generate_crowd(spec, tmp_path / "p")
    assert not (tmp_path / "p").exists()


def test_obj_and_glb_share_one_origin_and_the_obj_has_normals(characters):
    crowd, out = characters
    obj = member_file(out, crowd, 0, "obj").read_text().splitlines()
    v = np.array([[float(x) for x in line.split()[1:]] for line in obj if line.startswith("v ")])
    vn = np.array([[float(x) for x in line.split()[1:]] for line in obj if line.startswith("vn ")])
    assert len(vn) == len(v)
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1, atol=1e-3)
    assert all(len(c.split("/")) == 3 for line in obj if line.startswith("f ") for c in line.split()[1:])
    gltf, blob = read_glb(member_file(out, crowd, 0, "glb").read_bytes())
    from crowdface.exchange.topology import full_topology
    topology = full_topology(crowd.engine)
    glb = glb_accessor(gltf, blob, gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]) * 1000.0
    np.testing.assert_allclose(v[topology.gl_source], glb, atol=2e-3)  # mm: OBJ's 4 decimals, float32
    assert abs(v[:, 1].min()) < 1e-3  # the floor on y = 0 in both


def test_morph_choices_are_checked(tmp_path):
    from crowdface.crowd import BaseMeshRef
    assert resolve_morphs(BaseMeshRef(), None) == ("arkit",)
    assert resolve_morphs(BaseMeshRef(), ["none"]) == ()
    custom = BaseMeshRef(tmp_path / "head.obj", tmp_path / "head.json")
    assert resolve_morphs(custom, None) == ()
    with pytest.raises(CrowdfaceError, match="--morphs: unknown group"):
        resolve_morphs(BaseMeshRef(), ["arkit", "visemes"])
    with pytest.raises(CrowdfaceError, match="--morphs arkit: the ARKit face shapes are modelled on MakeHuman"):
        resolve_morphs(custom, ["arkit"])
    spec = CrowdSpec(name="m", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    with pytest.raises(CrowdfaceError, match="--gallery-encoding"):
        generate_crowd(spec, tmp_path / "g", gallery_encoding="draco")
    assert not (tmp_path / "g").exists()


@pytest.mark.parametrize("encoding", ["plain", "quantized"])
def test_the_khronos_validator_passes_members_and_galleries(characters, tmp_path, encoding):
    """A member with every morph, skin and texture, its lowest level of detail, and the gallery
    in both encodings: no errors, no warnings. The plain gallery needs no extension."""
    crowd, out = characters
    gallery = out / "gallery.glb"
    if encoding == "plain":
        spec = CrowdSpec(name="g", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=3)
        generate_crowd(spec, tmp_path / "g", formats=["glb"], contact_sheet=False, morphs=["none"])
        gallery = tmp_path / "g" / "gallery.glb"
    gltf, _ = read_glb(gallery.read_bytes())
    assert ("KHR_mesh_quantization" in gltf.get("extensionsRequired", [])) == (encoding == "quantized")
    files = [member_file(out, crowd, 0, "glb"), out / "meshes" / f"{crowd.ids[0]}_lod2.glb", gallery]
    reports = validator_reports(*files)
    assert [(r["errors"], r["warnings"]) for r in reports] == [(0, 0)] * 3, reports


def test_three_js_plays_jaw_open_and_turns_a_bone(characters):
    crowd, out = characters
    report = node_json("pose-rigged.mjs", member_file(out, crowd, 0, "glb"), "jaw", "15", "jawOpen")
    assert set(report["parts"]) == PARTS
    assert report["morphTargets"][:52] == list(ARKIT_SHAPES)
    assert report["morphMove"]["crowdface_teeth"] > 0.01 and report["morphMove"]["crowdface_eye"] == 0
    assert report["restError"] < 1e-6 and report["maxFeet"] < 1e-6
    assert report["maxMove"] > 0.005 and report["moved"] > 100  # the jaw bone opens the mouth


def test_blender_imports_shape_keys_materials_and_opens_the_jaw(characters):
    """Blender 5.0 headless: the 52 ARKit shape keys and every measure morph, the five
    materials, and both the jaw bone and the jawOpen key moving the lower teeth."""
    crowd, out = characters
    report = blender_json("blender_inspect.py", member_file(out, crowd, 0, "glb"))
    assert report["shape_keys"][:52] == list(ARKIT_SHAPES)
    assert len([k for k in report["shape_keys"] if k.startswith(MORPH_PREFIX)]) == len(crowd.measurement_ids)
    assert set(report["materials"]) == PARTS
    assert report["jaw_open_key_m"]["crowdface_teeth"] > 0.01 and report["jaw_open_key_m"]["crowdface_eye"] < 1e-6
    assert report["jaw_bone_m"]["crowdface_teeth"] > 0.002 and report["feet_move_m"] < 1e-6


def _boundary_edges(triangles: np.ndarray) -> int:
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts == 1).sum())


def test_levels_of_detail_keep_the_rig_the_morphs_and_a_closed_surface(characters):
    """<id>_lod1.glb and _lod2.glb: about 30 % and 10 % of the full mesh's triangles, each part
    simplified; the same skin and morph targets; every vertex where the full level has it; no
    hole opened (no more boundary edges, counted over the base mesh's vertices, than the full)."""
    crowd, out = characters
    full_gltf, full_blob = read_glb(member_file(out, crowd, 0, "glb").read_bytes())
    full_pos = glb_accessor(full_gltf, full_blob, full_gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"])
    full_tris = sum(full_gltf["accessors"][p["indices"]]["count"] for p in full_gltf["meshes"][0]["primitives"]) // 3
    from crowdface.exchange.topology import LOD_RATIOS, lod_topology
    levels = [lod_topology(crowd.engine, False, level) for level in range(3)]
    base_of = [lv.vertices[lv.gl_source] for lv in levels]
    full_boundary = _boundary_edges(base_of[0][levels[0].gl_indices.reshape(-1, 3)])
    for level in (1, 2):
        gltf, blob = read_glb((out / "meshes" / f"{crowd.ids[0]}_lod{level}.glb").read_bytes())
        mesh = gltf["meshes"][0]
        tris = sum(gltf["accessors"][p["indices"]]["count"] for p in mesh["primitives"]) // 3
        assert tris == pytest.approx(LOD_RATIOS[level] * full_tris, rel=0.03)
        assert {gltf["materials"][p["material"]]["name"] for p in mesh["primitives"]} == PARTS
        assert mesh["extras"]["targetNames"] == full_gltf["meshes"][0]["extras"]["targetNames"]
        assert len(gltf["skins"][0]["joints"]) == len(full_gltf["skins"][0]["joints"])
        pos = glb_accessor(gltf, blob, mesh["primitives"][0]["attributes"]["POSITION"])
        # Each LOD vertex is one of the full level's: the same base vertex with the same UV.
        full_index = {(int(v), *np.round(uv, 6)): k for k, (v, uv) in enumerate(zip(base_of[0], levels[0].gl_uv))}
        same = [full_index[(int(v), *np.round(uv, 6))] for v, uv in zip(base_of[level], levels[level].gl_uv)]
        assert len(pos) < len(full_pos)
        np.testing.assert_array_equal(pos, full_pos[same])
        assert _boundary_edges(base_of[level][levels[level].gl_indices.reshape(-1, 3)]) <= full_boundary


@pytest.fixture(scope="module")
def usd_crowd(tmp_path_factory):
    out = tmp_path_factory.mktemp("usd") / "crowd"
    spec = CrowdSpec(name="u", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=8)
    crowd, _ = generate_crowd(spec, out, formats=["usd"], gallery=False, contact_sheet=False, rig="default",
                              morphs=["arkit"])
    return crowd, out


def test_usd_members_pass_the_validators_and_skin_to_their_rest_pose(usd_crowd):
    """Every UsdValidation validator on the crowd layer (members composed in): no errors.
    UsdSkel skins each member to its own points at rest; 52 blend shapes, 5 bound parts."""
    from pxr import Usd, UsdGeom, UsdSkel, UsdValidation

    crowd, out = usd_crowd
    stage = Usd.Stage.Open(str(out / "crowd.usda"))
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert [e.GetMessage() for e in errors] == []
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    members = stage.GetPrimAtPath("/Crowd").GetChildren()
    assert [m.GetName() for m in members] == list(crowd.ids)
    assert all(m.GetTypeName() == "SkelRoot" and m.HasAuthoredReferences() for m in members)
    cache = UsdSkel.Cache()
    for member in members:
        root = UsdSkel.Root(member)
        cache.Populate(root, Usd.PrimDefaultPredicate)
        mesh = UsdGeom.Mesh(member.GetChild("Body"))
        skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(member.GetChild("Skeleton")))
        skinning = cache.GetSkinningQuery(mesh.GetPrim())
        points = mesh.GetPointsAttr().Get()
        rest = np.array(points)
        transforms = skel_query.ComputeSkinningTransforms(Usd.TimeCode.Default())
        assert skinning.ComputeSkinnedPoints(transforms, points, Usd.TimeCode.Default())
        assert np.abs(np.array(points) - rest).max() < 1e-5  # metres
        assert len(skel_query.GetJointOrder()) == 163
        binding = UsdSkel.BindingAPI(mesh.GetPrim())
        assert list(binding.GetBlendShapesAttr().Get()) == list(ARKIT_SHAPES)
        subsets = UsdGeom.Subset.GetAllGeomSubsets(mesh)
        assert sorted(s.GetPrim().GetName() for s in subsets) == sorted(p.removeprefix("crowdface_") for p in PARTS)
        assert rest[:, 1].min() == pytest.approx(0.0, abs=1e-6)  # the floor on y = 0, as in the GLB


def test_blender_imports_a_usd_member_with_its_armature_and_shape_keys(usd_crowd):
    crowd, out = usd_crowd
    report = blender_json("blender_inspect.py", out / "meshes" / f"{crowd.ids[0]}.usdc")
    assert report["armatures"] == 1 and report["bones"] == 163
    assert report["shape_keys"] == list(ARKIT_SHAPES)
    assert set(report["materials"]) == PARTS
    assert report["rest_error_m"] < 1e-5
    assert report["jaw_open_key_m"]["crowdface_teeth"] > 0.01 and report["jaw_bone_m"]["crowdface_teeth"] > 0.002


def test_fbx_is_converted_by_blender_with_rig_and_shape_keys(tmp_path):
    python = blender_python()
    spec = CrowdSpec(name="f", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=2)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CROWDFACE_BLENDER_PYTHON", python)
        crowd, _ = generate_crowd(spec, tmp_path / "f", formats=["fbx"], gallery=False, contact_sheet=False)
    fbx = tmp_path / "f" / "meshes" / f"{crowd.ids[0]}.fbx"
    assert fbx.read_bytes()[:18] == b"Kaydara FBX Binary"
    report = blender_json("blender_inspect.py", fbx)
    assert report["armatures"] == 1 and report["bones"] == 56
    assert report["shape_keys"] == list(ARKIT_SHAPES)
    assert report["rest_error_m"] < 1e-4 and 1.5 < report["height_m"] < 1.9  # metres, as exported


def test_fbx_without_blender_names_the_extra_and_writes_nothing(tmp_path, monkeypatch):
    import crowdface.exchange.fbx as fbx

    monkeypatch.delenv("CROWDFACE_BLENDER_PYTHON", raising=False)
    monkeypatch.setattr(fbx.importlib.util, "find_spec", lambda name: None)
    spec = CrowdSpec(name="f", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=2)
    with pytest.raises(CrowdfaceError, match=r"crowdface\[blender\]"):
        generate_crowd(spec, tmp_path / "f", formats=["glb", "fbx"])
    assert not (tmp_path / "f").exists()


def test_blender_renders_a_member_with_an_expression(characters, tmp_path):
    """scripts/render_member.py (the README's picture) in Blender's Cycles: the face fills the
    frame, and a smile renders differently from the neutral face."""
    from PIL import Image

    crowd, out = characters
    script = Path(__file__).resolve().parents[1] / "scripts" / "render_member.py"
    images = {}
    for label, keys in (("neutral", ["jawOpen=0"]), ("smile", ["mouthSmileLeft=1", "mouthSmileRight=1"])):
        path = tmp_path / f"{label}.png"
        proc = subprocess.run([blender_python(), str(script), str(member_file(out, crowd, 0, "glb")), str(path),
                               "96", "4", *keys], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        images[label] = np.asarray(Image.open(path).convert("RGB"), float)
    background = images["neutral"][0, 0]
    face = np.abs(images["neutral"] - background).sum(axis=2) > 30
    assert face.mean() > 0.2
    assert np.abs(images["smile"] - images["neutral"]).sum(axis=2).max() > 60


def test_a_look_ignores_crowd_size_rerolls_and_other_members():
    """A member's colours are a function of (seed, index, population) and the palette alone:
    the same in a crowd of 3 and of 300, after a re-roll of its face, and apart from the
    measurement streams whatever the re-roll count."""
    from crowdface.anthropometry.streams import member_rng

    small = sample_crowd_spec(3)
    large = sample_crowd_spec(300)
    assert [small.look(i) for i in range(3)] == [large.look(i) for i in range(3)]
    palette = Palette()
    look = member_look(palette, 11, 2, "3dfn-eur")
    for rerolls in range(12):  # the thesis sampler's streams after re-rolls: 1 + rerolls
        rng = member_rng(11, 2, 1 + rerolls)
        assert rng.integers(2**63) != np.random.Generator(np.random.PCG64(np.random.SeedSequence(
            [11, 2, 0x4C4F4F4B, 0x4C4F4F4B]))).integers(2**63)
    assert look == member_look(palette, 11, 2, "3dfn-eur")


def sample_crowd_spec(size: int):
    from crowdface.pipeline import sample_crowd
    return sample_crowd(CrowdSpec(name="l", size=size, female_percent=50, mix={"3dfn-eur": 60, "ansur2-black": 40},
                                  seed=5))


def test_re_exports_keep_the_rig_morphs_and_levels_of_the_last_export(usd_crowd, tmp_path):
    """A USD-only export records its rig; a member import or a studio export then writes the
    same rig, morphs, levels and gallery level again."""
    crowd, _ = usd_crowd
    assert crowd.exports.rig == "default" and crowd.exports.morphs == ("arkit",)
    assert crowd.exports.options() == {"gallery_encoding": "plain", "gallery_lod": 0, "rig": "default",
                                       "morphs": ["arkit"], "gallery_clusters": 1000}
    spec = CrowdSpec(name="g", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    again, _ = generate_crowd(spec, tmp_path / "g", formats=["glb"], contact_sheet=False, lods=2, gallery_lod=2,
                              morphs=["none"], gallery_encoding="quantized")
    loaded = type(again).load(tmp_path / "g" / "crowd.json")
    assert loaded.exports.options() == {"gallery_encoding": "quantized", "gallery_lod": 2, "rig": "game_engine",
                                        "morphs": ["none"], "lods": 2, "gallery_clusters": 1000}
    gallery, _ = read_glb((tmp_path / "g" / "gallery.glb").read_bytes())
    from crowdface.exchange.topology import lod_topology
    low = lod_topology(again.engine, True, 2)
    assert gallery["accessors"][gallery["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["count"] == \
        len(low.gl_source)


@pytest.mark.parametrize("options, message", [
    ({"lods": 4}, "--lods must be 1 to 3"),
    ({"lods": 0}, "--lods must be 1 to 3"),
    ({"gallery_lod": 3}, "--gallery-lod must be 0 to 2"),
])
def test_bad_levels_of_detail_are_refused_and_nothing_is_written(tmp_path, options, message):
    spec = CrowdSpec(name="b", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    with pytest.raises(CrowdfaceError, match=message):
        generate_crowd(spec, tmp_path / "b", **options)
    assert not (tmp_path / "b").exists()


def test_a_bad_palette_file_names_the_option(tmp_path):
    from crowdface.cli import read_palette

    bad = tmp_path / "p.json"
    bad.write_text("{not json")
    with pytest.raises(CrowdfaceError, match="--palette: .* is not a JSON file"):
        read_palette(bad)
    bad.write_text('{"skin": ["#zzzzzz"]}')
    with pytest.raises(CrowdfaceError, match=r"--palette\.skin must be"):
        read_palette(bad)
    with pytest.raises(CrowdfaceError, match="--palette: cannot read"):
        read_palette(tmp_path / "missing.json")


def test_a_base_mesh_without_parts_exports_one_skin_and_no_iris(tmp_path):
    """A landmark file that names no parts: every kept group is skin, one primitive, no eye
    texture written, the eyeballs keep the mesh's own UVs; an 'eye' part that is not a rigid
    eyeball is refused by name."""
    from crowdface.data import DEFAULT_LANDMARK_FILE
    from crowdface.geometry.basemesh import default_mesh_path, read_landmark_file

    doc = json.loads(DEFAULT_LANDMARK_FILE.read_text())
    doc.pop("parts")
    doc.pop("base_measurements_mm")
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(doc))
    spec = CrowdSpec(name="p", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=3)
    crowd, _ = generate_crowd(spec, tmp_path / "p", formats=["obj", "glb"], gallery=False, contact_sheet=False,
                              mesh_path=default_mesh_path(), landmark_path=plain, rig="none", morphs=["none"],
                              lods=1)
    gltf, _ = read_glb((tmp_path / "p" / "meshes" / f"{crowd.ids[0]}.glb").read_bytes())
    assert [m["name"] for m in gltf["materials"]] == ["crowdface_skin"] and "images" not in gltf
    assert not list((tmp_path / "p" / "meshes").glob("eye_*.png"))
    doc["parts"] = {"eye": ["helper-upper-teeth"]}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(CrowdfaceError, match="'eye' part .* helper-upper-teeth are not in rigid_groups"):
        read_landmark_file(bad)
