import numpy as np
import pytest

from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.geometry.basemesh import base_values
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.sampling import (ASYMMETRY_LIMIT, CrowdSampler, GaussianModel, chain_structure, demographics,
                                largest_remainder)

MSET = load_measurement_set()


@pytest.fixture(scope="module")
def base():
    return base_values(None, None, load_measurement_set())


@pytest.fixture(scope="module")
def pops():
    return load_populations()


def draw(pops, base, pop_id, sex, n, sampler="gaussian", seed=1):
    cs = CrowdSampler(n, 100.0 if sex == "female" else 0.0, {pop_id: 100}, seed, sampler, base, pops)
    members = cs.members()
    return cs, np.array([m.values for m in members])


def test_largest_remainder_is_exact():
    assert largest_remainder(300, [40, 35, 25]) == [120, 105, 75]
    assert sum(largest_remainder(7, [1, 1, 1])) == 7
    table = demographics(301, 60, {"a": 40, "b": 35, "c": 25}, seed=3)
    assert sum(s == "female" for s, _ in table) == round(301 * 0.6)
    assert [sum(p == k for _, p in table) for k in "abc"] == largest_remainder(301, [40, 35, 25])


def chained_measures(model):
    n_vars = int(model.variable_of.max()) + 1
    H, latent, cycle_vars, _ = chain_structure(MSET, model.variable_of, n_vars)
    return {MSET.ids[k] for k in range(len(MSET)) if model.variable_of[k] in set(cycle_vars)}


@pytest.mark.parametrize("pop_id, sex", [("niosh2003-white", "male"), ("3dfn-eur", "female")])
def test_gaussian_crowd_matches_its_norms(pops, base, pop_id, sex):
    cs, X = draw(pops, base, pop_id, sex, 20000)
    model = cs.model(pop_id, sex)
    chained = chained_measures(model)
    mean, sd = X.mean(0), X.std(0, ddof=1)
    target_mean, target_sd = model.model_mean(), model.model_sd()
    for k, mid in enumerate(MSET.ids):
        norm = model.norms[mid]
        if mid not in chained:
            # Off the additive identities the model is the norm itself.
            assert target_mean[k] == pytest.approx(norm.mean, abs=1e-9)
            assert target_sd[k] == pytest.approx(norm.sd, rel=0.01)
        assert abs(mean[k] - target_mean[k]) < 0.05 * target_sd[k], mid
        assert abs(sd[k] / target_sd[k] - 1) < 0.05, mid
    # The population's own correlations (individual records, or the borrowed ones).
    from crowdface.anthropometry.populations import correlation_pairs
    pairs, _source = correlation_pairs(pops[pop_id], sex, pops)
    corr = np.corrcoef(X, rowvar=False)
    checked = 0
    for (a, b), r in pairs.items():
        if a in chained or b in chained or a[:-2] == b[:-2]:
            continue
        ia, ib = MSET.ids.index(a), MSET.ids.index(b)
        assert abs(corr[ia, ib] - r) < 0.05, (a, b)
        checked += 1
    assert checked >= 20


def test_gaussian_identities_hold_exactly(pops, base):
    _cs, X = draw(pops, base, "ansur2-black", "female", 500)
    v = {mid: X[:, k] for k, mid in enumerate(MSET.ids)}
    np.testing.assert_allclose(v["v-gn"], v["v-n"] + v["n-gn"], atol=1e-8)
    np.testing.assert_allclose(v["n-sto"], v["n-sn"] + v["sn-sto"], atol=1e-8)
    np.testing.assert_allclose(v["sn-sto"], v["sn-ls"] + v["ls-sto"], atol=1e-8)
    np.testing.assert_allclose(v["sto-sl"], v["sto-li"] + v["li-sl"], atol=1e-8)
    np.testing.assert_allclose(v["n-gn"], v["n-se"] + v["se-gn"], atol=1e-8)
    for side in "lr":
        np.testing.assert_allclose(v[f"os-or_{side}"], v[f"os-ps_{side}"] + v[f"ps-pi_{side}"] + v[f"pi-or_{side}"],
                                   atol=1e-8)
        np.testing.assert_allclose(v[f"os-or_{side}"], v[f"p-os_{side}"] + v[f"p-or_{side}"], atol=1e-8)


@pytest.mark.parametrize("sampler", ["gaussian", "thesis"])
def test_asymmetry_is_bounded(pops, base, sampler):
    _cs, X = draw(pops, base, "3dfn-eur", "male", 2000, sampler)
    for m in MSET.measurements:
        if m.side == "l":
            left, right = X[:, MSET.ids.index(m.id)], X[:, MSET.ids.index(m.pair)]
            asym = np.abs(left - right) / np.maximum(left, right)
            assert asym.max() <= ASYMMETRY_LIMIT + 1e-12, m.id
            assert asym.mean() > 0.002  # some asymmetry is kept


def test_gaussian_truncation(pops, base):
    cs = CrowdSampler(3000, 0, {"3dfn-eur": 100}, 5, "gaussian", base, pops, truncate_sd=2.0)
    X = np.array([m.values for m in cs.members()])
    model = cs.model("3dfn-eur", "male")
    z = (X - model.model_mean()) / model.model_sd()
    wide = CrowdSampler(3000, 0, {"3dfn-eur": 100}, 5, "gaussian", base, pops, truncate_sd=6.0)
    zw = (np.array([m.values for m in wide.members()]) - model.model_mean()) / model.model_sd()
    # Within k along every principal axis: single measures beyond k SD become rare and bounded.
    assert (np.abs(z) > 2.0).mean() < 0.6 * (np.abs(zw) > 2.0).mean()
    assert np.abs(z).max() < 3.5 < np.abs(zw).max()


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
    a = CrowdSampler(40, 55, mix, 99, sampler, base, pops)
    whole = [m.values for m in a.members()]
    b = CrowdSampler(40, 55, mix, 99, sampler, base, pops)
    chunked = [m.values for m in b.members(range(0, 13))] + [m.values for m in b.members(range(13, 40))]
    c = CrowdSampler(40, 55, mix, 99, sampler, base, pops)
    one_by_one = [c.member(i).values for i in reversed(range(40))][::-1]
    for x, y, z in zip(whole, chunked, one_by_one):
        assert np.array_equal(x, y) and np.array_equal(x, z)
    d = CrowdSampler(40, 55, mix, 100, sampler, base, pops)
    assert not np.array_equal(whole[0], d.member(0).values)


def test_model_is_positive_definite_for_every_population(pops, base):
    for pop in pops.values():
        for sex in pop.sexes:
            m = GaussianModel.build(pop, sex, base, MSET, pops)
            latent = m.factor @ m.factor.T
            w = np.linalg.eigvalsh(latent)
            assert w.min() > 0, (pop.id, sex)  # every latent direction has variance: a proper normal
            assert np.allclose(m.cov, m.H @ latent @ m.H.T)  # the measures' covariance is its image
            assert np.linalg.eigvalsh(m.cov).min() > -1e-9 * w.max()  # PSD (singular along the identities)
            assert np.all(m.model_mean() > 0) and np.all(m.model_sd() > 0)


def test_model_cache_returns_the_same_model(pops, base):
    first = GaussianModel.cached(pops["ansur2-white"], "female", base, MSET, pops)
    again = GaussianModel.cached(pops["ansur2-white"], "female", base, MSET, pops)
    built = GaussianModel.build(pops["ansur2-white"], "female", base, MSET, pops)
    for name in GaussianModel.ARRAYS:
        assert np.array_equal(getattr(first, name), getattr(again, name))  # the cache hands back what it stored
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    assert np.array_equal(first.sample(rng_a, 3.0), again.sample(rng_b, 3.0))
    # A fresh build describes the same distribution. (Not the same factor to the bit: the chain
    # fit stops at a tolerance and its path depends on rounding, a known limitation.)
    np.testing.assert_allclose(first.model_mean(), built.model_mean(), rtol=1e-9)
    np.testing.assert_allclose(first.model_sd(), built.model_sd(), rtol=1e-3)
    np.testing.assert_allclose(first.cov, built.cov, atol=0.02 * np.abs(built.cov).max())
