"""Randomize facial measures: Off (thesis Fig. E.1): every face its population's mean for its
sex and age, everything else drawn as in a randomized crowd."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdface import edit
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.sampling import CrowdSampler
from crowdface.anthropometry.streams import MEASURE_STREAM
from crowdface.cli import app
from crowdface.crowd import CROWD_FILE, Crowd, CrowdSpec
from crowdface.errors import CrowdfaceError
from crowdface.geometry.basemesh import base_values
from crowdface.geometry.engine import face_engine
from crowdface.report.pages import write_report

MSET = load_measurement_set()
STRUCTURE = face_engine().landmark_structure
MIX = {"3dfn-eur": 50, "niosh2003-white": 50}
# The gaussian model's mean face meets its measured norms' means within 0.04 SD
# (LandmarkModel.mean_faces); the identities of one configuration hold to rounding.
MEAN_FACE_TOLERANCE_SD = 0.05
IDENTITY_TOLERANCE_MM = 1e-8
# The thesis sampler's mean is the norm's own mean on measured norms: only float rounding differs.
THESIS_TOLERANCE_MM = 1e-9
# One age for every member, so members of one population and sex share one mean face.
ONE_AGE = (30, 30)
SIZE = 40
SEED = 3


@pytest.fixture(scope="module")
def base():
    return base_values(None, None, MSET)


@pytest.fixture(scope="module")
def pops():
    return load_populations()


def sampler(base, pops, kind="gaussian", randomize_faces=True, ages=None) -> CrowdSampler:
    return CrowdSampler(SIZE, 50, MIX, SEED, kind, base, pops, structure=STRUCTURE, ages=ages,
                        randomize_faces=randomize_faces)


def measured(pops, pop_id: str, sex: str) -> np.ndarray:
    norms = pops[pop_id].measured(sex)
    return np.array([mid in norms and not norms[mid].derived for mid in MSET.ids])


def test_mean_members_of_a_group_at_one_age_are_its_models_mean_face(base, pops):
    cs = sampler(base, pops, randomize_faces=False, ages=ONE_AGE)
    draws = cs.members()
    column = {mid: k for k, mid in enumerate(MSET.ids)}
    y = {lid: 3 * MSET.landmark_index[lid] + 1 for lid in ("n", "gn")}
    for pop_id, sex in {(d.population, d.sex) for d in draws}:
        mine = [d for d in draws if (d.population, d.sex) == (pop_id, sex)]
        model = cs.model(pop_id, sex)
        X, values = model.mean_faces(np.array([float(ONE_AGE[0])]))
        for d in mine:
            np.testing.assert_array_equal(d.values, values[0])
            np.testing.assert_array_equal(d.landmarks, X[0])
        face = mine[0]
        # The values are the face's own measurements, so the sampler's identities hold.
        np.testing.assert_allclose(face.values, model.mset.measure(face.landmarks[None])[0], atol=IDENTITY_TOLERANCE_MM)
        flat = face.landmarks.reshape(-1)
        assert abs(face.values[column["v-gn"]] - face.values[column["v-n"]] - (flat[y["n"]] - flat[y["gn"]])) \
            < IDENTITY_TOLERANCE_MM
        # ... and on the measured norms it is their mean at its age.
        at_age = model.target_mean + model.age_response * (ONE_AGE[0] - model.reference_age)
        miss = np.abs(face.values - at_age) / model.target_sd
        rows = measured(pops, pop_id, sex)
        assert miss[rows].max() < MEAN_FACE_TOLERANCE_SD, MSET.ids[int(np.argmax(miss * rows))]


def test_the_thesis_samplers_mean_is_its_ranges_middle(base, pops):
    cs = sampler(base, pops, "thesis", randomize_faces=False)
    for d in cs.members():
        model = cs.model(d.population, d.sex)
        norms = pops[d.population].measured(d.sex)
        rows = measured(pops, d.population, d.sex)
        means = np.array([norms[mid].mean if rows[k] else np.nan for k, mid in enumerate(MSET.ids)])
        at_age = means + model.age_response * (d.age - model.reference_age)
        np.testing.assert_allclose(d.values[rows], at_age[rows], atol=THESIS_TOLERANCE_MM)


@pytest.mark.parametrize("kind", ["gaussian", "thesis"])
def test_same_seed_same_sexes_populations_and_ages(base, pops, kind):
    randomized = sampler(base, pops, kind).members()
    mean = sampler(base, pops, kind, randomize_faces=False).members()
    assert [(d.sex, d.population, d.age) for d in mean] == [(d.sex, d.population, d.age) for d in randomized]
    assert not np.allclose([d.values for d in mean], [d.values for d in randomized])


def test_a_re_roll_gives_the_mean_face_again(base, pops):
    cs = sampler(base, pops, randomize_faces=False)
    first, again = cs.member(5), cs.member(5, stream=MEASURE_STREAM + 1)
    np.testing.assert_array_equal(first.values, again.values)


def test_the_spec_field_is_a_bool_and_round_trips():
    spec = CrowdSpec(name="m", size=4, female_percent=50, mix=MIX, seed=1, randomize_faces=False)
    assert CrowdSpec.from_json(spec.as_json()) == spec
    older = {k: v for k, v in spec.as_json().items() if k != "randomize_faces"}
    assert CrowdSpec.from_json(older).randomize_faces is True
    for bad in ("no", 0, None):
        with pytest.raises(CrowdfaceError, match="randomize_faces"):
            CrowdSpec(name="m", size=4, female_percent=50, mix=MIX, seed=1, randomize_faces=bad)


runner = CliRunner()


def generate(out, *options) -> None:
    result = runner.invoke(app, ["generate", "--out", str(out), "--size", "12", "--mix",
                                 ",".join(f"{p}={v}" for p, v in MIX.items()), "--seed", str(SEED), "--no-meshes",
                                 "--quiet", *options])
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def crowds(tmp_path_factory):
    """The same request with randomized and with mean faces (--mean-faces), without meshes."""
    root = tmp_path_factory.mktemp("mean_faces")
    generate(root / "randomized")
    generate(root / "mean", "--mean-faces", "--ages", f"{ONE_AGE[0]}-{ONE_AGE[1]}")
    generate(root / "mean_any_age", "--mean-faces")
    return root


def test_the_cli_flag_is_saved_and_an_older_file_loads_as_randomized(crowds):
    assert Crowd.load(crowds / "mean").spec.randomize_faces is False
    assert Crowd.load(crowds / "randomized").spec.randomize_faces is True
    doc = json.loads((crowds / "mean" / CROWD_FILE).read_text())
    assert doc["spec"]["randomize_faces"] is False
    del doc["spec"]["randomize_faces"]
    older = crowds / "older"
    older.mkdir()
    (older / CROWD_FILE).write_text(json.dumps(doc))
    assert Crowd.load(older).spec.randomize_faces is True
    doc["spec"]["randomize_faces"] = "no"
    (older / CROWD_FILE).write_text(json.dumps(doc))
    with pytest.raises(CrowdfaceError, match="randomize_faces"):
        Crowd.load(older)


def test_generated_mean_faces_are_their_groups_and_the_rest_is_drawn_as_ever(crowds):
    randomized, mean = Crowd.load(crowds / "randomized"), Crowd.load(crowds / "mean_any_age")
    assert (mean.sexes, mean.member_populations) == (randomized.sexes, randomized.member_populations)
    np.testing.assert_array_equal(mean.ages, randomized.ages)
    np.testing.assert_array_equal(mean.nuance, randomized.nuance)
    assert [mean.look(i) for i in range(len(mean))] == [randomized.look(i) for i in range(len(mean))]
    one_age = Crowd.load(crowds / "mean")
    for group in set(one_age.groups):
        rows = [i for i, g in enumerate(one_age.groups) if g == group]
        assert len(rows) > 1 and (one_age.requested[rows] == one_age.requested[rows[0]]).all(), group
    i = 0
    rerolled = edit.reroll_member(one_age, one_age.ids[i], locked=["n-gn"])
    np.testing.assert_array_equal(rerolled.landmarks[i], one_age.landmarks[i])
    np.testing.assert_array_equal(rerolled.sampled[i], one_age.sampled[i])
    assert rerolled.rerolls[i] == 1


def test_the_report_says_the_faces_are_not_randomized(crowds):
    index = write_report(crowds / "mean_any_age")
    report = json.loads((index.parent / "report.json").read_text())
    assert report["crowd"]["randomize_faces"] is False and report["correlations"] == []
    assert report["fidelity"] and not any("sd_ratio" in r for r in report["fidelity"])
    assert "Facial measures are not randomized" in (index.parent / "report.md").read_text()
    assert not (index.parent / "histograms.png").exists()
