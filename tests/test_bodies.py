"""Whole bodies: body measures drawn given the head (anthropometry.body), MakeHuman's body
targets solved to meet them on the mesh (geometry.body), faces exact on top."""

from __future__ import annotations

import json

import numpy as np
import pytest

from crowdface.anthropometry.body import (BODY_IDS, BODY_STREAM, body_correlation, body_norms, draw_bodies,
                                          tolerance)
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.sampling import CrowdSampler
from crowdface.crowd import BaseMeshRef, Crowd, CrowdSpec, FORMAT_3
from crowdface.errors import CrowdfaceError
from crowdface.geometry.body import CONTROLS, body_shaper
from crowdface.geometry.engine import face_engine
from crowdface.geometry.mesh import unique_edges
from crowdface.geometry.objfile import read_obj

MSET = load_measurement_set()
STATURE, WEIGHT = BODY_IDS.index("stature"), BODY_IDS.index("weight")


@pytest.fixture(scope="module")
def draws():
    """4,000 members of one group per kind of source (ANSUR's records, its largest and smallest
    group; NIOSH's partial body; 3DFN's borrowed one): head values from the landmark model,
    bodies drawn given them."""
    from crowdface.anthropometry.populations import complete_norms
    from crowdface.crowd import NormTable

    pops = load_populations()
    engine = face_engine()
    base = BaseMeshRef().values(MSET)
    out = {}
    for pid, sex in (("ansur2-white", "male"), ("ansur2-asian", "female"), ("niosh2003-hispanic", "male"),
                     ("3dfn-eur", "male"), ("3dfn-eur", "female")):
        pop = pops[pid]
        sampler = CrowdSampler(4000, 100 if sex == "female" else 0, {pid: 100}, 5, "gaussian", base, pops,
                               structure=engine.landmark_structure)
        members = sampler.members()
        heads, ages = np.array([m.values for m in members]), np.array([m.age for m in members])
        model = sampler.model(pid, sex)
        table = NormTable.from_norms(complete_norms(pop, sex, base, MSET, pops), MSET).with_ages(
            model.age_response, model.reference_age)
        norms = body_norms(pop, sex, MSET.ids, pops)
        at_age = np.array([table.at_age(a).mean for a in ages])
        bodies = draw_bodies(norms, heads, at_age, table.sd, MSET.ids, 5, np.arange(len(heads)), 0, 3.0, ages)
        # Each member as if at the records' own age (what the norms and correlations describe).
        heads = heads - (at_age - table.mean)
        bodies = bodies - (norms.means_at(ages) - norms.mean)
        out[(pid, sex)] = (heads, bodies, norms)
    return out


def test_body_means_and_sds_follow_the_records(draws):
    for (pid, sex), (_heads, bodies, norms) in draws.items():
        z = (bodies.mean(axis=0) - norms.mean) / norms.sd
        ratio = bodies.std(axis=0, ddof=1) / norms.sd
        # 4,000 draws: a mean's standard error is 0.016 SD and an SD's 1.1 %; truncation at 3 SD
        # narrows the SD by 1.3 %, and the head's own SDs (within 3.5 % of theirs) pass through the gain.
        assert np.abs(z).max() < 0.06, (pid, sex, dict(zip(BODY_IDS, z.round(3))))
        assert np.all((ratio > 0.95) & (ratio < 1.05)), (pid, sex, dict(zip(BODY_IDS, ratio.round(3))))


def test_head_body_correlations_are_the_records(draws):
    pops = load_populations()
    for (pid, sex), (heads, bodies, _norms) in draws.items():
        head_ids, R, _source = body_correlation(pops[pid], sex, MSET.ids, pops)
        cols = [MSET.ids.index(h) for h in head_ids]
        crowd = np.corrcoef(np.c_[bodies, heads[:, cols]], rowvar=False)
        nb = len(BODY_IDS)
        # Body with body (stature with weight, chest with waist): the records' within 0.05.
        assert np.abs(crowd[:nb, :nb] - R[:nb, :nb]).max() < 0.05, (pid, sex)
        # Body with head: the records' on average, the head being the landmark model's own draw.
        assert np.abs(crowd[:nb, nb:] - R[:nb, nb:]).mean() < 0.05, (pid, sex)
    # ANSUR II White men in the records: taller men have longer faces (se-gn) and heavier men wider heads.
    head_ids, R, source = body_correlation(pops["ansur2-white"], "male", MSET.ids, pops)
    assert "ANSUR II" in source and R[STATURE, len(BODY_IDS) + head_ids.index("se-gn")] > 0.2


def test_sources_without_bodies_borrow_and_say_so():
    pops = load_populations()
    tdfn = body_norms(pops["3dfn-eur"], "female", MSET.ids, pops)
    assert tdfn.derived.all() and all(s.startswith("derived: ansur2-white") for s in tdfn.source)
    niosh = body_norms(pops["niosh2003-hispanic"], "male", MSET.ids, pops)
    own = {"stature", "weight", "neck_circumference"}
    assert [bool(d) for d in niosh.derived] == [bid not in own for bid in BODY_IDS]
    assert "NIOSH 2003" in niosh.source[STATURE] and "ansur2-hispanic" in niosh.source[BODY_IDS.index("foot_length")]


def test_a_members_body_comes_from_its_own_stream():
    pops = load_populations()
    norms = body_norms(pops["ansur2-black"], "female", MSET.ids, pops)
    mean, sd = np.zeros(len(MSET.ids)), np.ones(len(MSET.ids))
    heads = np.zeros((3, len(MSET.ids)))  # every head at its norms' means
    together = draw_bodies(norms, heads, mean, sd, MSET.ids, 9, [4, 5, 6], 0, 3.0)
    alone = draw_bodies(norms, heads[:1], mean, sd, MSET.ids, 9, [5], 0, 3.0)
    assert np.array_equal(together[1], alone[0])
    rerolled = draw_bodies(norms, heads[:1], mean, sd, MSET.ids, 9, [5], 1, 3.0)
    assert not np.allclose(rerolled, alone) and BODY_STREAM > 2**20


@pytest.fixture(scope="module")
def crowd():
    from crowdface.pipeline import sample_crowd

    return sample_crowd(CrowdSpec(name="bodies", size=40, female_percent=50, seed=3,
                                  mix={"ansur2-white": 25, "ansur2-asian": 25, "niosh2003-other": 25, "3dfn-eur": 25}))


def test_bodies_meet_their_values_and_faces_stay_exact(crowd):
    meshes = np.concatenate([batch for _start, batch in crowd.mesh_batches()])
    reached = crowd.measure_bodies(meshes)
    miss = np.abs(reached - crowd.body_requested) / tolerance(crowd.body_requested)
    assert (miss <= 1).mean() > 0.99 and np.median(miss) < 0.1, dict(zip(BODY_IDS, miss.max(axis=0).round(2)))
    faces = crowd.measure(crowd.engine.landmarks_on(meshes))
    assert np.abs(faces - crowd.requested).max() < 1e-3
    # The crowd differs in build: statures over 15 cm, weights over 25 kg.
    assert np.ptp(reached[:, STATURE]) > 150 and np.ptp(reached[:, WEIGHT]) > 25


def test_the_solves_own_measures_are_the_meshs(crowd):
    """The solve iterates on an estimate and measures a whole mesh only for members it leaves
    off their goal: what it says it reached is what the mesh it made measures, to a fifth of
    each tolerance, for every member of both sexes."""
    from crowdface.geometry.nuance import nuance_basis

    engine = crowd.engine
    for sex in ("female", "male"):
        rows = np.flatnonzero(np.asarray(crowd.sexes) == sex)
        rest = engine.deform_with(crowd.landmarks[rows], nuance_basis(engine).offsets(crowd.nuance[rows]))
        controls, reached = crowd.body.solve(sex, crowd.body_requested[rows], rest, crowd.ages[rows], engine.carried)
        a = crowd.body._coefficients(controls, crowd.ages[rows])
        meshes = rest + (a @ crowd.body._carried(sex, engine.carried)).reshape(len(rows), -1, 3)
        error = np.abs(crowd.body.measure(meshes) - reached) / tolerance(crowd.body_requested[rows])
        assert error.max() < 0.2, (sex, dict(zip(BODY_IDS, error.max(axis=0).round(3))))


def test_bodies_fold_nothing_and_join_the_head_without_a_seam(crowd):
    engine = crowd.engine
    meshes = crowd.meshes(0, len(crowd))
    rest = crowd.rest_meshes(0, len(crowd))
    assert not engine.flipped(meshes, rest).any()
    # Every skin edge across the seam, where the face rig's domain ends on the neck and the
    # body alone goes on, keeps a length within the base mesh's own edge lengths there (no
    # gap, no spike).
    from crowdface.geometry.rig import neck_levels

    P0 = engine.base.positions
    fixed_y, _full_y = neck_levels(engine.base, engine.base.landmark_positions())
    edges = unique_edges(engine.base.skin_triangles)
    y = P0[edges][:, :, 1]
    band = edges[(y.min(axis=1) < fixed_y + 10) & (y.max(axis=1) > fixed_y - 10)]
    base_len = np.linalg.norm(P0[band[:, 0]] - P0[band[:, 1]], axis=1)
    lengths = np.linalg.norm(meshes[:, band[:, 0]] - meshes[:, band[:, 1]], axis=2)
    assert lengths.max() <= 1.5 * base_len.max() and lengths.min() >= 0.3 * base_len.min()
    # Edge by edge too: a heavy neck grows its edges (2x), MakeHuman's women draw the skin under
    # the jaw together (to a third); a spike or a gap would be many times longer.
    ratio = lengths / base_len
    assert ratio.max() < 2.5 and ratio.min() > 0.3, (ratio.min(), ratio.max())


def test_men_and_women_start_from_their_own_shape(crowd):
    shaper = crowd.body
    female, male = shaper.sex_shape("female"), shaper.sex_shape("male")
    assert np.abs(male - female).max() > 20  # MakeHuman's sexes differ by centimetres (chest, hips, jaw)
    i = crowd.sexes.index("male")
    member = crowd.member(i)
    assert member.body_controls.shape == (len(CONTROLS),) and np.abs(member.body_controls).max() <= 2.0


def test_exported_bodies_remeasure_within_tolerance(small_crowd):
    out, crowd = small_crowd
    assert crowd.has_bodies and np.isfinite(crowd.body_achieved).all()
    mesh = read_obj(out / "meshes" / f"{crowd.ids[0]}.obj")
    # The OBJ is in mm with the floor at y = 0, its vertices in the base mesh's kept order.
    positions = mesh.positions[:len(crowd.engine.base.positions)]
    reached = crowd.body.measure(positions[None])[0]
    assert np.all(np.abs(reached - crowd.body_requested[0]) <= tolerance(crowd.body_requested[0]))
    assert np.allclose(reached, crowd.body_achieved[0], atol=0.01)
    header = (out / "measurements.csv").read_text().splitlines()[0].split(",")
    assert "stature_mm" in header and "weight_kg" in header and "stature_achieved_mm" in header
    assert (out / "lineup.png").stat().st_size > 10_000


def test_crowd_json_keeps_bodies_and_refuses_other_controls(crowd, tmp_path):
    crowd.save(tmp_path)
    again = Crowd.load(tmp_path)
    assert np.array_equal(again.body_requested, crowd.body_requested)
    assert np.array_equal(again.body_controls, crowd.body_controls)
    assert set(again.body_norms) == set(crowd.body_norms)
    doc = json.loads((tmp_path / "crowd.json").read_text())
    doc["bodies"]["controls"] = doc["bodies"]["controls"][:-1]
    (tmp_path / "crowd.json").write_text(json.dumps(doc))
    with pytest.raises(CrowdfaceError, match="other body measures or MakeHuman targets"):
        Crowd.load(tmp_path)
    # A format-3 crowd (before bodies) loads with the base body.
    doc = json.loads(json.dumps(crowd.to_json(tmp_path)))
    doc.pop("bodies")
    for member in doc["members"]:
        for key in ("body_requested", "body_achieved", "body_controls"):
            member.pop(key)
    doc["format"] = FORMAT_3
    (tmp_path / "crowd.json").write_text(json.dumps(doc))
    old = Crowd.load(tmp_path)
    assert not old.has_bodies and old.body_requested.shape == (len(crowd), 0)
    assert np.allclose(old.meshes(0, 1), crowd.engine.deform(crowd.landmarks[:1]))


def test_editing_a_body_and_a_face(crowd):
    from crowdface import edit

    i = 0
    member_id = crowd.ids[i]
    taller = edit.set_body(crowd, member_id, {"stature": float(crowd.body_requested[i, STATURE] + 80)})
    assert abs(taller.body_achieved[i, STATURE] - crowd.body_requested[i, STATURE] - 80) <= 2.0
    assert np.array_equal(taller.landmarks[i], crowd.landmarks[i])
    k = crowd.column("n-gn")
    longer = edit.set_requested(taller, member_id, {"n-gn": float(taller.requested[i, k] + 10)})
    # A longer face makes the head taller: the body is solved again, so the stature holds.
    assert abs(longer.body_achieved[i, STATURE] - taller.body_requested[i, STATURE]) <= 2.0
    with pytest.raises(CrowdfaceError, match="unknown body measure"):
        edit.set_body(crowd, member_id, {"height": 1800.0})
    with pytest.raises(CrowdfaceError, match="positive"):
        edit.set_body(crowd, member_id, {"weight": -3.0})
    kept, notes = edit.body_within_norms(crowd, member_id, {"weight": 400.0})
    assert kept["weight"] < 400 and "beyond 4 SD" in notes["weight"]


def test_custom_base_meshes_keep_their_own_body(tmp_path):
    import shutil

    from crowdface.data import DEFAULT_LANDMARK_FILE
    from crowdface.geometry.basemesh import default_mesh_path
    from crowdface.pipeline import sample_crowd

    mesh, landmarks = tmp_path / "head.obj", tmp_path / "head.json"
    shutil.copy(default_mesh_path(), mesh)
    shutil.copy(DEFAULT_LANDMARK_FILE, landmarks)
    ref = BaseMeshRef(mesh, landmarks)
    custom = sample_crowd(CrowdSpec(name="own", size=2, female_percent=50, mix={"ansur2-white": 100}, seed=1), base_mesh=ref)
    assert not custom.has_bodies and custom.body_requested.shape == (2, 0)
    with pytest.raises(CrowdfaceError, match="custom base mesh"):
        body_shaper(ref.engine())


def test_body_solver_meets_real_records():
    """60 ANSUR II soldiers per sex, their own ten measures (the records themselves, where the
    shared data exists): every one met within tolerance."""
    from conftest import SHARED_DATA
    import csv

    if not (SHARED_DATA / "ansur2").exists():
        pytest.skip("shared data not present")
    shaper = body_shaper(face_engine())
    for sex, name in (("female", "FEMALE"), ("male", "MALE")):
        with (SHARED_DATA / "ansur2" / f"ANSUR_II_{name}_Public.csv").open(encoding="latin-1") as handle:
            rows = list(csv.DictReader(handle))
        pick = np.random.default_rng(0).choice(len(rows), 60, replace=False)

        def col(c):
            return np.array([float(rows[k][c]) for k in pick])

        X = np.c_[col("stature"), col("weightkg") / 10, col("chestcircumference"), col("waistcircumference"),
                  col("buttockcircumference"), col("biacromialbreadth"), col("crotchheight"),
                  col("acromionradialelength") + col("radialestylionlength"), col("neckcircumference"),
                  col("footlength")]
        _c, reached = shaper.solve(sex, X)
        assert (np.abs(reached - X) <= tolerance(X)).all(axis=1).mean() >= 0.98, sex


def test_nuance_changes_the_surface_between_landmarks_and_no_measurement(crowd):
    from dataclasses import replace

    from crowdface.geometry.nuance import NUANCE_IDS

    assert crowd.nuance.shape == (len(crowd), len(NUANCE_IDS)) and np.abs(crowd.nuance).max() <= 0.6
    plain = replace(crowd, nuance=np.zeros_like(crowd.nuance))
    engine = crowd.engine
    rows = np.arange(12)
    with_nuance, without = crowd.meshes(0, 12), plain.meshes(0, 12)
    measured = [crowd.measure(engine.landmarks_on(m), rows) for m in (with_nuance, without)]
    assert np.abs(measured[0] - measured[1]).max() < 0.01  # every landmark measurement, mm
    heads = [crowd.head_frame(m, 0) for m in (with_nuance, without)]
    face = engine.head_vertices[engine.head_vertices < engine.base.skin_vertex_count]
    rms = np.sqrt((np.linalg.norm(heads[0] - heads[1], axis=2)[:, face] ** 2).mean(axis=1))
    assert rms.min() > 0.2 and np.median(rms) > 0.5, rms.round(2)
    # ... and folds nothing the face without it did not.
    assert not engine.flipped(with_nuance, without).any()
    # Strength 0 is no nuance at all.
    from crowdface.pipeline import sample_crowd
    none = sample_crowd(replace(crowd.spec, size=2, nuance=0.0))
    assert not none.nuance.any()
    with pytest.raises(CrowdfaceError, match="nuance"):
        replace(crowd.spec, nuance=1.5)


def test_the_bounded_step_is_the_box_constrained_least_squares_minimum():
    """The solve's bounded step (an active-set method, every member at once) against scipy's
    bounded least squares, on problems shaped like the solve's (measures x controls, some
    answers far outside the controls' range), from inside and from on the bounds; a problem's
    answer is the same to the bit alone as among the others."""
    from scipy.optimize import lsq_linear

    from crowdface.geometry.body import CONTROL_LIMITS, CONTROL_PRIOR, bounded_minima

    rng = np.random.default_rng(7)
    prior = CONTROL_PRIOR * np.eye(len(CONTROLS))
    problems = []
    for _ in range(200):
        A = rng.normal(size=(len(BODY_IDS), len(CONTROLS))) * rng.uniform(0.1, 30, len(CONTROLS))
        b = rng.normal(size=len(BODY_IDS)) * 40
        # Some members' lower bounds raised (the fold guard holds a height up so).
        lower = np.where(rng.random(len(CONTROLS)) < 0.2, rng.uniform(-0.5, 0.5, len(CONTROLS)), -CONTROL_LIMITS)
        problems.append((A, b, A.T @ A + prior.T @ prior, A.T @ b, lower, rng.normal(size=len(CONTROLS)) * 2))
    H, g, lower, start = (np.array([p[k] for p in problems]) for k in (2, 3, 4, 5))
    xs = bounded_minima(H, g, lower, CONTROL_LIMITS, start)
    held = 0
    for k, (A, b, Hk, gk, low, _start) in enumerate(problems):
        x = xs[k]
        ref = lsq_linear(np.vstack([A, prior]), np.r_[b, np.zeros(len(CONTROLS))],
                         bounds=(low, CONTROL_LIMITS), method="bvls").x
        cost = lambda v: 0.5 * v @ Hk @ v - gk @ v  # noqa: E731
        assert ((x >= low) & (x <= CONTROL_LIMITS)).all()
        assert cost(x) <= cost(ref) + 1e-9 * max(1.0, abs(cost(ref)))
        np.testing.assert_allclose(x, ref, atol=1e-6)
        held += int(((ref <= low + 1e-9) | (ref >= CONTROL_LIMITS - 1e-9)).any())
    assert held > 100, "most problems must reach a bound, or the test shows nothing"
    for k in (0, 57, 199):
        alone = bounded_minima(H[k:k + 1], g[k:k + 1], lower[k:k + 1], CONTROL_LIMITS, start[k:k + 1])[0]
        assert alone.tobytes() == xs[k].tobytes()


def test_the_solve_estimate_is_the_whole_meshs_measure():
    """The volume's cubic in the target weights gives the skin volume the mesh itself has, and
    the estimate's few vertices give every other measure as the whole mesh does, for weights
    across the controls' range, both sexes and ages; a face's volume change is the mesh's."""
    from crowdface.geometry.body import BODY_DENSITY_KG_PER_MM3, CONTROL_LIMITS, hull_corners, measure_at

    engine = face_engine()
    shaper = body_shaper(engine)
    rng = np.random.default_rng(3)
    for sex in ("female", "male"):
        estimator = shaper._estimator(sex, engine.carried)
        stacked = shaper._carried(sex, engine.carried)
        controls = rng.uniform(-1, 1, (6, len(CONTROLS))) * CONTROL_LIMITS
        ages = np.array([20.0, 30.0, 45.0, 60.0, 75.0, np.nan])
        a = shaper._coefficients(controls, ages)
        meshes = shaper.base.positions[None] + (a @ stacked).reshape(len(a), -1, 3)
        exact = shaper.measure(meshes)
        np.testing.assert_allclose(estimator.volume(a) * BODY_DENSITY_KG_PER_MM3, exact[:, WEIGHT], rtol=1e-9)
        kept = meshes[:, estimator.kept]
        corners = hull_corners(kept, estimator.sites)
        estimate = measure_at(kept, estimator.sites, estimator.volume(a), corners)
        np.testing.assert_allclose(estimate, exact, rtol=1e-9, atol=1e-9)
        # A face changed alone (the rest a member's solve starts from): its volume change is
        # read on the face's triangles.
        faces = np.repeat(shaper.base.positions[None], 3, axis=0)
        faces[:, shaper.face] += rng.normal(size=(3, len(shaper.face), 3))
        np.testing.assert_allclose(shaper.volume_change(faces), shaper.volume(faces) - shaper.volume(shaper.base.positions[None]),
                                   rtol=1e-9, atol=1e-3)
