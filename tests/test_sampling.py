import numpy as np
import pytest

from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.geometry.basemesh import base_values
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.landmark_model import ASYMMETRY_LIMIT
from crowdface.anthropometry.sampling import CrowdSampler, cached_landmark_model, demographics, largest_remainder
from crowdface.geometry.engine import face_engine
from crowdface.errors import CrowdfaceError

MSET = load_measurement_set()


@pytest.fixture(scope="module")
def base():
    return base_values(None, None, load_measurement_set())


@pytest.fixture(scope="module")
def pops():
    return load_populations()


STRUCTURE = face_engine().landmark_structure


def sampler_for(n, female, mix, seed, sampler, base, pops, **kwargs):
    return CrowdSampler(n, female, mix, seed, sampler, base, pops, structure=STRUCTURE, **kwargs)


def draw(pops, base, pop_id, sex, n, sampler="gaussian", seed=1, ages=None, at_reference_age=True):
    """A sampler and its members' values, by default each as if at the records' own age (its
    values less its age's linear change: what the norms describe)."""
    cs = sampler_for(n, 100.0 if sex == "female" else 0.0, {pop_id: 100}, seed, sampler, base, pops, ages=ages)
    members = cs.members()
    X = np.array([m.values for m in members])
    if not at_reference_age:
        return cs, X
    model = cs.model(pop_id, sex)
    years = np.array([m.age for m in members]) - model.reference_age
    return cs, X - years[:, None] * model.age_response[None]


def test_largest_remainder_is_exact():
    assert largest_remainder(300, [40, 35, 25]) == [120, 105, 75]
    assert sum(largest_remainder(7, [1, 1, 1])) == 7
    table = demographics(301, 60, {"a": 40, "b": 35, "c": 25}, seed=3)
    assert sum(s == "female" for s, _ in table) == round(301 * 0.6)
    assert [sum(p == k for _, p in table) for k in "abc"] == largest_remainder(301, [40, 35, 25])


def measured_rows(pops, pop_id, sex):
    measured = pops[pop_id].measured(sex)
    return np.array([mid in measured and not measured[mid].derived for mid in MSET.ids])


@pytest.mark.parametrize("pop_id, sex", [("niosh2003-white", "male"), ("3dfn-eur", "female")])
def test_gaussian_crowd_matches_its_norms(pops, base, pop_id, sex):
    """20,000 members drawn member by member: every measured norm's mean and SD, and the
    individual records' correlations, within sampling error of the fit's (see the fit test)."""
    cs, X = draw(pops, base, pop_id, sex, 20000)
    model = cs.model(pop_id, sex)
    data = measured_rows(pops, pop_id, sex)
    z_mean = (X.mean(0) - model.target_mean) / model.target_sd
    sd_ratio = X.std(0) / model.target_sd
    # Sampling error at n = 20,000: 0.007 SD on a mean, 0.5 % on an SD; the fit's own miss
    # is at most 0.02 SD and 3.5 % (test_every_population_is_fitted).
    assert np.abs(z_mean[data]).max() < 0.02 + 4 * 0.007
    assert np.abs(sd_ratio[data] - 1).max() < 0.035 + 4 * 0.005
    from crowdface.anthropometry.populations import correlation_pairs
    pairs, _ = correlation_pairs(pops[pop_id], sex, pops)
    corr = np.corrcoef(X, rowvar=False)
    diffs = [abs(corr[MSET.ids.index(a), MSET.ids.index(b)] - r) for (a, b), r in pairs.items()]
    assert np.mean(diffs) < 0.05


def test_every_population_is_fitted(pops, base):
    """The fit of every shipped population and sex, on its own whitened sample of 8,192."""
    for pop_id, pop in pops.items():
        for sex in pop.sexes:
            _model, report = cached_landmark_model(pop, sex, base, MSET, pops, STRUCTURE, 3.0)
            data = measured_rows(pops, pop_id, sex)
            assert np.abs(report["mean_error_sd"][data]).max() < 0.02, (pop_id, sex)
            # 3.5 %: the symmetric factors give a pair's sides their pooled SD, and 3DFN women's
            # en-ex side SDs differ by 5.9 % (README, known limitations); all else is within 3 %.
            assert np.abs(report["sd_ratio"][data] - 1).max() < 0.035, (pop_id, sex)
            if np.isfinite(report["correlation_mae"]):
                assert report["correlation_mae"] < 0.05, (pop_id, sex)


def test_a_member_is_its_landmarks(pops, base):
    cs = sampler_for(30, 50, {"3dfn-eur": 50, "ansur2-black": 50}, 4, "gaussian", base, pops)
    for m in cs.members():
        values = cs.model(m.population, m.sex).measure(m.landmarks[None])[0]
        assert np.array_equal(values, m.values)
        # Left and right mirror each other but for the bounded asymmetry; midline stays on x = 0.
        assert np.abs(m.landmarks[MSET.midline, 0]).max() < 1e-9


@pytest.mark.parametrize("sampler", ["gaussian", "thesis"])
def test_asymmetry_is_bounded(pops, base, sampler):
    _cs, X = draw(pops, base, "3dfn-eur", "male", 2000, sampler, at_reference_age=False)
    for m in MSET.measurements:
        if m.side == "l":
            left, right = X[:, MSET.ids.index(m.id)], X[:, MSET.ids.index(m.pair)]
            asym = np.abs(left - right) / np.maximum(left, right)
            assert asym.max() <= ASYMMETRY_LIMIT + 1e-12, m.id
            assert asym.mean() > 0.002  # some asymmetry is kept


def test_gaussian_truncation(pops, base):
    """+/- k applies to the model's factors and to every measurement, about its mean at the
    member's age."""
    def z_of(truncate_sd):
        cs = sampler_for(3000, 0, {"3dfn-eur": 100}, 5, "gaussian", base, pops, truncate_sd=truncate_sd)
        members = cs.members()
        model = cs.model("3dfn-eur", "male")
        centre = model.bound_mean + (np.array([m.age for m in members]) - model.reference_age)[:, None] * model.age_response
        return (np.array([m.values for m in members]) - centre) / model.bound_sd

    assert np.abs(z_of(2.0)).max() <= 2.0 + 1e-9
    assert np.abs(z_of(3.0)).max() > 2.0


def test_a_truncation_too_narrow_to_fit_is_refused_in_its_own_words(pops, base):
    """At +/- 1 SD a handful of the faces the model draws keep all 74 measurements inside: too
    few to fit their correlations, and the fit says so, naming --truncate, instead of making
    a model of NaNs (the crowd then failed on 'landmarks must be (N, 64, 3) finite mm')."""
    cs = sampler_for(4, 50, {"3dfn-eur": 100}, 5, "gaussian", base, pops, truncate_sd=1.0)
    with pytest.raises(CrowdfaceError, match=r"truncation \(--truncate\) 1: .* \d+ keep all 74 measurements within \+/- 1 SD; more than 74"):
        cs.members()


def test_thesis_sampler_follows_its_rules(pops, base):
    cs, X = draw(pops, base, "3dfn-eur", "female", 9000, "thesis")
    measured = pops["3dfn-eur"].measured("female")
    for mid in ("en-en", "ch-ch", "n-gn", "zy-zy"):  # unpaired, so untouched by the asymmetry step
        k = MSET.ids.index(mid)
        mu, sd = measured[mid].mean, measured[mid].sd
        z = (X[:, k] - mu) / sd
        assert z.min() >= -1 - 1e-9 and z.max() <= 1 + 1e-9
        low, mid_band, high = (z < -1 / 3).mean(), (np.abs(z) <= 1 / 3).mean(), (z > 1 / 3).mean()
        assert low == pytest.approx(2 / 9, abs=0.015)
        assert mid_band == pytest.approx(5 / 9, abs=0.015)
        assert high == pytest.approx(2 / 9, abs=0.015)
        # 5/9 uniform on +/-1/3 and 4/9 uniform on 1/3..1: SD = sqrt(57/243) = 0.484 SD.
        assert z.std() == pytest.approx(np.sqrt(57 / 243), abs=0.01)
    # A measure without data: base value x the region's average PDM..PIM.
    k = MSET.ids.index("v-tr")
    head = [i for i, n in measured.items() if MSET.get(i).region == "head"]
    pim = np.mean([(measured[i].mean + measured[i].sd) / measured[i].mean for i in head])
    pdm = np.mean([(measured[i].mean - measured[i].sd) / measured[i].mean for i in head])
    assert X[:, k].min() >= base["v-tr"] * pdm - 1e-9
    assert X[:, k].max() <= base["v-tr"] * pim + 1e-9


@pytest.mark.parametrize("sampler", ["gaussian", "thesis"])
def test_same_seed_same_crowd_however_chunked(pops, base, sampler):
    mix = {"3dfn-eur": 50, "ansur2-asian": 50}
    a = sampler_for(40, 55, mix, 99, sampler, base, pops)
    whole = [m.values for m in a.members()]
    b = sampler_for(40, 55, mix, 99, sampler, base, pops)
    chunked = [m.values for m in b.members(range(0, 13))] + [m.values for m in b.members(range(13, 40))]
    c = sampler_for(40, 55, mix, 99, sampler, base, pops)
    one_by_one = [c.member(i).values for i in reversed(range(40))][::-1]
    for x, y, z in zip(whole, chunked, one_by_one):
        assert np.array_equal(x, y) and np.array_equal(x, z)
    d = sampler_for(40, 55, mix, 100, sampler, base, pops)
    assert not np.array_equal(whole[0], d.member(0).values)


def test_model_cache_returns_the_same_model(pops, base):
    first, report = cached_landmark_model(pops["ansur2-white"], "female", base, MSET, pops, STRUCTURE, 3.0)
    again, report_again = cached_landmark_model(pops["ansur2-white"], "female", base, MSET, pops, STRUCTURE, 3.0)
    for name in first.ARRAYS:
        assert np.array_equal(getattr(first, name), getattr(again, name)), name
    assert np.array_equal(report["mean_error_sd"], report_again["mean_error_sd"])


def test_asymmetry_strength_scales_the_left_right_difference(pops, base):
    def pair_ratios(strength):
        cs = sampler_for(400, 0, {"3dfn-eur": 100}, 8, "gaussian", base, pops, asymmetry=strength)
        X = np.array([m.values for m in cs.members()])
        L, R = X[:, MSET.left_rows], X[:, MSET.right_rows]
        return np.abs(L - R) / np.maximum(L, R)

    full, half, none = pair_ratios(1.0), pair_ratios(0.5), pair_ratios(0.0)
    # Strength 0 leaves only the population's own left/right differences (3DFN's side means
    # and side SDs, within the limit); the drawn asymmetry comes on top, within the limit
    # times the strength, and the total stays within the limit.
    assert max(none.max(), half.max(), full.max()) <= ASYMMETRY_LIMIT + 1e-12
    assert np.abs(full - none).max() <= ASYMMETRY_LIMIT + 1e-9
    assert np.abs(half - none).max() <= ASYMMETRY_LIMIT / 2 + 1e-9
    assert 0.5 * np.abs(full - none).mean() < np.abs(half - none).mean() < np.abs(full - none).mean()


def test_asymmetry_strength_is_checked():
    from crowdface.crowd import CrowdSpec
    from crowdface.errors import CrowdfaceError

    for bad in (1.5, -0.1, float("nan")):
        with pytest.raises(CrowdfaceError, match="--asymmetry"):
            CrowdSpec(name="a", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=1, asymmetry=bad)
