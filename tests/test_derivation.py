"""scripts/derive_populations.py on a synthetic copy of the data folder, and on the real one where it exists.

The fixture's rows are invented; the expected numbers are recomputed here straight from its CSV rows, so a
change to the script's arithmetic, filters or unit handling shows up without the real data."""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from crowdface.anthropometry.populations import PACKAGED_DIR, read_population

from conftest import SHARED_DATA

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "shared_data_mini"
# The fixture has 4-6 subjects per group and sex; 4 keeps most groups and drops the few smaller ones.
MIN_N = 4


def load_script():
    spec = importlib.util.spec_from_file_location("derive_populations", ROOT / "scripts" / "derive_populations.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


dp = load_script()
# Only the fields the fixture carries: the script rightly refuses a 3DFN table that lacks one.
FIXTURE_TDFN = ("maxcranwidth", "mandwidth", "nasalwidth")


@pytest.fixture(scope="module")
def derived(tmp_path_factory):
    out = tmp_path_factory.mktemp("populations")
    pops = dp.derive_populations(FIXTURE, min_group_n=MIN_N,
                                 tdfn_fields={f: dp.TDFN_FIELDS[f] for f in FIXTURE_TDFN})
    paths = dp.write_populations(pops, out)
    # Read back what was written, so the checks cover the JSON files and not just the dicts.
    return {p.stem: json.loads(p.read_text()) for p in paths}


def rows_of(path: Path, encoding: str = "utf-8") -> list[dict]:
    with path.open(encoding=encoding, newline="") as handle:
        return list(csv.DictReader(handle))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def niosh_value(text: str) -> float:
    x = float(text.replace(",", ""))
    return math.nan if x == -9999 else x


def assert_stat(stat: dict, values: np.ndarray):
    assert stat["n"] == len(values)
    assert stat["mean"] == pytest.approx(values.mean(), abs=6e-4)
    assert stat["sd"] == pytest.approx(values.std(ddof=1), abs=6e-4)


def test_fixture_derivation_covers_the_expected_populations(derived):
    assert set(derived) == {"3dfn-eur", "ansur2-white", "ansur2-black", "ansur2-hispanic", "ansur2-asian",
                            "niosh2003-white", "niosh2003-african-american", "niosh2003-hispanic", "niosh2003-other"}
    # The fixture's ANSUR Asian women (2) and NIOSH Other women (2) are under the threshold.
    assert set(derived["ansur2-asian"]["sexes"]) == {"male"}
    assert set(derived["niosh2003-other"]["sexes"]) == {"male"}
    for pid, pop in derived.items():
        assert pop["format"] == "crowdface-population/1" and pop["generated_by"] == "scripts/derive_populations.py"
        if pid != "3dfn-eur":
            assert set(pop["sexes"]) <= {"male", "female"} and pop["sexes"]


def test_3dfn_pools_the_one_year_bins_18_to_25(derived):
    rows = rows_of(FIXTURE / "3dfn" / "tdfnsummary.csv")
    pop = derived["3dfn-eur"]
    for sex_code, sex in (("1", "male"), ("2", "female")):
        for field in FIXTURE_TDFN:
            bins = [r for r in rows if r["field"] == field and r["sex"] == sex_code
                    and 18 <= int(r["age_floor"]) <= 25]
            assert len(bins) == 8
            n = [int(b["n"]) for b in bins]
            m = [float(b["mean"]) for b in bins]
            s = [float(b["sd"]) for b in bins]
            big_n = sum(n)
            mean = sum(ni * mi for ni, mi in zip(n, m)) / big_n
            var = (sum((ni - 1) * si**2 for ni, si in zip(n, s))
                   + sum(ni * (mi - mean) ** 2 for ni, mi in zip(n, m))) / (big_n - 1)
            stat = pop["sexes"][sex]["stats"][dp.TDFN_FIELDS[field][0]]
            assert stat["n"] == big_n
            assert stat["mean"] == pytest.approx(mean, abs=6e-4)
            assert stat["sd"] == pytest.approx(math.sqrt(var), abs=6e-4)
        assert pop["sexes"][sex]["n"] == max(v["n"] for v in pop["sexes"][sex]["stats"].values())
    assert pop["data_file"] == {"path": "3dfn/tdfnsummary.csv", "sha256": sha256(FIXTURE / "3dfn" / "tdfnsummary.csv")}


def test_3dfn_gonion_offset_is_niosh_white_18_29_skin_minus_3dfn_bone(derived):
    rows = [r for r in rows_of(FIXTURE / "niosh2003" / "RespiratorUsersData-all-subjects.csv") if r["SUBNO"].strip()]
    for sex_code, sex in (("1", "male"), ("2", "female")):
        skin = [niosh_value(r["BIGONLBR"]) for r in rows
                if r["SEX"] == sex_code and r["RACEGRP"] == "1" and r["AGEGRP"] == "1"]
        skin = np.array([v for v in skin if not math.isnan(v)])
        assert len(skin) >= 2
        gogo = derived["3dfn-eur"]["sexes"][sex]["stats"]["go-go"]
        assert gogo["to_skin_convention_mm"]["offset"] == pytest.approx(skin.mean() - gogo["mean"], abs=6e-4)
        assert f"(n={len(skin)})" in gogo["to_skin_convention_mm"]["method"]


def test_ansur_stats_and_correlations_come_from_the_records_in_mm(derived):
    files = {"male": "ANSUR_II_MALE_Public.csv", "female": "ANSUR_II_FEMALE_Public.csv"}
    for code, group in dp.ANSUR_GROUPS.items():
        pop = derived[f"ansur2-{group.lower()}"]
        for sex, name in files.items():
            rows = [r for r in rows_of(FIXTURE / "ansur2" / name, "latin-1") if r["DODRace"] == str(code)]
            if len(rows) < MIN_N:
                assert sex not in pop["sexes"]
                continue
            block = pop["sexes"][sex]
            assert block["n"] == len(rows)
            assert (block["age_min"], block["age_max"]) == (min(int(r["Age"]) for r in rows),
                                                            max(int(r["Age"]) for r in rows))
            raw = {c: np.array([float(r[c]) for r in rows]) for c in dp.ANSUR_COLUMNS}
            # The file stores interpupillary breadth in 0.1 mm; everything else is already mm.
            mm = {c: v / 10 if c == "interpupillarybreadth" else v for c, v in raw.items()}
            assert 45 < block["stats"]["p-p"]["mean"] < 80
            for c, (ids, _scale, _technique) in dp.ANSUR_COLUMNS.items():
                for mid in ids:
                    assert_stat(block["stats"][mid], mm[c])
            corr = block["correlation"]
            index = {mid: k for k, mid in enumerate(corr["measures"])}
            assert corr["matrix"][index["eu-eu"]][index["g-op"]] == pytest.approx(
                np.corrcoef(raw["headbreadth"], raw["headlength"])[0, 1], abs=6e-5)
            assert corr["matrix"][index["p-p"]][index["zy-zy"]] == pytest.approx(
                np.corrcoef(raw["interpupillarybreadth"], raw["bizygomaticbreadth"])[0, 1], abs=6e-5)
            assert corr["matrix"][index["sa-sba_r"]][index["sa-sba_l"]] == pytest.approx(1)
        assert pop["data_file"]["sha256"] == {n: sha256(FIXTURE / "ansur2" / n) for n in files.values()}


def test_niosh_stats_use_complete_cases_and_drop_missing_codes(derived):
    rows = [r for r in rows_of(FIXTURE / "niosh2003" / "RespiratorUsersData-all-subjects.csv") if r["SUBNO"].strip()]
    dropped = 0
    for code, group in dp.NIOSH_GROUPS.items():
        pop = derived[f"niosh2003-{group.lower()}"]
        for sex_code, sex in (("1", "male"), ("2", "female")):
            sel = [r for r in rows if r["SEX"] == sex_code and r["RACEGRP"] == str(code)]
            values = np.array([[niosh_value(r[c]) for c in dp.NIOSH_COLUMNS] for r in sel])
            complete = values[~np.isnan(values).any(axis=1)]
            dropped += len(values) - len(complete)
            if len(complete) < MIN_N:
                assert sex not in pop["sexes"]
                continue
            block = pop["sexes"][sex]
            assert block["n"] == len(complete)
            for k, (c, (ids, _technique)) in enumerate(dp.NIOSH_COLUMNS.items()):
                for mid in ids:
                    assert_stat(block["stats"][mid], complete[:, k])
            corr = block["correlation"]
            expected = np.corrcoef(complete, rowvar=False)
            assert np.allclose(corr["matrix"], expected, atol=6e-5)
    assert dropped >= 2  # the fixture has subjects with a -9,999 in a column the script uses


def test_every_derived_number_carries_a_source(derived):
    for pop in derived.values():
        assert pop["citation"] and pop["data_file"]["sha256"]
        for block in pop["sexes"].values():
            assert block["stats"]
            for stat in block["stats"].values():
                assert isinstance(stat["mean"], float) and isinstance(stat["sd"], float) and stat["sd"] > 0
                assert stat["source"] and stat["technique"] and stat["method"]
                if "to_skin_convention_mm" in stat:
                    assert stat["to_skin_convention_mm"]["method"]
            if "correlation" in block:
                assert block["correlation"]["source"] and block["correlation"]["method"]
                assert len(block["correlation"]["matrix"]) == len(block["correlation"]["measures"])


def test_real_data_reproduces_the_shipped_population_files(tmp_path):
    if not SHARED_DATA.exists():
        pytest.skip("shared data not present")
    dp.main(["--data", str(SHARED_DATA), "--out", str(tmp_path)])
    written = {p.name: json.loads(p.read_text()) for p in tmp_path.glob("*.json")}
    shipped = {p.name: json.loads(p.read_text()) for p in PACKAGED_DIR.glob("*.json")}
    assert sorted(written) == sorted(shipped)
    for name in shipped:
        assert written[name] == shipped[name], name


def test_3dfn_pooling_matches_the_independent_derivation():
    path = SHARED_DATA / "norms" / "norms_adult_derived.csv"
    if not path.exists():
        pytest.skip("shared data not present")
    rows = [r for r in csv.DictReader(path.open()) if r["source_study"].startswith("3D Facial Norms")]
    pop = read_population(PACKAGED_DIR / "3dfn-eur.json")
    pair_to_id = {"eu-eu": "eu-eu", "ft-ft": "ft-ft", "zy-zy": "zy-zy", "go-go": "go-go", "g-op": "g-op",
                  "n-gn": "n-gn", "en-en": "en-en", "al-al": "al-al", "ch-ch": "ch-ch", "n-sn": "n-sn"}
    checked = 0
    for r in rows:
        mid = pair_to_id.get(r["landmarks"])
        if not mid:
            continue
        stat = pop.sexes[r["sex"]]["stats"][mid]
        assert stat["mean"] == pytest.approx(float(r["mean_mm"]), abs=0.006)
        assert stat["sd"] == pytest.approx(float(r["sd_mm"]), abs=0.006)
        assert stat["n"] == int(r["n"])
        checked += 1
    assert checked >= 15


def test_ages_come_from_the_records(derived):
    """Each group's ages: the whole years its records cover, how many records each holds, the
    mean age the norms pool, and per measure the least-squares line's slope on age (ANSUR II:
    each record's age; NIOSH: its age group's middle; 3DFN: the adult bins' means, by n)."""
    male = rows_of(FIXTURE / "ansur2" / "ANSUR_II_MALE_Public.csv", "latin-1")
    white = [r for r in male if r["DODRace"] == "1"]
    age = np.array([float(r["Age"]) for r in white])
    block = derived["ansur2-white"]["sexes"]["male"]["age"]
    assert block["coverage"] == [int(age.min()), int(age.max())]
    assert sum(n for _a, _b, n in block["distribution"]) == len(white)
    assert block["reference_age"] == pytest.approx(age.mean(), abs=1e-3)
    zy = np.array([float(r["bizygomaticbreadth"]) for r in white])
    assert block["slope_per_year"]["zy-zy"] == pytest.approx(np.polyfit(age, zy, 1)[0], abs=1e-5)
    stature = np.array([float(r["stature"]) for r in white])
    body = derived["ansur2-white"]["sexes"]["male"]["body"]
    assert body["age_slope_per_year"]["stature"] == pytest.approx(np.polyfit(age, stature, 1)[0], abs=1e-5)
    # NIOSH: group middles (18-29: 23.5, 30-44: 37, 45-66: 55.5).
    for pop in (p for pid, p in derived.items() if pid.startswith("niosh2003")):
        for sex_block in pop["sexes"].values():
            spans = [(a, b) for a, b, _n in sex_block["age"]["distribution"]]
            assert set(spans) <= {(18, 29), (30, 44), (45, 66)}
    # 3DFN: only the adult bins (18 and up; the fixture's 17-year-old bin is left out).
    tdfn = derived["3dfn-eur"]["sexes"]["male"]["age"]
    assert tdfn["coverage"][0] == 18 and all(a >= 18 for a, _b, _n in tdfn["distribution"])
    for sex_block in (b for p in derived.values() for b in p["sexes"].values()):
        assert all(np.isfinite(v) for v in sex_block["age"]["slope_per_year"].values())
