"""`crowdface base-mesh prepare`: the default head's landmarks found again on a remeshed,
turned, rescaled and renumbered copy of itself, and clear errors for meshes without a head."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdface.cli import app
from crowdface.geometry.basemesh import load_base_mesh
from crowdface.geometry.register import prepare_landmarks

# The ground truth's cut: the head and neck down to this far under gnathion (further than the
# template's own 30 mm, so the two do not end at the same place).
CUT_BELOW_GN_MM = 45.0
KEEP_TRIANGLES = 0.5  # meshoptimizer simplifies the skin to half its triangles
SIMPLIFY_ERROR = 0.02  # relative to the mesh's extent: loose enough to reach half
CM = 10.0  # the target is written in centimetres
TURN_DEG = (25.0, -40.0, 10.0)  # a turn about x, y, z: no axis of the file is the head's own


def rotation(deg) -> np.ndarray:
    ax, ay, az = np.radians(deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def write_obj(path, positions, groups) -> None:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in positions]
    for name, tris in groups:
        lines.append(f"g {name}")
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in tris]
    path.write_text("\n".join(lines) + "\n")


# The margins kept at full density: each eye's lid margin (en, ps, ex, pi and back to en) and
# the mouth's upper lip, lip contact and lower lip lines from ch_r to ch_l, as shortest paths
# along the skin's edges between the default's landmark vertices.
MARGIN_LOOPS = [[f"en_{s}", f"ps_{s}", f"ex_{s}", f"pi_{s}", f"en_{s}"] for s in "lr"]
MARGIN_LOOPS += [["ch_r", mid, "ch_l"] for mid in ("ls", "sto", "li")]


def margin_loops(P, tris, landmark_file) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    vertex = {k: v["vertex"] for k, v in json.loads(landmark_file.read_text())["landmarks"].items() if "vertex" in v}
    edges = np.unique(np.sort(tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1), axis=0)
    length = np.linalg.norm(P[edges[:, 0]] - P[edges[:, 1]], axis=1)
    graph = coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(len(P), len(P))).tocsr()
    kept = set()
    for loop in MARGIN_LOOPS:
        for a, b in zip(loop, loop[1:]):
            _d, pred = dijkstra(graph, directed=False, indices=vertex[a], return_predecessors=True)
            v = vertex[b]
            while v != vertex[a]:
                kept.add(v)
                v = pred[v]
            kept.add(v)
    return np.array(sorted(kept))


@pytest.fixture(scope="module")
def remeshed(tmp_path_factory):
    """MakeHuman's head (as basemesh.py reads it) simplified to half its skin triangles by
    meshoptimizer, with both eyeballs, turned by TURN_DEG, in cm, its vertices shuffled."""
    import meshoptimizer

    base = load_base_mesh()
    P, n_skin, T = base.positions, base.skin_vertex_count, base.triangles
    floor = base.landmark_positions()["gn"][1] - CUT_BELOW_GN_MM
    skin = T[(T < n_skin).all(1) & (P[T][:, :, 1] > floor).all(1)]
    # An artist's head has its eye and mouth corners as vertices: the triangles touching the
    # lid and lip margin loops stay as they are, the rest is simplified with its border (the
    # neck cut and the ring round those strips) locked, to half the skin's triangles in all.
    near = np.isin(skin, margin_loops(P, skin, base.landmark_file)).any(1)
    rest = skin[~near]
    out = np.zeros(rest.size, np.uint32)
    count = meshoptimizer.simplify(out, rest.astype(np.uint32).ravel(), P.astype(np.float32),
                                   target_index_count=int(len(skin) * KEEP_TRIANGLES - near.sum()) * 3,
                                   target_error=SIMPLIFY_ERROR, options=meshoptimizer.SIMPLIFY_LOCK_BORDER)
    simple = np.concatenate([skin[near], out[:count].reshape(-1, 3)]).astype(np.int64)
    assert 0.45 < len(simple) / len(skin) < 0.55
    eyes = {name: T[np.isin(T, verts).all(1)] for name, verts in base.rigid_parts.items()}
    used = np.unique(np.concatenate([simple, *eyes.values()]))
    rng = np.random.default_rng(15)
    order = rng.permutation(len(used))  # file vertex k is base vertex used[order[k]]
    new = np.full(len(P), -1)
    new[used[order]] = np.arange(len(used))
    R = rotation(TURN_DEG)
    file_pos = (P[used[order]] @ R.T) / CM
    path = tmp_path_factory.mktemp("remeshed") / "head.obj"
    groups = [("skin", new[simple][rng.permutation(len(simple))])]
    groups += [(("eye_l" if "-l-" in name else "eye_r"), new[t]) for name, t in eyes.items()]
    write_obj(path, file_pos, groups)
    return path, R, base.landmark_positions()


def test_landmarks_found_on_a_remeshed_turned_head(remeshed, tmp_path):
    path, R, truth = remeshed
    prepared = prepare_landmarks(path)
    assert prepared.unit == "cm"
    out = tmp_path / "head_landmarks.json"
    out.write_text(json.dumps(prepared.doc))
    got = load_base_mesh(path, out)  # the file loads as a base mesh's landmark file
    pos = got.landmark_positions()  # mm, in the file's (turned) frame
    err = {k: float(np.linalg.norm(pos[k] @ R - truth[k])) for k in truth}  # R^T undoes the turn
    errors = np.array(list(err.values()))
    worst = max(err, key=err.get)
    print(f"median {np.median(errors):.3f} mm, worst {errors.max():.3f} mm ({worst}), {prepared.seconds:.1f} s")
    assert np.median(errors) < 1.0
    assert errors.max() < 2.0, f"{worst} is {err[worst]:.2f} mm off"
    assert got.rigid_parts.keys() == {"eye_l", "eye_r"}
    assert np.allclose(prepared.rotation @ R, np.eye(3), atol=0.02)


def test_cli_writes_a_turned_copy_that_measures_like_the_default(remeshed, tmp_path):
    path, _R, _truth = remeshed
    out, turned = tmp_path / "lm.json", tmp_path / "head_aligned.obj"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(path), "--out", str(out),
                                      "--aligned-obj", str(turned)])
    assert result.exit_code == 0, result.output
    assert "unit: cm" in result.output and "wrote" in result.output
    doc = json.loads(out.read_text())
    default = json.loads((load_base_mesh().landmark_file).read_text())["base_measurements_mm"]
    diff = {k: abs(doc["base_measurements_mm"][k] - v) for k, v in default.items()}
    # The default's globes are refitted to an adult's on loading; the copy's are as they were
    # refitted, so the pupils' measures agree too. The landmarks are within 0.7 mm of their true
    # places here (the test above: zy worst), so a distance between two within about 1 mm.
    assert max(diff.values()) < 1.0, max(diff.items(), key=lambda kv: kv[1])
    assert np.median(list(diff.values())) < 0.1


def sphere_obj(path, radius=120.0, n=24) -> None:
    theta, phi = np.meshgrid(np.linspace(0.1, np.pi - 0.1, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False))
    pos = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)], -1).reshape(-1, 3)
    idx = np.arange(len(pos)).reshape(2 * n, n)
    tris = []
    for i in range(2 * n):
        j = (i + 1) % (2 * n)
        for k in range(n - 1):
            tris += [(idx[i, k], idx[i, k + 1], idx[j, k]), (idx[j, k], idx[i, k + 1], idx[j, k + 1])]
    write_obj(path, pos * radius, [("skin", np.array(tris))])


@pytest.mark.parametrize("kind", ["sphere", "empty", "flat", "point"])
def test_clear_errors_for_meshes_without_a_head(kind, tmp_path):
    path = tmp_path / f"{kind}.obj"
    if kind == "sphere":
        sphere_obj(path)
        expect = "no face found"
    elif kind == "empty":
        path.write_text("# nothing\n")
        expect = "no vertices or faces"
    elif kind == "flat":  # every triangle's corners on one line: zero area
        write_obj(path, np.array([[0, 0, 0], [100, 0, 0], [200, 0, 0], [300, 0, 0.0]]),
                  [("skin", np.array([[0, 1, 2], [1, 2, 3]]))])
        expect = "degenerate"
    else:
        write_obj(path, np.zeros((3, 3)), [("skin", np.array([[0, 1, 2]]))])
        expect = "degenerate"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(path), "--out", str(tmp_path / "lm.json")])
    assert result.exit_code == 2, result.output
    assert expect in result.output and "Traceback" not in result.output
    assert not (tmp_path / "lm.json").exists()


# The default mesh's own tolerances for a crowd (tests/test_faces.py, the issue "Faces that are
# exact and plausible"): re-measured values within these of the requested ones.
CROWD_MAE_MM, CROWD_MAX_MM = 0.1, 0.5


@pytest.fixture(scope="module")
def prepared_crowd(remeshed, tmp_path_factory):
    """A 4-member head-only crowd on the prepared remeshed head (which has no UVs), exported as OBJ."""
    from crowdface.crowd import CrowdSpec
    from crowdface.geometry.register import write_prepared
    from crowdface.pipeline import generate_crowd

    path, _R, _truth = remeshed
    folder = tmp_path_factory.mktemp("prepared_crowd")
    prepared = prepare_landmarks(path)
    out, turned = folder / "head_landmarks.json", folder / "head_aligned.obj"
    write_prepared(prepared, path, out, turned)
    crowd, _ = generate_crowd(CrowdSpec(name="c", size=4, female_percent=50, mix={"3dfn-eur": 100}, seed=1),
                              folder / "c", formats=["obj"], gallery=False, contact_sheet=False, head_only=True,
                              mesh_path=turned, landmark_path=out)
    return prepared, crowd, folder / "c"


def test_margin_landmarks_sit_on_a_vertex_or_are_reported(prepared_crowd):
    prepared, _crowd, _folder = prepared_crowd
    unsure = dict(prepared.unsure)
    for lid, spec in prepared.doc["landmarks"].items():
        if lid.split("_")[0] in ("en", "ex", "ps", "pi", "ch", "sto", "ls", "li"):
            assert "vertex" in spec or "no vertex at this margin point" in unsure.get(lid, ""), lid


def test_a_uvless_prepared_head_exports_and_re_measures(prepared_crowd):
    _prepared, crowd, folder = prepared_crowd
    obj = (folder / "meshes" / f"{crowd.ids[0]}.obj").read_text()
    faces = [line for line in obj.splitlines() if line.startswith("f ")]
    assert any("//" in f for f in faces)  # the skin has no UVs: v//vn
    assert any("//" not in f for f in faces)  # the eyeballs get the generated iris layout
    err = np.abs(crowd.achieved - crowd.requested)
    print(f"MAE {err.mean():.4f} mm, max {err.max():.4f} mm")
    assert err.mean() < CROWD_MAE_MM


def test_a_crowd_on_the_prepared_head_is_as_exact_as_on_the_default(prepared_crowd):
    _prepared, crowd, _folder = prepared_crowd
    err = np.abs(crowd.achieved - crowd.requested)
    assert err.max() < CROWD_MAX_MM, err.max()


# The default's head-only crowd with this spec has no flipped triangles from its face rig (its
# faces judged against its bodies with the base face, or put on the base body: 0 per member;
# against the base mesh alone the bodies' own lid folds count 1-20). The prepared head has no
# body, so what is counted here is the rig's alone. The ground truth keeps meshoptimizer's
# slivers (corners down to 0.5 degrees): with the mesh's own cotangent Laplacian the rig folded
# 3-5 of them per member, and the chin or an ear of single members.
def test_a_crowd_on_the_prepared_head_has_no_flipped_triangles(prepared_crowd):
    _prepared, crowd, _folder = prepared_crowd
    flips = [int(crowd.engine.flipped(crowd.geometry(k).positions).sum()) for k in range(len(crowd))]
    assert not any(flips), flips


HINTED = ("en_l", "en_r", "prn", "sto", "gn")


def test_hints_place_their_landmarks_and_the_rest_stay_as_exact(remeshed, tmp_path):
    path, R, truth = remeshed
    file_point = {k: truth[k] @ R.T / CM for k in HINTED}  # the file's frame and unit
    P_file = np.array([[float(x) for x in line.split()[1:4]] for line in path.read_text().splitlines()
                       if line.startswith("v ")])
    tip = int(np.argmin(np.linalg.norm(P_file - file_point["prn"], axis=1)))
    hints = {k: file_point[k].tolist() for k in HINTED if k != "prn"} | {"prn": {"vertex": tip}}
    hints_path = tmp_path / "hints.json"
    hints_path.write_text(json.dumps({"landmarks": hints}))
    prepared = prepare_landmarks(path, hints_path=hints_path)
    assert set(prepared.hinted) == set(HINTED)
    assert prepared.doc["landmarks"]["prn"]["vertex"] == tip
    out = tmp_path / "lm.json"
    out.write_text(json.dumps(prepared.doc))
    pos = load_base_mesh(path, out).landmark_positions()
    for k in HINTED:  # where the hint put it (a point: on the simplified surface under it)
        assert np.linalg.norm(pos[k] - file_point[k] * CM) < (0.6 if k == "prn" else 0.3), k
    errors = np.array([np.linalg.norm(pos[k] @ R - truth[k]) for k in truth])
    assert np.median(errors) < 1.0 and errors.max() < 2.0


@pytest.mark.parametrize("hints, field", [
    ({"landmarks": {"nosuch": [0, 0, 0]}}, "landmarks.nosuch: no such landmark"),
    ({"landmarks": {"prn": [0, 0]}}, "landmarks.prn: must be [x, y, z]"),
    ({"landmarks": {"prn": {"vertex": -1}}}, "landmarks.prn.vertex: must be a vertex index"),
    ({"points": {}}, "needs an object 'landmarks'"),
    ("{not json", "not JSON"),
])
def test_bad_hints_name_the_field_and_write_nothing(remeshed, tmp_path, hints, field):
    path, _R, _truth = remeshed
    hints_path = tmp_path / "hints.json"
    hints_path.write_text(hints if isinstance(hints, str) else json.dumps(hints))
    out = tmp_path / "lm.json"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(path), "--out", str(out), "--hints", str(hints_path)])
    assert result.exit_code == 2, result.output
    assert field in result.output and "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hints.json"]


def test_the_check_picture_shows_the_head_and_its_landmarks(prepared_crowd):
    from PIL import Image

    from crowdface.exchange.render import CHECK_COLOURS, CHECK_VIEW_SIZE, CHECK_YAWS

    _prepared, _crowd, folder = prepared_crowd
    image = np.asarray(Image.open(folder.parent / "head_landmarks.png").convert("RGB")).astype(int)
    assert image.shape[1] == CHECK_VIEW_SIZE * len(CHECK_YAWS)
    for k in range(len(CHECK_YAWS)):
        view = image[-CHECK_VIEW_SIZE:, k * CHECK_VIEW_SIZE:(k + 1) * CHECK_VIEW_SIZE]
        head = (np.abs(view - view[0, 0]).sum(2) > 30).mean()  # not the background
        dots = sum((np.abs(view - np.array(c)).sum(2) < 30).sum() for c in CHECK_COLOURS.values())
        assert 0.2 < head < 0.9, (k, head)  # the head fills the view, framed on its landmarks
        assert dots > 200, (k, dots)  # dots and their labels


def _obj_arrays(path):
    lines = path.read_text().splitlines()
    P = np.array([[float(x) for x in line.split()[1:4]] for line in lines if line.startswith("v ")])
    F = np.array([[int(x) - 1 for x in line.split()[1:4]] for line in lines if line.startswith("f ")])
    return P, F


@pytest.mark.parametrize("fault, expect", [
    ("fin", "non-manifold edge(s) in the face"),
    ("zero", "zero-area triangle(s) in the face"),
    ("two heads", "2 separate head-sized pieces"),
    ("one eye group", "put each eyeball in an OBJ group of its own"),
])
def test_broken_faces_get_clear_errors(remeshed, tmp_path, fault, expect):
    path, R, truth = remeshed
    P, F = _obj_arrays(path)
    tip = truth["prn"] @ R.T / CM
    near = F[np.argmin(np.linalg.norm(P[F].mean(1) - tip, axis=1))]  # the triangle under the nose tip
    text = path.read_text()
    n = len(P)
    if fault == "fin":  # a third triangle on one of its edges, standing out of the surface
        text += f"v {' '.join(f'{x:.6f}' for x in P[near[0]] + [0.3, 0.3, 0.3])}\nf {near[0] + 1} {near[1] + 1} {n + 1}\n"
    elif fault == "zero":  # a triangle with a doubled corner
        text += f"v {' '.join(f'{x:.6f}' for x in P[near[0]])}\nf {near[0] + 1} {n + 1} {near[1] + 1}\n"
    elif fault == "one eye group":  # both eyeballs in one group, as many heads ship them
        text = text.replace("g eye_l", "g eyes").replace("g eye_r", "g eyes")
    else:  # the head again, 40 cm to the side, in a group of its own
        text += "\n".join(f"v {x + 40:.6f} {y:.6f} {z:.6f}" for x, y, z in P) + "\ng other\n"
        text += "\n".join(f"f {a + n + 1} {b + n + 1} {c + n + 1}" for a, b, c in F) + "\n"
    broken = tmp_path / "broken.obj"
    broken.write_text(text)
    out = tmp_path / "lm.json"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(broken), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert expect in result.output and "Traceback" not in result.output
    assert not out.exists()
    if fault == "two heads":  # naming the head's group chooses it
        result = CliRunner().invoke(app, ["base-mesh", "prepare", str(broken), "--out", str(out), "--skin-group", "skin"])
        assert result.exit_code == 0, result.output
        got = load_base_mesh(broken, out).landmark_positions()
        assert np.linalg.norm(got["prn"] - tip * CM) < 1.0


def test_a_mesh_too_coarse_for_the_landmarks_says_what_edge_length_it_needs(tmp_path):
    # anny's MakeHuman body collapsed to 10 % of its vertices: a head of a few hundred triangles.
    import importlib.util
    from pathlib import Path

    coarse = Path(importlib.util.find_spec("anny").submodule_search_locations[0]) / "data/topology/notoes_collapse10pc.obj"
    out = tmp_path / "lm.json"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(coarse), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert "too coarse to carry the landmarks" in result.output and "The face needs edges under" in result.output
    needed = float(result.output.split("The face needs edges under")[1].split("mm")[0])
    assert 2.5 < needed < 10  # half the distance of a pair of landmarks over COARSE_PAIR_MM apart
    assert not out.exists()


BUMP_MM, BUMP_RADIUS_MM = 4.0, 6.0  # the nose tip drawn out: a narrower tip than the default's


def test_profile_extremes_land_on_the_targets_own_extreme(remeshed, tmp_path):
    path, R, truth = remeshed
    P, _F = _obj_arrays(path)
    mm = P * CM @ R  # the default head's frame
    r = np.linalg.norm(mm - truth["prn"], axis=1)
    mm[:, 2] += BUMP_MM * np.clip(1 - r / BUMP_RADIUS_MM, 0, None) ** 2
    lines = path.read_text().splitlines()
    k = iter((mm @ R.T) / CM)
    text = "\n".join(f"v {' '.join(f'{x:.6f}' for x in next(k))}" if line.startswith("v ") else line for line in lines)
    bumped = tmp_path / "bumped.obj"
    bumped.write_text(text + "\n")
    prepared = prepare_landmarks(bumped)
    midline = np.flatnonzero(np.abs(mm[:, 0] - truth["prn"][0]) < 1.0)
    tip = midline[np.argmax(mm[midline, 2])]
    out = tmp_path / "lm.json"
    out.write_text(json.dumps(prepared.doc))
    got = load_base_mesh(bumped, out).landmark_positions()["prn"] @ R
    assert np.linalg.norm(got - mm[tip]) < 0.5, (got, mm[tip])


def test_parts_named_with_flags(remeshed, tmp_path):
    path, R, truth = remeshed
    P, _F = _obj_arrays(path)
    # A small tetrahedron behind the lips in a group whose name says nothing: the mouth's insides.
    inside = (truth["sto"] + np.array([[0, 0, -8], [4, 0, -12], [-4, 0, -12], [0, 4, -12.0]])) @ R.T / CM
    n = len(P)
    text = path.read_text().replace("g eye_l", "g Globe.001").replace("g eye_r", "g Globe.002")
    text += "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in inside) + "g Mouth_inner\n"
    text += "".join(f"f {n + a} {n + b} {n + c}\n" for a, b, c in ((1, 2, 3), (1, 3, 4), (1, 4, 2), (2, 4, 3)))
    named = tmp_path / "named.obj"
    named.write_text(text)
    out = tmp_path / "lm.json"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(named), "--out", str(out),
                                      "--part", "teeth=Mouth_inner", "--part", "eye=Globe.002", "--part", "eye=Globe.001"])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert doc["parts"]["teeth"] == ["Mouth_inner"]  # its name alone would not have said so
    assert sorted(doc["parts"]["eye"]) == ["Globe.001", "Globe.002"]
    assert doc["rigid_follow"] == {"Globe.001": ["p_l"], "Globe.002": ["p_r"]}  # each follows its own pupil
    assert load_base_mesh(named, out).rigid_parts.keys() == {"Globe.001", "Globe.002"}
    for bad, says in ((["--part", "eyes=Globe.001"], "the kinds are"), (["--part", "teeth=nosuch"], "no group 'nosuch'"),
                      (["--part", "teeth"], "give KIND=GROUP"), (["--part", "eye=skin"], "is the skin")):
        result = CliRunner().invoke(app, ["base-mesh", "prepare", str(named), "--out", str(tmp_path / "x.json"), *bad])
        assert result.exit_code == 2 and says in result.output, (bad, result.output)
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("args, says", [
    (["--aligned-obj", "{mesh}"], "are the same file"),
    (["--out-is-mesh"], "are the same file"),
    (["--out", "{tmp}/lm.png"], "the landmark file is JSON"),
    (["--up", "y", "--front", "+z"], "degrees from those axes"),  # the file is turned 25/-40/10 degrees
    (["--up", "", "--front", "z"], "--up/--front take"),
    (["--unit", "m"], "--unit m: the mesh would then be"),
])
def test_outputs_that_would_overwrite_and_wrong_flags_are_refused(remeshed, tmp_path, args, says):
    path, _R, _truth = remeshed
    mesh = tmp_path / "head.obj"
    mesh.write_bytes(path.read_bytes())
    before = mesh.read_bytes()
    out = ["--out", str(mesh)] if args == ["--out-is-mesh"] else ["--out", str(tmp_path / "lm.json")]
    args = [] if args == ["--out-is-mesh"] else [a.format(mesh=mesh, tmp=tmp_path) for a in args]
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(mesh), *out, *args])
    assert result.exit_code == 2, result.output
    assert says in result.output and "Traceback" not in result.output
    assert mesh.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head.obj"]


@pytest.mark.parametrize("hint, says", [
    ({"prn": "30 mm in front"}, "landmarks.prn lies 30.0 mm from the mesh's surface"),
    ({"prn": "tip", "sn": "tip", "gn": "tip"}, "cannot give the head's rotation"),
])
def test_hints_off_the_skin_or_bunched_are_refused(remeshed, tmp_path, hint, says):
    path, R, truth = remeshed
    forward = np.array([0, 0, 30.0])
    points = {k: (truth["prn"] + (forward if v == "30 mm in front" else 0)) @ R.T / CM for k, v in hint.items()}
    hints = tmp_path / "hints.json"
    hints.write_text(json.dumps({"landmarks": {k: v.tolist() for k, v in points.items()}}))
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(path), "--out", str(tmp_path / "lm.json"),
                                      "--hints", str(hints)])
    assert result.exit_code == 2 and says in result.output, result.output
    assert not (tmp_path / "lm.json").exists()


def test_the_unit_follows_the_shape_of_a_head_or_a_body():
    from crowdface.geometry.register import detect_unit

    assert detect_unit(np.array([0.62, 1.75, 0.33]))[0] == "m"  # a body, not a 175 mm head in dm
    assert detect_unit(np.array([1.6, 2.3, 2.0]))[0] == "dm"  # a head in dm
    assert detect_unit(np.array([16.0, 23.0, 20.0]))[0] == "cm"
    assert detect_unit(np.array([620.0, 1750.0, 330.0]))[0] == "mm"


def test_an_off_centre_head_is_moved_onto_the_midline_and_its_crowd_is_symmetric(remeshed, tmp_path):
    """crowdface mirrors left onto right across x = 0. A head away from it: the turned copy is
    moved across so its midline is x = 0, the mesh itself is refused by generate with the fix
    named and nothing written, and a crowd on the copy is as symmetric as on the default (it
    had been lopsided: go-gn 149 mm on the left, 92 on the right)."""
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    path, _R, _truth = remeshed
    moved = tmp_path / "moved.obj"
    lines = []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            x, y, z = (float(v) for v in line.split()[1:4])
            line = f"v {x + 4.0:.6f} {y - 2.0:.6f} {z + 1.5:.6f}"  # cm, in the file's own (turned) axes
        lines.append(line)
    moved.write_text("\n".join(lines) + "\n")
    out, aligned = tmp_path / "lm.json", tmp_path / "aligned.obj"
    result = CliRunner().invoke(app, ["base-mesh", "prepare", str(moved), "--out", str(out), "--aligned-obj", str(aligned)])
    assert result.exit_code == 0, result.output
    assert "to put its midline at x = 0" in result.output
    positions = load_base_mesh(aligned, out).landmark_positions()
    assert abs(np.median([p[0] for k, p in positions.items() if not k.endswith(("_l", "_r"))])) < 0.1

    unaligned = tmp_path / "lm_unaligned.json"
    assert CliRunner().invoke(app, ["base-mesh", "prepare", str(moved), "--out", str(unaligned)]).exit_code == 0
    refused = CliRunner().invoke(app, ["generate", "--out", str(tmp_path / "bad"), "--size", "2",
                                       "--base-mesh", str(moved), "--landmarks", str(unaligned)])
    assert refused.exit_code == 2 and "midline landmarks lie at x =" in refused.output, refused.output
    assert "--aligned-obj" in refused.output and not (tmp_path / "bad").exists()

    spec = CrowdSpec(name="c", size=12, female_percent=50, mix={"3dfn-eur": 100}, seed=4)
    options = dict(formats=[], gallery=False, contact_sheet=False, head_only=True)
    asymmetry = []
    for folder, mesh in (("on_copy", {"mesh_path": aligned, "landmark_path": out}), ("default", {})):
        crowd, _ = generate_crowd(spec, tmp_path / folder, **options, **mesh)
        ids = list(crowd.measurement_ids)
        pairs = [(ids.index(i), ids.index(i[:-2] + "_r")) for i in ids if i.endswith("_l")]
        asymmetry.append(np.mean([np.abs(crowd.sampled[:, a] - crowd.sampled[:, b]).mean() for a, b in pairs]))
    assert asymmetry[0] < asymmetry[1] + 0.5, f"left-right differences {asymmetry[0]:.2f} mm on the copy, {asymmetry[1]:.2f} on the default"
