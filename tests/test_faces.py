import json

import numpy as np
import pytest

from crowdface.geometry.basemesh import load_base_mesh
from crowdface.errors import CrowdfaceError
from crowdface.exchange.gltf import glb_accessor, read_glb
from crowdface.geometry.engine import SolverWeights, face_engine
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.geometry.objfile import read_obj

from conftest import write_obj

MSET = load_measurement_set()
NONE = np.zeros(len(MSET), bool)


@pytest.fixture(scope="module")
def engine():
    return face_engine()


def plausible_faces(engine, n, seed):
    """Landmark sets of real-looking faces: the base scaled per axis plus smooth bumps (mm)."""
    rng = np.random.default_rng(seed)
    X0 = engine.base_landmarks
    centre = X0.mean(0)
    X = centre + (X0 - centre) * (1 + 0.05 * rng.standard_normal((n, 1, 3)))
    for _ in range(4):
        at = X0[rng.integers(len(X0), size=n)]
        weight = np.exp(-np.linalg.norm(X0[None] - at[:, None], axis=-1) ** 2 / (2 * 25.0**2))[..., None]
        X = X + rng.normal(0, 2.0, (n, 1, 3)) * weight
    X[:, MSET.midline, 0] = 0.0
    return X


def test_rig_is_identity_on_the_base(engine):
    V = engine.deform(engine.base_landmarks[None])[0]
    assert np.abs(V - engine.base.positions).max() < 1e-9


def test_joint_solver_meets_a_self_consistent_request(engine):
    truth = plausible_faces(engine, 60, seed=3)
    request = MSET.measure(truth)
    sd = 0.05 * MSET.measure(engine.base_landmarks)
    X = engine.solve(request, SolverWeights(sd, NONE, NONE))
    V = engine.deform(X)
    achieved = engine.measure_meshes(V)  # re-measured on the meshes through the landmark file
    # The pupils sit on the eyeballs, which follow their sockets: their measures are checked below.
    skin = [k for k, m in enumerate(MSET.measurements) if "p_l" not in m.landmarks and "p_r" not in m.landmarks]
    err = np.abs(achieved - request)[:, skin]
    assert err.mean() < 0.1 and err.max() < 0.5
    pupil = np.abs(achieved - request)[:, [k for k in range(len(MSET)) if k not in skin]]
    assert pupil.mean() < 1.5
    assert np.abs(X[:, MSET.midline, 0]).max() == 0.0  # midline landmarks stay on the plane of symmetry


def test_landmarks_land_exactly_and_stay_on_the_surface(engine):
    X = plausible_faces(engine, 8, seed=4)
    V = engine.deform(X)
    # Every measured skin landmark; the pupils ride on the eyeballs, which follow their sockets.
    used = [k for k, lid in enumerate(MSET.landmark_ids) if lid in MSET.used_landmarks and lid not in ("p_l", "p_r")]
    assert len(used) == 59
    assert np.abs(engine.landmarks_on(V)[:, used] - X[:, used]).max() < 1e-6


def test_thesis_solver_applies_its_rules_in_order(engine):
    truth = plausible_faces(engine, 10, seed=5)
    request = MSET.measure(truth)
    X = engine.solve(request, SolverWeights(np.ones(len(MSET)), NONE, NONE), mode="thesis")
    assert np.abs(X[:, MSET.midline, 0]).max() < 1e-9
    # A rule sets its measurement exactly; only a later rule that moves one of its landmarks
    # can undo that. So every rule whose landmarks no later rule moves is met exactly.
    def movers(m):
        if m.centre:
            return {m.a, m.b}
        return {"a": {m.a}, "b": {m.b}, "both": {m.a, m.b}}[m.thesis_moves]
    later: set[str] = set()
    final = []
    for k in reversed(range(len(MSET))):
        m = MSET.measurements[k]
        if not ({m.a, m.b} & later):
            final.append(k)
        later |= movers(m)
    assert len(final) >= 10
    achieved = MSET.measure(X)
    np.testing.assert_allclose(achieved[:, final], request[:, final], atol=1e-6)
    # ... and the others are left where later rules put them: the thesis mode is not exact.
    overridden = [k for k in range(len(MSET)) if k not in final]
    assert np.abs(achieved[:, overridden] - request[:, overridden]).max() > 0.1


def test_body_below_the_neck_is_unchanged_and_eyes_move_rigidly(engine):
    X = plausible_faces(engine, 6, seed=6)
    V = engine.deform(X)
    base = engine.base
    below = base.positions[:, 1] < engine.rig.base_positions[engine.head_vertices, 1].min()
    assert below.sum() > 5000
    assert np.abs(V[:, below] - base.positions[below]).max() == 0.0
    for part, verts in base.rigid_parts.items():
        shift = V[:, verts] - base.positions[verts]
        assert np.abs(shift - shift[:, :1]).max() < 1e-9  # a pure translation
        side = "l" if "-l-" in part else "r"
        pupil = MSET.landmark_index[f"p_{side}"]  # the globe follows its pupil and keeps its size
        np.testing.assert_allclose(shift[:, 0], X[:, pupil] - engine.base_landmarks[pupil], atol=1e-9)


def test_every_eyeball_is_adult_sized(small_crowd, engine):
    """The landmark file's globe size (an adult's, Bekerman et al. 2014) on the base and in
    every exported member, whatever its face; the base's lids rest on the refitted globes."""
    from crowdface.geometry.basemesh import read_landmark_file
    from crowdface.geometry.eyes import penetration_mm

    size = np.array(read_landmark_file(engine.base.landmark_file)["globe_mm"])
    np.testing.assert_allclose(size, [24.2, 23.7, 23.4])
    out, doc = small_crowd
    meshes = [engine.base.positions] + [read_obj(out / "meshes" / f"{m}.obj").positions for m in doc.ids]
    for V in meshes:
        for verts in engine.base.rigid_parts.values():
            np.testing.assert_allclose(np.ptp(V[verts], axis=0), size, atol=1e-3)
    assert penetration_mm(engine.base.positions[None], engine.eyeballs)[0] == 0.0


def test_eyes_stay_inside_their_lids(small_crowd, engine):
    out, doc = small_crowd
    for member_id in doc.ids:
        V = read_obj(out / "meshes" / f"{member_id}.obj").positions
        lm = engine.landmarks_on(V[None])[0]
        at = MSET.landmark_index
        for s in "lr":
            p, en, ex = lm[at[f"p_{s}"]], lm[at[f"en_{s}"]], lm[at[f"ex_{s}"]]
            ps, pi = lm[at[f"ps_{s}"]], lm[at[f"pi_{s}"]]
            assert min(en[0], ex[0]) < p[0] < max(en[0], ex[0])
            assert pi[1] < p[1] < ps[1]


def test_exports_share_topology_and_remeasure(small_crowd, engine):
    out, doc = small_crowd
    base = engine.base
    first = None
    for i, member_id in enumerate(doc.ids):
        obj = read_obj(out / "meshes" / f"{member_id}.obj")
        assert not np.isnan(obj.positions).any()
        assert len(obj.faces) == len(base.faces)
        if first is None:
            first = obj
        else:
            assert all(np.array_equal(a, b) for a, b in zip(obj.faces, first.faces))
            assert np.array_equal(obj.uvs, first.uvs)
        # Re-measure the exported OBJ (mm) with the exported landmark file: equals crowd.json.
        landmarks = json.loads((out / doc.exports.files["obj"].landmark_file).read_text())["landmarks"]
        pos = np.array([obj.positions[landmarks[lid]["vertex"]] if "vertex" in landmarks[lid] else
                        (obj.positions[landmarks[lid]["vertices"]] * np.array(landmarks[lid]["weights"])[:, None]).sum(0)
                        for lid in MSET.landmark_ids])
        assert np.abs(doc.mset_of(i).measure(pos) - doc.achieved[i]).max() < 1e-3
    # The base's UVs, then the eyeballs' own (one per eyeball vertex, for the iris texture).
    assert np.array_equal(first.uvs[:len(base.uvs)], base.uvs)
    assert len(first.uvs) == len(base.uvs) + sum(len(g) for g in base.rigid_parts.values())
    # A member is its landmarks: what it requests is what its exported mesh measures.
    error = np.abs(doc.achieved - doc.requested)
    assert error.mean() < 0.01 and error.max() < 0.05


def test_glb_is_metres_and_gallery_shares_buffers(small_crowd):
    out, doc = small_crowd
    gltf, blob = read_glb((out / "meshes" / f"{doc.ids[0]}.glb").read_bytes())
    pos = glb_accessor(gltf, blob, gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"])
    assert pos[:, 1].min() == pytest.approx(0.0, abs=1e-6)  # feet on the ground, Y up
    assert 1.55 < pos[:, 1].max() < 1.8  # a 1.67 m body, in metres
    gallery, gblob = read_glb((out / "gallery.glb").read_bytes())
    prims = [m["primitives"][0] for m in gallery["meshes"]]
    assert len(prims) == len(doc)
    assert len({p["indices"] for p in prims}) == 1  # the skin's, shared by every bust
    assert len({p["attributes"]["TEXCOORD_0"] for p in prims}) == 1
    assert len({p["attributes"]["POSITION"] for p in prims}) == len(prims)
    # Plain by default (float32, no extension): the node's translation only places the bust.
    assert "extensionsRequired" not in gallery and "scale" not in gallery["nodes"][0]
    node = gallery["nodes"][0]
    q = glb_accessor(gallery, gblob, prims[0]["attributes"]["POSITION"])
    restored = q + np.array(node["translation"])
    single = glb_accessor(gltf, blob, gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"])
    assert restored[:, 1].min() > 1.3  # busts stand at head height
    # ... where the member's face put its head: its body's ride (up for the tall) taken off.
    body = doc.meshes(0, 1)
    ride_m = float((body - doc.head_frame(body, 0))[0, 0, 1]) / 1000.0
    assert abs(restored[:, 1].max() - (single[:, 1].max() - ride_m)) < 1e-5


def test_crowd_records_what_its_meshes_measure(small_crowd):
    import csv

    from PIL import Image

    out, crowd = small_crowd
    rows = list(csv.DictReader((out / "measurements.csv").open()))
    assert [r["id"] for r in rows] == list(crowd.ids)
    for row, requested, achieved in zip(rows, crowd.requested, crowd.achieved):
        assert np.allclose([float(row[f"{mid}_mm"]) for mid in MSET.ids], requested, atol=5e-4)
        assert np.allclose([float(row[f"{mid}_achieved_mm"]) for mid in MSET.ids], achieved, atol=5e-4)
    residual = np.abs(crowd.achieved - crowd.requested)
    assert crowd.exports.mean_abs_error_mm == pytest.approx(residual.mean(), abs=1e-4)
    assert residual.mean() < 1.5  # sampled requests conflict a little; see the README
    # The contact sheet: 12 members in a 4-column grid of front + profile tiles, each tile with a face on it.
    sheet = np.asarray(Image.open(out / "contact_sheet.png").convert("L"), dtype=float)
    tile_h, tile_w = sheet.shape[0] // 3, sheet.shape[1] // 4
    for k in range(len(crowd)):
        r, c = divmod(k, 4)
        tile = sheet[r * tile_h + 18:(r + 1) * tile_h, c * tile_w:(c + 1) * tile_w]
        assert (tile < 200).mean() > 0.1, k  # shaded skin, not the light background


def test_same_seed_gives_identical_meshes(tmp_path):
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    for name in ("a", "b"):
        generate_crowd(CrowdSpec(name=name, size=3, female_percent=50, mix={"3dfn-eur": 100}, seed=21),
                       tmp_path / name, formats=["glb"], gallery=False, contact_sheet=False)
    for k in range(1, 4):
        assert (tmp_path / "a" / "meshes" / f"crowd_000{k}.glb").read_bytes() == \
            (tmp_path / "b" / "meshes" / f"crowd_000{k}.glb").read_bytes()
    assert not list((tmp_path / "a" / "meshes").glob("*.obj"))  # only the formats asked for


def test_head_only_export_remeasures_with_its_own_landmark_file(tmp_path, engine):
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    generate_crowd(CrowdSpec(name="h", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=5), tmp_path / "h",
                   formats=["obj"], gallery=False, contact_sheet=False, head_only=True)
    doc = json.loads((tmp_path / "h" / "crowd.json").read_text())
    assert doc["faces"]["head_only"] is True and doc["faces"]["region"] == "head only"
    obj = read_obj(tmp_path / "h" / "meshes" / "crowd_0001.obj")
    assert len(obj.positions) < 0.6 * len(engine.base.positions)
    assert obj.positions[:, 1].min() > engine.base.positions[:, 1].min() + 1000  # no legs in a head
    landmarks = json.loads((tmp_path / "h" / doc["faces"]["files"]["obj"]["landmark_file"]).read_text())["landmarks"]
    pos = np.array([obj.positions[landmarks[lid]["vertex"]] if "vertex" in landmarks[lid] else
                    (obj.positions[landmarks[lid]["vertices"]] * np.array(landmarks[lid]["weights"])[:, None]).sum(0)
                    for lid in MSET.landmark_ids])
    achieved = dict(zip(doc["measurement_set"]["ids"], doc["members"][0]["achieved_mm"]))
    key = f'{doc["members"][0]["population"]}/{doc["members"][0]["sex"]}'
    as_measured = MSET.with_definitions(tuple(doc["norms"][key]["definition"]))  # the member's own definitions
    assert np.abs(as_measured.measure(pos) - np.array([achieved[mid] for mid in MSET.ids])).max() < 1e-3


def test_a_custom_base_mesh_works_and_a_broken_pair_is_refused(tmp_path, engine):
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    base = engine.base
    # A user's own pair: the default mesh in centimetres, moved up 5 cm; its landmark file says so.
    obj = read_obj(base.mesh_file)
    mesh = tmp_path / "my_head.obj"
    write_obj(mesh, obj, obj.positions * 10.0 + np.array([0.0, 5.0, 0.0]))
    doc = json.loads(base.landmark_file.read_text())
    doc["mesh_unit_mm"] = 10.0
    doc.pop("base_measurements_mm")
    landmarks = tmp_path / "my_head_landmarks.json"
    landmarks.write_text(json.dumps(doc))
    generate_crowd(CrowdSpec(name="c", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=1), tmp_path / "c",
                   formats=["obj"], gallery=False, contact_sheet=False, mesh_path=mesh, landmark_path=landmarks)
    custom = json.loads((tmp_path / "c" / "crowd.json").read_text())
    # The pair travels with the crowd, named relative to it: the folder can move to another machine.
    assert custom["base_mesh"]["landmark_file"] == "base_mesh/my_head_landmarks.json"
    assert (tmp_path / "c" / custom["base_mesh"]["mesh_file"]).read_bytes() == mesh.read_bytes()
    assert custom["faces"]["accuracy_mm"]["mean_abs"] < 1.5
    default = face_engine().base.positions
    assert np.abs(load_base_mesh(mesh, landmarks).positions - (default + [0.0, 50.0, 0.0])).max() < 1e-3
    broken = dict(doc)
    broken["landmarks"] = dict(doc["landmarks"])
    broken["landmarks"]["en_l"] = {"vertex": 10 ** 7}
    bad = tmp_path / "broken.json"
    bad.write_text(json.dumps(broken))
    with pytest.raises(CrowdfaceError, match="en_l"):
        load_base_mesh(mesh, bad)
    bad.write_text("{}")
    with pytest.raises(CrowdfaceError, match="format"):
        load_base_mesh(mesh, bad)
    (tmp_path / "junk.obj").write_text("v 1 2\n")
    with pytest.raises(CrowdfaceError, match="junk.obj"):
        load_base_mesh(tmp_path / "junk.obj", landmarks)


def test_every_population_mean_face_deforms_without_folds(engine):
    """Each population model's mean configuration, deformed: no fold, no lid in an eyeball."""
    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import cached_landmark_model
    from crowdface.geometry.basemesh import base_values
    from crowdface.geometry.eyes import penetration_mm

    pops, base = load_populations(), base_values(None, None, load_measurement_set())
    structure = engine.landmark_structure
    for pop in pops.values():
        for sex in pop.sexes:
            model, _report = cached_landmark_model(pop, sex, base, MSET, pops, structure, 3.0)
            V = engine.deform(structure.configuration(model.mean_q[None]))
            assert not engine.flipped(V).any(), (pop.id, sex)
            assert penetration_mm(V, engine.eyeballs).max() == 0.0
            assert not np.isnan(V).any()


def test_exported_members_have_no_folds_and_open_eyes(small_crowd, engine):
    from crowdface.geometry.eyes import penetration_mm

    out, doc = small_crowd
    meshes = np.array([read_obj(out / "meshes" / f"{member_id}.obj").positions for member_id in doc.ids])
    # Judged against each member's body with the base face: what the face rig did.
    assert not engine.flipped(meshes, doc.rest_meshes(0, len(doc))).any()
    assert penetration_mm(meshes, engine.eyeballs).max() == 0.0


def test_members_to_3_sd_of_every_population_do_not_fold(engine):
    """360 members drawn to +/- 3 SD, 20 from each shipped population and sex: no flipped
    triangle, no lid inside an eyeball, every fissure open."""
    from crowdface.crowd import CrowdSpec
    from crowdface.geometry.eyes import penetration_mm
    from crowdface.pipeline import sample_crowd
    from crowdface.anthropometry.populations import load_populations

    pops = load_populations()
    for pop_id, pop in pops.items():
        female = {"female": 100.0, "male": 0.0}
        for sex in pop.sexes:
            crowd = sample_crowd(CrowdSpec(name="folds", size=20, female_percent=female[sex], mix={pop_id: 100},
                                           seed=31, truncate_sd=3.0))
            for start, meshes in crowd.mesh_batches():
                assert not engine.flipped(meshes, crowd.rest_meshes(start, start + len(meshes))).any(), (pop_id, sex)
                assert penetration_mm(meshes, engine.eyeballs).max() == 0.0, (pop_id, sex)
            k = MSET.ids.index("ps-pi_l")
            assert crowd.requested[:, k].min() > 0.5 * crowd.norms_of(0).mean[k], (pop_id, sex)
