import json

import numpy as np
import pytest

from crowdface.errors import CrowdfaceError
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.geometry.basemesh import base_values
from crowdface.anthropometry.populations import complete_norms, import_table, load_populations, read_population


def test_shipped_populations_cover_every_source_group():
    pops = load_populations()
    assert "3dfn-eur" in pops
    assert {"ansur2-white", "ansur2-black", "ansur2-hispanic", "niosh2003-white", "niosh2003-african-american",
            "niosh2003-hispanic", "niosh2003-other"} <= set(pops)
    for pop in pops.values():
        assert set(pop.sexes) == {"female", "male"}
        assert pop.citation and pop.age_range


def test_every_number_has_a_source_or_a_rule():
    pops = load_populations()
    base = base_values(None, None, load_measurement_set())
    mset = load_measurement_set()
    for pop in pops.values():
        for sex in pop.sexes:
            norms = complete_norms(pop, sex, base, mset, pops)
            assert set(norms) == set(mset.ids)
            for mid, n in norms.items():
                assert n.mean > 0 and 0 < n.sd < n.mean
                assert n.source
                if n.derived:
                    assert n.method in ("transfer", "rule", "convention") and "derived" in n.source
                if not n.derived or n.method == "convention":
                    assert mid in pop.sexes[sex]["stats"]
                    assert n.technique and n.method


def test_bone_pressed_gonion_is_converted_to_the_skin_convention():
    pop = load_populations()["3dfn-eur"]
    published = pop.sexes["male"]["stats"]["go-go"]
    norm = pop.measured("male")["go-go"]
    offset = published["to_skin_convention_mm"]["offset"]
    assert 10 < offset < 20  # NIOSH reads about 15 mm wider at the skin
    assert norm.mean == pytest.approx(published["mean"] + offset) and norm.derived and norm.method == "convention"


def test_sellion_measures_are_kept_apart_from_nasion_ones():
    pops = load_populations()
    niosh = pops["niosh2003-white"].sexes["male"]["stats"]
    assert "se-gn" in niosh and "n-gn" not in niosh  # menton-sellion is not relabelled as n-gn
    assert "15 mm" in niosh["go-go"]["technique"]


def test_correlations_from_individual_records_are_valid():
    for pid in ("ansur2-white", "niosh2003-white"):
        pop = load_populations()[pid]
        for block in pop.sexes.values():
            m = np.array(block["correlation"]["matrix"])
            assert np.allclose(m, m.T) and np.allclose(np.diag(m), 1)
            assert np.linalg.eigvalsh(m).min() > -1e-6


def test_import_of_a_farkas_shaped_table(tmp_path):
    table = tmp_path / "farkas.csv"
    table.write_text("group,sex,measure,mean,sd,source\n"
                     "Testland,male,en-en,33.1,2.4,Farkas 2005 Table 2\n"
                     "Testland,female,en-en,31.0,2.1,Farkas 2005 Table 2\n"
                     "Testland,male,ch-ch,51.0,3.1,Farkas 2005 Table 5\n")
    written = import_table(table, tmp_path / "pops")
    assert len(written) == 1
    pop = read_population(written[0])
    assert pop.id == "farkas2005-testland"
    assert pop.sexes["male"]["stats"]["en-en"]["mean"] == 33.1


@pytest.mark.parametrize("body, message", [
    ("group,sex,measure,mean\nA,male,en-en,33\n", "missing column"),
    ("group,sex,measure,mean,sd,source\nA,robot,en-en,33,2,x\n", "not female/male"),
    ("group,sex,measure,mean,sd,source\nA,male,nose-size,33,2,x\n", "unknown measurement"),
    ("group,sex,measure,mean,sd,source\nA,male,en-en,big,2,x\n", "must be numbers"),
    ("group,sex,measure,mean,sd,source\nA,male,en-en,-3,2,x\n", "positive"),
    ("group,sex,measure,mean,sd,source\nA,male,en-en,33,2,\n", "needs a source"),
    ("group,sex,measure,mean,sd,source\n", "no rows"),
])
def test_malformed_import_tables_are_refused(tmp_path, body, message):
    table = tmp_path / "bad.csv"
    table.write_text(body)
    with pytest.raises(CrowdfaceError, match=message):
        import_table(table, tmp_path / "pops")
    assert not (tmp_path / "pops").exists() or not list((tmp_path / "pops").iterdir())


def test_corrupt_population_file_is_named(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    with pytest.raises(CrowdfaceError, match="broken.json"):
        read_population(bad)
    bad.write_text(json.dumps({"format": "crowdface-population/1", "id": "x", "label": "x",
                               "sexes": {"male": {"stats": {"en-en": {"mean": -1, "sd": 2}}}}}))
    with pytest.raises(CrowdfaceError, match="positive mean"):
        read_population(bad)


@pytest.mark.parametrize("body, prefix, message", [
    ("group,sex,measure,mean,sd,source\nA,male,en-en,31,10.5,x\n", "farkas2005", "over a third"),
    ("group,sex,measure,mean,sd,source\nEUR,male,en-en,31,2,x\n", "3dfn", "already installed"),  # shipped 3dfn-eur
    ("group,sex,measure,mean,sd,source\nA,male,en-en,31,2,x\n", "../../x", "--prefix"),
    ("group,sex,measure,mean,sd,source\nSouth Asia,male,en-en,31,2,x\nsouth-asia,male,en-en,30,2,x\n", "farkas2005",
     "both become"),
    ("group,sex,measure,mean,sd,source\nGood,male,en-en,31,2,x\nBad,male,en-en,31,2,\n", "farkas2005", "source"),
])
def test_imports_are_all_or_nothing_and_never_shadow_or_escape(tmp_path, body, prefix, message):
    table = tmp_path / "t.csv"
    table.write_text(body)
    with pytest.raises(CrowdfaceError, match=message):
        import_table(table, tmp_path / "pops", prefix)
    assert not (tmp_path / "pops").exists() or not list((tmp_path / "pops").iterdir())
    assert not list(tmp_path.parent.glob("x-*.json"))


def test_replace_is_explicit(tmp_path):
    table = tmp_path / "t.csv"
    table.write_text("group,sex,measure,mean,sd,source\nEUR,male,en-en,31,2,Farkas 2005 Table 2\n")
    written = import_table(table, tmp_path / "pops", "3dfn", replace=True)
    assert [p.name for p in written] == ["3dfn-eur.json"]
    assert read_population(written[0]).sexes["male"]["stats"]["en-en"]["mean"] == 31

