"""Members made to order: locked re-rolls conditioned on their locks, members imported from
measured values or from a scan's landmarks, counter-based streams."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdface import edit
from crowdface.anthropometry.streams import MemberStreams
from crowdface.cli import app
from crowdface.crowd import Crowd, CrowdSpec, FaceSettings
from crowdface.errors import CrowdfaceError
from crowdface.pipeline import generate_crowd, sample_crowd


@pytest.fixture(scope="module")
def crowd():
    return sample_crowd(CrowdSpec(name="t", size=6, female_percent=0, mix={"ansur2-white": 100}, seed=3), FaceSettings())


def test_streams_are_uniform_independent_and_per_member():
    u = MemberStreams(7, range(50_000)).uniforms(0, 4)
    assert u.min() >= 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() * 12 - 1) < 0.02
    assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 0.02  # within a member
    assert abs(np.corrcoef(u[:-1, 0], u[1:, 0])[0, 1]) < 0.02  # neighbouring members
    # A member's numbers are its own, whatever batch asks for them; another tag, another stream.
    assert np.array_equal(MemberStreams(7, [5, 9]).uniforms(3, 4), MemberStreams(7, range(10)).uniforms(3, 4)[[5, 9]])
    assert not np.array_equal(MemberStreams(7, [5]).uniforms(0, 4), MemberStreams(7, [5], 2).uniforms(0, 4))
    assert not np.array_equal(MemberStreams(7, [5]).uniforms(0, 4), MemberStreams(8, [5]).uniforms(0, 4))


def strongest_pair(values, mset):
    """The two measurements (not a left/right pair) that vary together most in `values`."""
    R = np.corrcoef(values, rowvar=False)
    np.fill_diagonal(R, 0)
    for k_l, k_r in zip(mset.left_rows, mset.right_rows):
        R[k_l, k_r] = R[k_r, k_l] = 0
    a, b = np.unravel_index(np.argmax(np.abs(R)), R.shape)
    return a, b, R[a, b]


def test_conditioning_meets_the_lock_and_moves_what_correlates_with_it(crowd):
    model = edit._landmark_model(crowd, 0)
    z, a, _X, values = model.bounded_draws(MemberStreams(11, range(3000)))
    k_lock, k_other, r = strongest_pair(values, model.mset)
    assert abs(r) > 0.5
    mean, sd = values.mean(axis=0), values.std(axis=0)
    target = mean[k_lock] + 2 * sd[k_lock]
    observe = edit._observe_measurements(model.mset, np.array([k_lock]))
    conditioned = model.configurations(model.condition(z, a, observe, np.full((len(z), 1), target)), a)[1]
    assert np.abs(conditioned[:, k_lock] - target).max() < 1e-6
    # Regression toward the lock, as in a bivariate normal: the other moves r x 2 SD, and
    # varies less (sqrt(1 - r^2) of its SD).
    shift = (conditioned[:, k_other].mean() - mean[k_other]) / sd[k_other]
    assert shift == pytest.approx(2 * r, abs=0.15)
    assert conditioned[:, k_other].std() / sd[k_other] == pytest.approx(np.sqrt(1 - r * r), abs=0.1)


def test_a_locked_reroll_keeps_the_locks_exactly_and_follows_them(crowd):
    locked = ["v-gn", "n-gn", "eu-eu"]
    rerolled = edit.reroll_member(crowd, crowd.ids[0], locked)
    cols = [crowd.column(m) for m in locked]
    assert np.array_equal(rerolled.requested[0, cols], crowd.requested[0, cols])
    assert np.abs(rerolled.achieved[0] - rerolled.requested[0]).max() <= 2e-4
    assert rerolled.rerolls[0] == 1 and not np.array_equal(rerolled.requested[0], crowd.requested[0])
    again = edit.reroll_member(crowd, crowd.ids[0], locked)  # the same re-roll of the same crowd
    assert np.array_equal(again.requested, rerolled.requested)


def test_a_member_from_measured_values_meets_them_and_fills_the_rest_from_its_population(crowd):
    model = edit._landmark_model(crowd, 1)
    i, mset = 1, crowd.mset
    norms = crowd.norms_of(i)
    given = {"g-op": float(norms.mean[crowd.column("g-op")] + 1.5 * norms.sd[crowd.column("g-op")]),
             "zy-zy": float(norms.mean[crowd.column("zy-zy")])}
    made, notes = edit.import_measurements(crowd, crowd.ids[i], given)
    assert not notes
    for mid, value in given.items():
        assert made.requested[i, crowd.column(mid)] == pytest.approx(value, abs=1e-4)
    assert np.abs(made.achieved[i] - made.requested[i]).max() <= 2e-4
    # The rest is the model's most probable face given the values: the conditional mean.
    rows = np.array([crowd.column(m) for m in given])
    _z, a, _X, values = model.bounded_draws(MemberStreams(5, range(4000)))
    z = model.condition(_z, a, edit._observe_measurements(model.mset, rows), np.array([list(given.values())] * 4000))
    conditional_mean = model.configurations(z, a)[1].mean(axis=0)
    free = [k for k in range(len(mset.ids)) if k not in rows and mset.measurements[k].role == "measure"]
    gap = np.abs(made.requested[i, free] - conditional_mean[free]) / norms.sd[free]
    assert np.median(gap) < 0.1 and gap.max() < 0.4
    # Beyond the plausible range a value is limited (and says so) unless asked for.
    limited, notes = edit.import_measurements(crowd, crowd.ids[i], {"g-op": 400.0})
    assert "g-op" in notes and limited.requested[i, crowd.column("g-op")] < 250
    with pytest.raises(CrowdfaceError, match="at least one"):
        edit.import_measurements(crowd, crowd.ids[i], {})


def rotated(X, degrees, shift):
    t = np.radians(degrees)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    return X @ R.T + shift


def test_a_member_from_a_scans_landmarks_in_any_pose(crowd):
    ids = crowd.mset.landmark_ids
    person = crowd.landmarks[2]
    scan = rotated(person, 17, [40.0, -900.0, 12.0])
    made = edit.import_landmarks(crowd, crowd.ids[0], {lid: scan[k].tolist() for k, lid in enumerate(ids)})
    # All landmarks: the person again (distances exactly; projections up to the alignment).
    assert np.abs(made.requested[0] - crowd.requested[2]).max() < 0.1
    assert np.abs(made.achieved[0] - made.requested[0]).max() <= 2e-4
    # Half of them: those given keep their distances to each other; the rest are filled in.
    half = {lid: scan[k].tolist() for k, lid in enumerate(ids) if k % 2 == 0}
    made = edit.import_landmarks(crowd, crowd.ids[0], half)
    k = np.array([ids.index(lid) for lid in half])
    got = np.linalg.norm(made.landmarks[0][k][:, None] - made.landmarks[0][k][None], axis=-1)
    want = np.linalg.norm(person[k][:, None] - person[k][None], axis=-1)
    midline = crowd.mset.midline[k]
    lateral = ~midline
    assert np.abs(got - want)[np.ix_(lateral, lateral)].max() < 0.5  # midline x is the model's 0
    assert np.abs(made.requested[0] - crowd.requested[2]).mean() < 3.0
    with pytest.raises(CrowdfaceError, match="unknown landmark"):
        edit.import_landmarks(crowd, crowd.ids[0], {"nose_tip": [0, 0, 0]})
    with pytest.raises(CrowdfaceError, match="at least 3"):
        edit.import_landmarks(crowd, crowd.ids[0], {"n": [0, 1, 2], "sn": [0, 1, 3]})


def test_member_import_from_the_command_line(tmp_path):
    out = tmp_path / "c"
    generate_crowd(CrowdSpec(name="c", size=3, female_percent=50, mix={"ansur2-white": 100}, seed=1), out,
                   formats=["obj"], gallery=False, contact_sheet=False)
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != ".crowdface.lock"}
    first, second = Crowd.load(out).ids[:2]
    runner = CliRunner()
    bad = tmp_path / "bad.csv"
    bad.write_text("id,value_mm\ng-op,abc\n")
    for source, message in ((bad, "line 2: abc is not a number"),
                            (tmp_path / "none.json", "cannot read"),
                            (tmp_path / "kinds.json", "one of them")):
        if source.name == "kinds.json":
            source.write_text(json.dumps({"measurements_mm": {"g-op": 200}, "landmarks_mm": {"n": [0, 0, 0]}}))
        result = runner.invoke(app, ["member", "import", str(out), second, str(source)])
        assert result.exit_code == 2 and message in result.output, result.output
    after = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != ".crowdface.lock"}
    assert after == before  # bad input changes nothing on disk
    good = tmp_path / "person.csv"
    good.write_text("id,value_mm\ng-op,201.5\neu-eu,157\n")
    result = runner.invoke(app, ["member", "import", str(out), second, str(good)])
    assert result.exit_code == 0, result.output
    crowd = Crowd.load(out)
    assert crowd.requested[1, crowd.column("g-op")] == 201.5 and crowd.requested[1, crowd.column("eu-eu")] == 157
    assert (out / "meshes" / f"{second}.obj").read_bytes() != before[f"{second}.obj"]  # its mesh follows
    assert (out / "meshes" / f"{first}.obj").read_bytes() == before[f"{first}.obj"]


def test_a_thesis_crowd_with_a_narrow_truncation_still_takes_an_imported_member():
    """The thesis sampler has no truncation of its own (only its bodies take the crowd's): a
    member imported into such a crowd is filled in by the landmark model at the default one,
    which its fit allows, not at the crowd's 1 SD, which it refuses."""
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import sample_crowd

    thesis = sample_crowd(CrowdSpec(name="t", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=3,
                                    sampler="thesis", truncate_sd=1.0))
    norms = thesis.norms_of(0)
    given = {"zy-zy": float(norms.mean[thesis.column("zy-zy")])}
    made, notes = edit.import_measurements(thesis, thesis.ids[0], given)
    assert not notes
    assert made.requested[0, thesis.column("zy-zy")] == pytest.approx(given["zy-zy"], abs=1e-4)
