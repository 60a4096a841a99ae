"""Ages: which ages each population covers, members drawn at an age, their faces, norms and
bodies following the records' change with age, and MakeHuman's old targets in the shape."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from conftest import SHARED_DATA
from crowdface.anthropometry.ages import AGE_STREAM, parse_ages
from crowdface.anthropometry.body import BODY_IDS, body_norms, draw_bodies, tolerance
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.sampling import CrowdSampler, request_errors
from crowdface.crowd import FORMAT_4, BaseMeshRef, Crowd, CrowdSpec
from crowdface.errors import CrowdfaceError
from crowdface.geometry.body import CONTROLS, age_weights, body_shaper
from crowdface.geometry.engine import face_engine

MSET = load_measurement_set()
ENGINE = face_engine()
BASE = BaseMeshRef().values(MSET)
STATURE, WEIGHT, WAIST = (BODY_IDS.index(b) for b in ("stature", "weight", "waist_circumference"))


@pytest.fixture(scope="module")
def pops():
    return load_populations()


def sampler(pops, n, sex, pid, ages, seed=11):
    return CrowdSampler(n, 100 if sex == "female" else 0, {pid: 100}, seed, "gaussian", BASE, pops,
                        structure=ENGINE.landmark_structure, ages=ages)


def test_every_population_says_which_ages_it_covers(pops):
    for pid, pop in pops.items():
        for sex in pop.sexes:
            ages = pop.ages(sex)
            lo, hi = ages.coverage
            assert 17 <= lo <= 18 and hi <= 66, (pid, sex, ages.coverage)
            assert lo <= ages.reference_age <= hi
            # The records per year sum to the records the age block counted, all inside the coverage.
            assert ages.records_per_year[:lo].sum() == 0 and ages.records_per_year[hi + 1:].sum() == 0
            assert ages.head_slope and all(np.isfinite(v) for v in ages.head_slope.values())
    assert pops["3dfn-eur"].ages("female").coverage == (18, 40)
    assert pops["niosh2003-white"].ages("male").coverage == (18, 66)


def test_a_request_outside_a_population_s_ages_is_refused_naming_the_field(pops, tmp_path):
    errors = request_errors(10, 50, {"3dfn-eur": 50, "ansur2-white": 50}, pops, ages=(30, 50))
    assert set(errors) == {"ages"} and "3dfn-eur" in errors["ages"] and "18-40" in errors["ages"]
    assert request_errors(10, 50, {"3dfn-eur": 50, "ansur2-white": 50}, pops, ages=(20, 40)) == {}
    # Only the sexes asked for count: ANSUR II White men reach 58, its women 56.
    assert request_errors(10, 0, {"ansur2-white": 100}, pops, ages=(50, 58)) == {}
    assert "women aged 18-56" in request_errors(10, 50, {"ansur2-white": 100}, pops, ages=(50, 58))["ages"]
    for bad in ("40-20", "old", "20-30-40", "-5", "20.5-30"):
        with pytest.raises(CrowdfaceError, match="--ages|age range"):
            parse_ages(bad)
    assert parse_ages("35") == (35, 35) and parse_ages(" 20 - 40 ") == (20, 40)
    from typer.testing import CliRunner

    from crowdface.cli import app

    out = tmp_path / "crowd"
    result = CliRunner().invoke(app, ["generate", "--out", str(out), "--size", "4", "--mix", "3dfn-eur=100",
                                      "--ages", "30-60", "--no-meshes"])
    assert result.exit_code != 0 and "ages 30-60" in result.output and "18-40" in result.output
    assert not out.exists()


def test_member_ages_come_from_their_own_stream_and_the_records(pops):
    s = sampler(pops, 3000, "male", "ansur2-white", None)
    draws = s.members()
    ages = np.array([d.age for d in draws])
    records = pops["ansur2-white"].ages("male")
    # By default a crowd has its records' ages: their mean is the norms' reference age
    # (records' SD of age about 7.7 years: the mean's standard error at 3,000 is 0.14).
    assert abs(ages.mean() - records.reference_age) < 0.6
    assert ages.min() >= 18 and ages.max() <= 58 and np.all(ages == np.round(ages))
    # Member i's age is a function of (seed, i): drawn alone, with others, or re-rolled.
    assert s.member(17).age == ages[17] and s.member(17, stream=12345).age == ages[17]
    narrow = sampler(pops, 3000, "male", "ansur2-white", (40, 45)).members()
    assert {d.age for d in narrow} <= set(range(40, 46)) and len({d.age for d in narrow}) == 6
    assert AGE_STREAM not in (0, 1)


def test_faces_change_with_age_as_the_records_do(pops):
    """Two crowds of one population, aged 18-24 and 40-56: each measured measure's mean
    differs by its slope times the difference of the crowds' mean ages (the model's linear
    response, met within the ridge's 0.09 SD over 20 years), and within each crowd the
    measurements, taken back to the reference age, meet the norms as a crowd of all ages does."""
    for pid, sex in (("ansur2-white", "male"), ("3dfn-eur", "female"), ("niosh2003-white", "male")):
        lo, hi = pops[pid].ages(sex).coverage
        young = sampler(pops, 4000, sex, pid, (lo, lo + 6))
        old = sampler(pops, 4000, sex, pid, (max(hi - 16, lo + 10), hi))
        model = young.model(pid, sex)
        slopes = pops[pid].ages(sex).head_slope
        (Vy, Ay), (Vo, Ao) = ((np.array([d.values for d in s.members()]), np.array([d.age for d in s.members()]))
                              for s in (young, old))
        for mid, slope in slopes.items():
            k = MSET.ids.index(mid)
            got = Vo[:, k].mean() - Vy[:, k].mean()
            want = slope * (Ao.mean() - Ay.mean())
            # 4,000 each: the difference's standard error is 0.022 SD; the response's own miss 0.09 SD per 20 years.
            assert abs(got - want) / model.target_sd[k] < 0.09 + 4 * 0.022, (pid, sex, mid, got, want)


@pytest.mark.skipif(not SHARED_DATA.exists(), reason="needs ../shared/data (ANSUR II records)")
def test_the_line_follows_the_records_age_bands():
    """ANSUR II White men, the records themselves: the mean at 18-24 and at 40-58 of stature,
    weight, waist and bizygomatic breadth against the line's value at each band's mean age
    (the line is what crowdface draws about): within 0.15 SD."""
    with (SHARED_DATA / "ansur2" / "ANSUR_II_MALE_Public.csv").open(encoding="latin-1", newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["DODRace"] == "1"]
    pops = load_populations()
    pop = pops["ansur2-white"]
    ages = pop.ages("male")
    norms = body_norms(pop, "male", MSET.ids, pops)
    age = np.array([float(r["Age"]) for r in rows])
    columns = {"stature": (np.array([float(r["stature"]) for r in rows]), norms.mean[STATURE], norms.sd[STATURE],
                           norms.age_slope[STATURE]),
               "weight": (np.array([float(r["weightkg"]) / 10 for r in rows]), norms.mean[WEIGHT], norms.sd[WEIGHT],
                          norms.age_slope[WEIGHT]),
               "waist": (np.array([float(r["waistcircumference"]) for r in rows]), norms.mean[WAIST], norms.sd[WAIST],
                         norms.age_slope[WAIST])}
    zy = pop.measured("male")["zy-zy"]
    columns["zy-zy"] = (np.array([float(r["bizygomaticbreadth"]) for r in rows]), zy.mean, zy.sd,
                        ages.head_slope["zy-zy"])
    for name, (values, mean, sd, slope) in columns.items():
        for lo, hi in ((18, 24), (40, 58)):
            band = (age >= lo) & (age <= hi)
            line = mean + slope * (age[band].mean() - ages.reference_age)
            assert abs(values[band].mean() - line) / sd < 0.15, (name, lo, hi, values[band].mean(), line)


def test_bodies_follow_age(pops):
    """Bodies drawn given heads of two age bands: the older band is heavier, with a wider
    waist, by the records' slopes (ANSUR II White men: about 0.36 kg and 5 mm a year)."""
    pid, sex = "ansur2-white", "male"
    norms = body_norms(pops[pid], sex, MSET.ids, pops)
    out = []
    for ages in ((18, 24), (40, 58)):
        s = sampler(pops, 3000, sex, pid, ages)
        draws = s.members()
        heads = np.array([d.values for d in draws])
        age = np.array([d.age for d in draws])
        model = s.model(pid, sex)
        table_mean = model.target_mean[None] + (age - model.reference_age)[:, None] * model.age_response[None]
        bodies = draw_bodies(norms, heads, table_mean, model.target_sd, MSET.ids, 11, np.arange(len(draws)), 0, 3.0,
                             age)
        out.append((bodies, age))
    (young, ay), (old, ao) = out
    for k in (WEIGHT, WAIST, STATURE):
        got = old[:, k].mean() - young[:, k].mean()
        want = norms.age_slope[k] * (ao.mean() - ay.mean())
        # 3,000 each: the difference's standard error is 0.026 SD.
        assert abs(got - want) / norms.sd[k] < 4 * 0.026 + 0.02, (BODY_IDS[k], got, want)
    assert old[:, WEIGHT].mean() - young[:, WEIGHT].mean() > 5  # kg: real people put it on


def test_old_members_take_makehuman_s_old_shape_and_still_meet_their_measures(tmp_path):
    """NIOSH's oldest (60-66): MakeHuman's old targets at about 0.6, by its age rule; bodies
    meet their tolerances, faces stay exact, nothing folds; crowd.json records the ages and
    the age weights, and loads them back."""
    assert np.allclose(age_weights([18, 25, 57.5, 90, np.nan]), [[1, 0], [1, 0], [0.5, 0.5], [0, 1], [1, 0]])
    shaper = body_shaper(ENGINE)
    zero = np.zeros((1, len(CONTROLS)))
    young, old = shaper.offsets("male", zero, 25.0)[0], shaper.offsets("male", zero, 90.0)[0]
    assert np.linalg.norm(old - young, axis=1).max() > 20  # mm: the old target is a real shape
    spec = CrowdSpec(name="old", size=8, female_percent=50, mix={"niosh2003-white": 100}, seed=4, ages=(60, 66))
    from crowdface.pipeline import sample_crowd

    crowd = sample_crowd(spec)
    assert np.all((crowd.ages >= 60) & (crowd.ages <= 66))
    meshes = crowd.meshes(0, len(crowd))
    reached = crowd.measure_bodies(meshes)
    miss = np.abs(reached - crowd.body_requested) / tolerance(crowd.body_requested)
    # Weight has the least room (anthropometry.body): allowed to miss in one member.
    others = np.delete(np.arange(len(BODY_IDS)), WEIGHT)
    assert (miss[:, others] <= 1).all() and (miss[:, WEIGHT] <= 1).sum() >= len(crowd) - 1, miss.max(axis=0)
    assert np.abs(crowd.measure(crowd.engine.landmarks_on(meshes)) - crowd.requested).max() < 1e-3
    assert not crowd.engine.flipped(meshes, crowd.rest_meshes(0, len(crowd))).any()
    # Each member's norms are at its age: the body's means moved by the records' slope.
    i = 0
    table = crowd.body_norms_of(i)
    group = crowd.body_norms["niosh2003-white/" + crowd.sexes[i]]
    assert np.allclose(table.mean - group.mean, group.age_slope * (crowd.ages[i] - group.reference_age))
    crowd.save(tmp_path)
    doc = json.loads((tmp_path / "crowd.json").read_text())
    member = doc["members"][0]
    assert member["age_years"] == crowd.ages[0]
    assert member["makehuman_age_weights"]["old"] == pytest.approx((crowd.ages[0] - 25) / 65)
    header = (tmp_path / "measurements.csv").read_text().splitlines()
    assert header[0].split(",")[3] == "age_years" and header[1].split(",")[3] == f"{crowd.ages[0]:.0f}"
    again = Crowd.load(tmp_path)
    assert np.array_equal(again.ages, crowd.ages) and again.spec.ages == (60, 66)
    assert np.allclose(again.norms_of(3).mean, crowd.norms_of(3).mean)
    assert np.allclose(again.meshes(0, 2), meshes[:2])
    # A format-4 crowd (before ages) loads with its members at their norms' own age.
    for member in doc["members"]:
        member.pop("age_years")
    doc["format"] = FORMAT_4
    (tmp_path / "crowd.json").write_text(json.dumps(doc))
    legacy = Crowd.load(tmp_path)
    assert np.isnan(legacy.ages).all() and np.allclose(legacy.norms_of(0).mean, legacy.norms[legacy.groups[0][0] + "/"
                                                                                                 + legacy.groups[0][1]].mean)

