"""The typed crowd: its file format, the format-1 migration, read-only reads, and a custom
base mesh carried through generate, report, studio and edit."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from crowdface import edit
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.crowd import CROWD_FORMAT, BaseMeshRef, Crowd, CrowdSpec
from crowdface.errors import CrowdfaceError
from crowdface.exchange.topology import bust_topology
from crowdface.geometry.objfile import read_obj
from crowdface.geometry.engine import face_engine
from crowdface.pipeline import generate_crowd
from crowdface.report.analysis import build_report
from crowdface.studio.app import create_app

from conftest import write_obj

FIXTURES = Path(__file__).parent / "fixtures"
MSET = load_measurement_set()


def test_format_1_crowds_load_through_the_migration(tmp_path):
    legacy_dir = tmp_path / "legacy"
    shutil.copytree(FIXTURES / "crowd_format_1", legacy_dir)
    legacy = json.loads((legacy_dir / "crowd.json").read_text())
    assert legacy["format"] == "crowdface-crowd/1"
    crowd = Crowd.load(legacy_dir)
    kept = [mid for mid in MSET.ids if mid in legacy["members"][0]["measurements"]]
    assert "tr-g" in MSET.ids and "tr-g" not in kept  # measurements added since are filled in
    for i, member in enumerate(legacy["members"]):
        assert crowd.ids[i] == member["id"] and crowd.sexes[i] == member["sex"]
        for mid in kept:
            k = MSET.ids.index(mid)
            assert crowd.sampled[i, k] == member["measurements"][mid]["sampled"]
            assert crowd.requested[i, k] == member["measurements"][mid]["requested"]
    # The migrated crowd's faces are solved from its requests (today's definitions): close to
    # what the old release measured, and its meshes are to be exported again.
    assert np.isnan(crowd.achieved).all() and crowd.exports is None
    old = np.array([[m["measurements"][mid]["achieved"] for mid in kept] for m in legacy["members"]])
    solved = np.array([crowd.geometry(i).achieved for i in range(len(crowd))])[:, [MSET.ids.index(mid) for mid in kept]]
    assert np.median(np.abs(solved - old)) < 0.5
    assert np.isfinite(crowd.requested).all() and (crowd.requested > 0).all()
    assert crowd.faces.solver == "joint" and not crowd.faces.head_only and crowd.base_mesh.default
    # Saved again, it is the current format, with no path of this machine in it.
    crowd.save(legacy_dir)
    text = (legacy_dir / "crowd.json").read_text()
    assert json.loads(text)["format"] == CROWD_FORMAT and "/tmp/" not in text and str(tmp_path) not in text
    again = Crowd.load(legacy_dir)
    for name in ("landmarks", "sampled", "requested"):
        assert np.array_equal(getattr(again, name), getattr(crowd, name))
    assert again.norms.keys() == crowd.norms.keys()
    # The first release's crowds can be re-rolled: the same population files, the same norms.
    rerolled = edit.reroll_member(again, again.ids[0], locked=["en-en"])
    assert rerolled.rerolls[0] == 1 and rerolled.requested[0, MSET.ids.index("en-en")] == again.requested[0, MSET.ids.index("en-en")]
    assert not np.array_equal(rerolled.requested[0], again.requested[0])


def test_reads_are_read_only_and_edits_return_a_new_crowd(small_crowd):
    _out, crowd = small_crowd
    with pytest.raises(ValueError):
        crowd.requested[0, 0] = 1.0
    before = np.array(crowd.requested)
    view = edit.member_view(crowd, crowd.ids[0])
    assert np.array_equal(crowd.requested, before)
    k = MSET.ids.index("ch-ch")
    edited = edit.set_requested(crowd, crowd.ids[0], {"ch-ch": view["measurements"][k]["requested"] + 3.0})
    assert np.array_equal(crowd.requested, before)  # the original is untouched
    assert edited.requested[0, k] == pytest.approx(before[0, k] + 3.0)
    assert np.array_equal(edited.requested[1:], before[1:])
    assert edited.achieved[0, k] > crowd.achieved[0, k] + 2.0  # re-measured on the new mesh


@pytest.mark.parametrize("damage, message", [
    (lambda d: d["members"][1].__setitem__("requested_mm", [float("nan")] * len(MSET.ids)), "crowd_0002"),
    (lambda d: d["members"][0].__setitem__("sex", "robot"), "robot"),
    (lambda d: d["measurement_set"].__setitem__("ids", d["measurement_set"]["ids"][:-1]), "measurement set"),
    (lambda d: d.pop("norms"), "norms"),
    (lambda d: d.__setitem__("format", "crowdface-crowd/99"), "format"),
])
def test_damaged_crowd_files_are_refused_with_their_reason(small_crowd, tmp_path, damage, message):
    out, _crowd = small_crowd
    doc = json.loads((out / "crowd.json").read_text())
    damage(doc)
    (tmp_path / "crowd.json").write_text(json.dumps(doc))
    with pytest.raises(CrowdfaceError, match=message):
        Crowd.load(tmp_path)


def test_a_torn_mesh_measured_negative_still_loads(small_crowd, tmp_path):
    """Achieved values are measurements of a mesh: a torn face may measure negative along an
    axis, and the crowd must still load to be repaired (requests stay positive lengths)."""
    out, crowd = small_crowd
    doc = json.loads((out / "crowd.json").read_text())
    doc["members"][0]["achieved_mm"][0] = -3.5
    (tmp_path / "crowd.json").write_text(json.dumps(doc))
    assert Crowd.load(tmp_path).achieved[0, doc["measurement_set"]["ids"].index(MSET.ids[0])] == -3.5


@pytest.fixture(scope="module")
def permuted_pair(tmp_path_factory):
    """The default base mesh with its OBJ vertices in another order, and its landmark file renumbered."""
    folder = tmp_path_factory.mktemp("permuted")
    base = face_engine().base
    obj = read_obj(base.mesh_file)
    order = np.random.default_rng(5).permutation(len(obj.positions))  # new vertex j is old vertex order[j]
    new_of_old = np.empty_like(order)
    new_of_old[order] = np.arange(len(order))
    mesh = folder / "shuffled.obj"
    write_obj(mesh, obj, obj.positions[order], faces=[new_of_old[f] for f in obj.faces])
    doc = json.loads(base.landmark_file.read_text())
    for spec in doc["landmarks"].values():
        if "vertex" in spec:
            spec["vertex"] = int(new_of_old[spec["vertex"]])
        else:
            spec["vertices"] = [int(new_of_old[v]) for v in spec["vertices"]]
    doc.pop("base_measurements_mm")
    landmarks = folder / "shuffled_landmarks.json"
    landmarks.write_text(json.dumps(doc))
    return mesh, landmarks, order


def test_a_custom_base_mesh_is_used_by_generate_report_studio_and_edit(tmp_path, permuted_pair):
    mesh, landmarks, order = permuted_pair
    spec = CrowdSpec(name="custom", size=3, female_percent=50, mix={"3dfn-eur": 50, "ansur2-white": 50}, seed=13)
    custom, _ = generate_crowd(spec, tmp_path / "studio" / "custom", formats=["obj"], gallery=False,
                               contact_sheet=False, mesh_path=mesh, landmark_path=landmarks)
    # The same members on the default mesh, for comparison.
    default = replace(custom, base_mesh=BaseMeshRef())
    # generate: the same faces, vertex for vertex, in the custom mesh's own numbering.
    c_base, d_base = custom.engine.base, default.engine.base
    assert not np.array_equal(c_base.obj_vertex, d_base.obj_vertex)
    d_row = {int(v): k for k, v in enumerate(d_base.obj_vertex)}
    to_default = np.array([d_row[int(order[v])] for v in c_base.obj_vertex])  # custom kept -> default kept
    for i in range(len(custom)):
        np.testing.assert_allclose(custom.geometry(i).positions, default.geometry(i).positions[to_default], atol=1e-6)
    exported = read_obj(tmp_path / "studio" / "custom" / "meshes" / f"{custom.ids[0]}.obj").positions
    # Every format stands the base mesh's floor on y = 0 (crowd.json records the offset).
    floor = np.array([0.0, custom.exports.files["obj"].vertical_offset_mm, 0.0])
    np.testing.assert_allclose(exported, custom.geometry(0).positions + floor, atol=1e-3)
    # report: built on the crowd's own mesh (it would raise or disagree on the default mesh's vertex ids).
    loaded = Crowd.load(tmp_path / "studio" / "custom")
    assert loaded.base_values == custom.base_values  # to the bit: a re-roll draws from the same model
    assert loaded.engine.base.mesh_file != d_base.mesh_file
    report = build_report(loaded)
    report.pop("_arrays")
    assert np.mean([a["mean_abs_mm"] for a in report["accuracy"]]) == pytest.approx(
        np.abs(custom.achieved - custom.requested).mean(), abs=1e-3)
    # studio and edit: the page's bust is the custom mesh's, and a save re-measures on it.
    client = TestClient(create_app(tmp_path / "studio"), base_url="http://127.0.0.1")
    top = bust_topology(loaded.engine)
    assert client.get("/api/crowds/custom/topology").json()["vertex_count"] == len(top.vertices)
    shown = np.frombuffer(client.get(f"/api/crowds/custom/members/{custom.ids[1]}/mesh").content, np.float32)
    np.testing.assert_allclose(shown.reshape(-1, 3), custom.geometry(1).positions[top.vertices], atol=1e-3)
    k = MSET.ids.index("al-al")
    wider = float(custom.requested[1, k]) + 2.0
    view = client.put(f"/api/crowds/custom/members/{custom.ids[1]}", json={"values": {"al-al": wider}}).json()
    row = {r["id"]: r for r in view["measurements"]}["al-al"]
    assert row["requested"] == pytest.approx(wider) and row["achieved"] == pytest.approx(wider, abs=0.05)
    on_default = edit.set_requested(default, default.ids[1], {"al-al": wider})
    assert Crowd.load(tmp_path / "studio" / "custom").achieved[1, k] == pytest.approx(on_default.achieved[1, k], abs=1e-3)
    # The crowd folder is portable: moved elsewhere, it still finds its base mesh beside it.
    moved = tmp_path / "elsewhere" / "custom"
    shutil.copytree(tmp_path / "studio" / "custom", moved)
    shutil.rmtree(tmp_path / "studio" / "custom")
    far = Crowd.load(moved)
    assert far.engine.base.mesh_file.is_relative_to(moved.resolve())
    np.testing.assert_allclose(far.geometry(0).positions, custom.geometry(0).positions, atol=1e-6)
    # ... and refuses a base mesh that changed under it, rather than giving its members other faces.
    copied = moved / "base_mesh" / mesh.name
    copied.write_text(copied.read_text() + "# edited\n")
    with pytest.raises(CrowdfaceError, match="changed since the crowd was made"):
        Crowd.load(moved)


def test_measurements_csv_gives_three_decimals_and_leaves_what_no_mesh_measured_empty(small_crowd):
    import csv
    import io

    _out, crowd = small_crowd
    achieved, body = np.array(crowd.achieved), np.array(crowd.body_achieved)
    achieved[3, 5], body[7, 0], body[7, 2] = np.nan, np.inf, -np.inf
    text = io.StringIO()
    replace(crowd, achieved=achieved, body_achieved=body).write_measurements_csv(text)
    rows = list(csv.DictReader(io.StringIO(text.getvalue())))
    assert len(rows) == len(crowd)
    mid, (stature, chest) = crowd.measurement_ids[5], (f"{b}_achieved_mm" for b in ("stature", "chest_circumference"))
    assert rows[3][f"{mid}_achieved_mm"] == "" and rows[7][stature] == rows[7][chest] == ""
    assert rows[4][f"{mid}_achieved_mm"] == f"{achieved[4, 5]:.3f}"
    assert rows[7][f"{crowd.measurement_ids[0]}_mm"] == f"{crowd.requested[7, 0]:.3f}"
    assert rows[0]["id"] == crowd.ids[0] and rows[0]["age_years"] == f"{crowd.ages[0]:.0f}"


def test_stored_array_rounds_every_value_as_python_round_does():
    """stored_array is vectorised (a 100,000-member crowd has 50 million values); it must give
    the very doubles that round(value, STORED_DECIMALS) gives, as every earlier crowd was
    written: random values at every scale the crowd keeps, values a hair off a half, exact
    halves, negative zero's neighbours, integers, and non-finite values."""
    from crowdface.crowd import STORED_DECIMALS, stored_array

    rng = np.random.default_rng(7)
    values = np.concatenate([
        rng.normal(0, 1, 20000), rng.uniform(-3000, 3000, 20000), rng.uniform(0, 1e-3, 2000),
        (np.arange(-5000, 5000) + 0.5) / 10**STORED_DECIMALS,  # halves, as near as doubles come
        np.nextafter((np.arange(1, 3000) + 0.5) / 10**STORED_DECIMALS, np.inf),
        np.nextafter((np.arange(1, 3000) + 0.5) / 10**STORED_DECIMALS, -np.inf),
        [-0.00004, -0.00005, -0.00006, 0.0, -0.0, 1.0, 1234.0, 1e17, -1e17, np.inf, -np.inf, np.nan]])
    expected = np.array([round(float(v), STORED_DECIMALS) for v in values])
    got = stored_array(values.reshape(-1, 2)).ravel()
    same = (got == expected) | (np.isnan(got) & np.isnan(expected))
    assert same.all(), values[~same][:10]
    assert (np.signbit(got) == np.signbit(expected)).all()


def test_a_folder_lock_is_taken_again_by_its_own_thread_and_clears_killed_writers_leftovers(tmp_path):
    """A thread that holds a folder's lock may take it again (a load inside an edit finishes a
    killed run's swap, which locks the folder too); another process's writer waits on it. A
    writer's leftover files and staged folders (hidden, ending .tmp) go when the lock is taken."""
    import subprocess
    import sys
    import threading

    from crowdface.atomic import folder_lock

    folder = tmp_path / "crowd"
    (folder / ".crowdface-gallery-x1.tmp").mkdir(parents=True)
    (folder / ".crowdface-gallery-x1.tmp" / "gallery.glb").write_bytes(b"glTF")
    (folder / ".crowd.json.abc.tmp").write_text("{")
    (folder / "keep.tmp").write_text("not hidden: not a writer's")
    nested = threading.Event()

    def twice():
        with folder_lock(folder), folder_lock(folder):
            nested.set()

    thread = threading.Thread(target=twice, daemon=True)
    thread.start()
    thread.join(60)  # a guard against a hung suite: a second flock in one thread would wait for ever
    assert nested.is_set()
    assert sorted(p.name for p in folder.iterdir()) == [".crowdface.lock", "keep.tmp"]
    # The lock still keeps out another process while held here.
    with folder_lock(folder):
        probe = subprocess.run([sys.executable, "-c", "import fcntl, sys; f = open(sys.argv[1], 'a'); "
                                "fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)", str(folder / ".crowdface.lock")],
                               capture_output=True)
    assert probe.returncode != 0 and b"BlockingIOError" in probe.stderr
