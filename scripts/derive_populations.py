"""Derive crowdface's population files from the raw data in ../shared/data.

Run from the repository root:  python scripts/derive_populations.py [--data ../shared/data] [--out DIR]
Writes src/crowdface/data/populations/*.json: per population and sex, the mean and SD (mm)
of every measurement the source covers, with the source, the technique and how each
number was obtained, plus a within-sex correlation matrix where individual records exist.
derive_populations(data) returns the same documents without writing anything (tests/test_derivation.py
runs it on a small synthetic copy of the data folder).

Nothing here is estimated beyond plain arithmetic on the source data:
- 3DFN: the eight one-year bins 18..25 are pooled exactly:
  mean = sum(n_i m_i) / N;  var = [sum((n_i - 1) s_i^2) + sum(n_i (m_i - M)^2)] / (N - 1).
- ANSUR II and NIOSH 2003: sample mean, SD (ddof 1) and Pearson correlations over the
  individual records of one self-identified group and sex (no weights; see the READMEs).
- Ages (`age` per sex, see age_block): the whole years the records cover, how many records
  each year holds, and per measure its change per year of age: the least-squares line
  through the records (ANSUR II: each record's age; NIOSH 2003: its age group's middle, as
  the file gives groups only; 3DFN: the adult one-year bins' means, weighted by their n).
  Its reference age is the mean age of the records the norms pool, so the line passes
  through the published mean there. 3DFN's bins under 18 are left out: there are no body
  records for children, and growth is not a line.
Measurements a source lacks are not written here; crowdface fills them at load time by
the documented rule in crowdface.anthropometry.populations and marks them derived.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "src" / "crowdface" / "data" / "populations"

TDFN_CITATION = ("Weinberg SM, Raffensperger ZD, Kesterke MJ, et al. (2016) The 3D Facial Norms Database: Part 1. "
                 "Cleft Palate-Craniofacial Journal 53(6):e185-e197; FaceBase summary table tdfnsummary.csv "
                 "(facebase-org/facialnorms-minisite @36afcee)")
ANSUR_CITATION = ("Gordon CC et al. (2014) 2012 Anthropometric Survey of U.S. Army Personnel (ANSUR II), "
                  "NATICK/TR-15/007; public working databases ANSUR_II_MALE_Public.csv / ANSUR_II_FEMALE_Public.csv")
NIOSH_CITATION = ("Zhuang Z, Bradtmiller B (2005) Head-and-face anthropometric survey of U.S. respirator users. "
                  "J Occup Environ Hyg 2(11):567-576; individual records RespiratorUsersData-all-subjects.csv")

# 3DFN field -> (crowdface measurement, technique)
TDFN_FIELDS = {
    "maxcranwidth": ("eu-eu", "spreading caliper"),
    "minfrntwidth": ("ft-ft", "spreading caliper"),
    "maxfacewidth": ("zy-zy", "spreading caliper"),
    "mandwidth": ("go-go", "spreading caliper pressed through the masseter onto bone"),
    "maxcranlength": ("g-op", "spreading caliper"),
    "cranbasewidth": ("t-t", "3dMD surface, landmark-to-landmark distance"),
    "upfacedepth_r": ("t-n_r", "3dMD surface, landmark-to-landmark distance"),
    "upfacedepth_l": ("t-n_l", "3dMD surface, landmark-to-landmark distance"),
    "midfacedepth_r": ("t-sn_r", "3dMD surface, landmark-to-landmark distance"),
    "midfacedepth_l": ("t-sn_l", "3dMD surface, landmark-to-landmark distance"),
    "lowfacedepth_r": ("t-gn_r", "3dMD surface, landmark-to-landmark distance"),
    "lowfacedepth_l": ("t-gn_l", "3dMD surface, landmark-to-landmark distance"),
    "morphfaceheight": ("n-gn", "3dMD surface, landmark-to-landmark distance"),
    "upfaceheight": ("n-sto", "3dMD surface, landmark-to-landmark distance"),
    "lowfaceheight": ("sn-gn", "3dMD surface, landmark-to-landmark distance"),
    "incanthwidth": ("en-en", "3dMD surface, landmark-to-landmark distance"),
    "outcanthwidth": ("ex-ex", "3dMD surface, landmark-to-landmark distance"),
    "palpfislength_r": ("en-ex_r", "3dMD surface, landmark-to-landmark distance"),
    "palpfislength_l": ("en-ex_l", "3dMD surface, landmark-to-landmark distance"),
    "nasalwidth": ("al-al", "3dMD surface, landmark-to-landmark distance"),
    "subnasalwidth": ("sbal-sbal", "3dMD surface, landmark-to-landmark distance"),
    "nasalpro": ("sn-prn", "3dMD surface, landmark-to-landmark distance"),
    "nasalalalength_r": ("ac-prn_r", "3dMD surface, landmark-to-landmark distance"),
    "nasalalalength_l": ("ac-prn_l", "3dMD surface, landmark-to-landmark distance"),
    "nasalheight": ("n-sn", "3dMD surface, landmark-to-landmark distance"),
    "nasalbdglength": ("n-prn", "3dMD surface, landmark-to-landmark distance"),
    "labfiswidth": ("ch-ch", "3dMD surface, landmark-to-landmark distance"),
    "philwidth": ("cph-cph", "3dMD surface, landmark-to-landmark distance"),
    "phillength": ("sn-ls", "3dMD surface, landmark-to-landmark distance"),
    "uplipheight": ("sn-sto", "3dMD surface, landmark-to-landmark distance"),
    "lowlipheight": ("sto-sl", "3dMD surface, landmark-to-landmark distance"),
    "upvermheight": ("ls-sto", "3dMD surface, landmark-to-landmark distance"),
    "lowvermheight": ("sto-li", "3dMD surface, landmark-to-landmark distance"),
    "cutlowlipheight": ("li-sl", "3dMD surface, landmark-to-landmark distance"),
}

# ANSUR II column -> (measurement ids it gives, scale to mm, technique)
ANSUR_COLUMNS = {
    "headbreadth": (["eu-eu"], 1.0, "spreading caliper"),
    "headlength": (["g-op"], 1.0, "spreading caliper"),
    "bizygomaticbreadth": (["zy-zy"], 1.0, "spreading caliper"),
    "mentonsellionlength": (["se-gn"], 1.0, "sliding caliper, sellion to menton (menton = Farkas gn)"),
    "tragiontopofhead": (["v-t_r", "v-t_l"], 1.0,
                         "anthropometer, vertical distance right tragion to top of head in the Frankfort plane; "
                         "measured on the right only, used for both sides"),
    "earlength": (["sa-sba_r", "sa-sba_l"], 1.0, "caliper, right ear along its long axis; used for both ears"),
    "earbreadth": (["pra-pa_r", "pra-pa_l"], 1.0, "caliper, right ear across its long axis; used for both ears"),
    "interpupillarybreadth": (["p-p"], 0.1, "pupillometer (file stores 0.1 mm)"),
}
ANSUR_GROUPS = {1: "White", 2: "Black", 3: "Hispanic", 4: "Asian"}
# ANSUR II columns -> (crowdface body measure, columns summed per record, scale to the unit,
# unit, technique). Techniques paraphrase ../shared/data/ansur2/README.md.
ANSUR_BODY = {
    "stature": (["stature"], 1.0, "mm", "anthropometer, floor to the top of the head, standing"),
    "weight": (["weightkg"], 0.1, "kg", "scale (file stores 0.1 kg)"),
    "chest_circumference": (["chestcircumference"], 1.0, "mm", "tape around the chest at the nipples"),
    "waist_circumference": (["waistcircumference"], 1.0, "mm", "tape around the waist at the navel (omphalion)"),
    "hip_circumference": (["buttockcircumference"], 1.0, "mm",
                          "tape around the hips at the buttocks' greatest protrusion"),
    "biacromial_breadth": (["biacromialbreadth"], 1.0, "mm", "anthropometer, between the two acromia"),
    "crotch_height": (["crotchheight"], 1.0, "mm", "anthropometer, floor to the crotch"),
    "arm_length": (["acromionradialelength", "radialestylionlength"], 1.0, "mm",
                   "acromion-radiale plus radiale-stylion length (anthropometer), summed per record"),
    "neck_circumference": (["neckcircumference"], 1.0, "mm", "tape around the neck just below the larynx"),
    "foot_length": (["footlength"], 1.0, "mm", "heel to the tip of the longest toe"),
}

NIOSH_COLUMNS = {
    "HEADBR": (["eu-eu"], "spreading caliper"),
    "HEADLTH": (["g-op"], "spreading caliper"),
    "MINFRBR": (["ft-ft"], "spreading caliper; reads 4-6 mm below 3DFN minfrntwidth"),
    "BIZYGOBR": (["zy-zy"], "spreading caliper"),
    "BIGONLBR": (["go-go"], "spreading caliper on the skin at the jaw angles; about 15 mm above 3DFN's bone-pressed mandwidth"),
    "NOSEBR": (["al-al"], "sliding caliper"),
    "LIPLTH": (["ch-ch"], "sliding caliper"),
    "SUBNASAL": (["se-sn"], "sliding caliper, sellion to subnasale"),
    "MENSELL": (["se-gn"], "sliding caliper, sellion to menton (menton = Farkas gn)"),
    "NOSEPRO": (["sn-prn"], "sliding caliper depth, subnasale to pronasale"),
    "INTPUPBR": (["p-p"], "pupillometer"),
}
NIOSH_GROUPS = {1: "White", 2: "African-American", 3: "Hispanic", 4: "Other"}
# NIOSH 2003 body columns -> (crowdface body measure, unit, technique).
NIOSH_BODY = {
    "STATURE": ("stature", "mm", "anthropometer, standing height"),
    "WEIGHTKG": ("weight", "kg", "scale"),
    "NECKCIRC": ("neck_circumference", "mm", "tape around the neck"),
}
# Where a population's missing body measures come from: the ANSUR II group of the same
# self-identified ancestry, same sex (a rule, so every number it gives is marked derived at
# load time). NIOSH's "Other" has no ANSUR twin: it takes ANSUR's Asian group, the largest
# group NIOSH files under Other; 3DFN's US European ancestry takes ANSUR's White group.
BODY_REFERENCE = {"3dfn-eur": "ansur2-white", "niosh2003-white": "ansur2-white",
                  "niosh2003-african-american": "ansur2-black", "niosh2003-hispanic": "ansur2-hispanic",
                  "niosh2003-other": "ansur2-asian"}
BODY_REFERENCE_RULE = ("body measures this source lacks come from the ANSUR II group of the same self-identified "
                       "ancestry and sex (NIOSH Other: ANSUR Asian; 3DFN European ancestry: ANSUR White), "
                       "conditioned on the measures both share")
MIN_GROUP_N = 50  # smallest sample per sex that gets its own population
# The youngest age crowdface models: 3DFN's bins go down to 3 years, but there are no body
# records under 17 (ANSUR II's youngest) and the bodies need them; see age_block.
ADULT_AGE = 18
NIOSH_AGE_GROUPS = {"1": (18, 29), "2": (30, 44), "3": (45, 66)}  # years, inclusive (NIOSH README)
AGE_METHOD = {
    "records": "least-squares line of the records' values on their whole-year ages",
    "groups": "least-squares line of the records' values on the middle of their age group "
              "(NIOSH 2003 gives 18-29, 30-44 and 45-66, not ages)",
    "bins": "least-squares line through the one-year (and two-year) bins' means at each bin's middle, "
            "weighted by the bin's n",
}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def definition_of(technique: str) -> str:
    """How a source's number relates to the landmarks: "y" for a vertical distance taken with
    the head in the Frankfort plane (an anthropometer or head spanner, as ANSUR II's
    tragion-top of head), else "3d", the straight line between the two points: calipers
    measure between their tips (ANSUR II, NIOSH 2003 and 3DFN's head widths and lengths),
    a pupillometer between the pupils, and 3DFN's other measures are landmark-to-landmark
    distances on the 3dMD surface (3DFN README: "the rest on the 3D surface from landmarks")."""
    return "y" if "vertical distance" in technique else "3d"


def stat(mean: float, sd: float, n: int, technique: str, source: str, method: str) -> dict:
    return {"mean": round(float(mean), 3), "sd": round(float(sd), 3), "n": int(n),
            "technique": technique, "definition": definition_of(technique), "source": source, "method": method}


def body_stat(mean: float, sd: float, n: int, unit: str, technique: str, source: str) -> dict:
    return {"mean": round(float(mean), 3), "sd": round(float(sd), 3), "n": int(n), "unit": unit,
            "technique": technique, "source": source,
            "method": "computed from the individual records by scripts/derive_populations.py"}


def slope_of(age: np.ndarray, values: np.ndarray, weights: np.ndarray | None = None) -> float:
    """The change per year of the (weighted) least-squares line of values on age; NaN where
    the records have one age only (age_block leaves such a measure out)."""
    w = np.ones_like(age, dtype=float) if weights is None else np.asarray(weights, float)
    a_mean = (w * age).sum() / w.sum()
    v_mean = (w * values).sum() / w.sum()
    spread = (w * (age - a_mean) ** 2).sum()
    return float((w * (age - a_mean) * (values - v_mean)).sum() / spread) if spread > 0 else float("nan")


def age_block(counts: np.ndarray, spans: list[tuple[int, int]], reference: float,
              slopes: dict[str, float], method: str, source: str) -> dict:
    """One population and sex's ages: the whole years covered (inclusive), the records per
    span of years, the mean age of the records the norms pool (`reference`), and per
    measure its change per year (mm/year; weight kg/year) by `method`."""
    return {"coverage": [int(min(a for a, _b in spans)), int(max(b for _a, b in spans))],
            "distribution": [[int(a), int(b), int(n)] for (a, b), n in zip(spans, counts)],
            "reference_age": round(float(reference), 3),
            "slope_per_year": {k: round(v, 5) for k, v in slopes.items() if np.isfinite(v)},
            "method": AGE_METHOD[method], "source": source}


def record_ages(ages: np.ndarray) -> tuple[list[tuple[int, int]], np.ndarray]:
    years = np.arange(int(ages.min()), int(ages.max()) + 1)
    return [(int(y), int(y)) for y in years], np.array([(ages == y).sum() for y in years])


def correlation_block(columns: dict[str, np.ndarray], ids_of: dict[str, list[str]], source: str) -> dict:
    names = list(columns)
    data = np.column_stack([columns[c] for c in names])
    corr = np.corrcoef(data, rowvar=False)
    # Expand columns that give several measurements (right ear used for both ears).
    measures, owner = [], []
    for k, c in enumerate(names):
        for mid in ids_of[c]:
            measures.append(mid)
            owner.append(k)
    matrix = [[round(float(corr[a, b]), 4) for b in owner] for a in owner]
    return {"measures": measures, "matrix": matrix, "source": source,
            "method": "Pearson correlation of the individual records, ddof 1, no weights; a measurement copied to "
                      "both sides (right ear, right tragion) correlates 1 with its copy"}


def derive_3dfn(data: Path, fields: dict[str, tuple[str, str]] = TDFN_FIELDS) -> dict:
    path = data / "3dfn" / "tdfnsummary.csv"
    rows = list(csv.DictReader(path.open()))
    sexes = {}
    for sex_code, sex in (("1", "male"), ("2", "female")):
        stats = {}
        for field, (mid, technique) in fields.items():
            bins = [r for r in rows if r["field"] == field and r["sex"] == sex_code
                    and 18 <= float(r["age_floor"]) <= 25]
            if len(bins) != 8:
                raise SystemExit(f"3DFN {field} {sex}: expected 8 one-year bins 18..25, found {len(bins)}")
            n = np.array([float(b["n"]) for b in bins])
            m = np.array([float(b["mean"]) for b in bins])
            s = np.array([float(b["sd"]) for b in bins])
            big_n = n.sum()
            mean = (n * m).sum() / big_n
            var = (((n - 1) * s**2).sum() + (n * (m - mean) ** 2).sum()) / (big_n - 1)
            stats[mid] = stat(mean, np.sqrt(var), big_n, technique, f"3DFN field {field}, ages 18-25",
                              "pooled from the eight one-year bins (within-bin variance plus spread of bin means)")
        sexes[sex] = {"n": int(max(v["n"] for v in stats.values())), "stats": stats,
                      "age": tdfn_ages(rows, sex_code, fields, f"3DFN summary table, {sex}")}
    add_gonion_convention(data, sexes)
    return {
        "id": "3dfn-eur",
        "label": "3D Facial Norms: US European ancestry",
        "group": "European ancestry (3DFN)",
        "age_range": "18-25 years",
        "citation": TDFN_CITATION,
        "data_file": {"path": "3dfn/tdfnsummary.csv", "sha256": sha256(path)},
        "sexes": sexes,
        "correlation_note": "3DFN publishes summary statistics only: no correlations. crowdface uses the stated "
                            "structure of crowdface.populations (NIOSH White within-sex correlations for the "
                            "measures NIOSH covers, by landmark pair, and the general-size rule elsewhere).",
        "borrow_correlation_from": "niosh2003-white",
    }


def tdfn_ages(rows: list[dict], sex_code: str, fields: dict[str, tuple[str, str]], source: str) -> dict:
    """3DFN's adult bins (ADULT_AGE and up; a bin [floor, ceiling) holds the whole years
    floor..ceiling-1): per measure the n-weighted line through the bins' means; the records
    per bin are the most any field has there; the reference age is the mean age of the
    18..25 bins the norms pool, over every field's subjects."""
    slopes, spans = {}, {}
    pooled_age, pooled_n = 0.0, 0.0
    for field, (mid, _technique) in fields.items():
        bins = [r for r in rows if r["field"] == field and r["sex"] == sex_code and float(r["age_floor"]) >= ADULT_AGE]
        lo = np.array([int(float(b["age_floor"])) for b in bins])
        hi = np.array([int(float(b["age_ceiling"])) - 1 for b in bins])
        n = np.array([float(b["n"]) for b in bins])
        middle = (lo + hi) / 2
        slopes[mid] = slope_of(middle, np.array([float(b["mean"]) for b in bins]), n)
        for a, b_, k in zip(lo, hi, n):
            spans[(a, b_)] = max(spans.get((a, b_), 0), int(k))
        pooled = hi <= 25
        pooled_age += (n[pooled] * middle[pooled]).sum()
        pooled_n += n[pooled].sum()
    order = sorted(spans)
    return age_block(np.array([spans[k] for k in order]), order, pooled_age / pooled_n, slopes, "bins", source)


def add_gonion_convention(data: Path, sexes: dict) -> None:
    """3DFN presses the caliper through the masseter onto bone at gonion; crowdface's gonion
    is a skin landmark. The offset between the two conventions is measured on comparable
    people: NIOSH 2003 White respirator users aged 18-29 (skin caliper, BIGONLBR) minus 3DFN
    18-25 (bone, mandwidth), same sex. It is recorded beside the published number, which
    stays as published; crowdface applies it when it builds a skin-convention norm."""
    path = data / "niosh2003" / "RespiratorUsersData-all-subjects.csv"
    with path.open(newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["SUBNO"].strip()]
    for sex_code, sex in (("1", "male"), ("2", "female")):
        values = np.array([float(r["BIGONLBR"].replace(",", "")) for r in rows
                           if r["SEX"] == sex_code and r["RACEGRP"] == "1" and r["AGEGRP"] == "1"])
        values = values[values > 0]
        stat_ = sexes[sex]["stats"]["go-go"]
        stat_["convention"] = "bone (caliper pressed through the masseter)"
        stat_["to_skin_convention_mm"] = {
            "offset": round(float(values.mean() - stat_["mean"]), 3),
            "method": f"NIOSH 2003 White, ages 18-29, {sex}: mean BIGONLBR {values.mean():.2f} mm (n={len(values)}) "
                      f"minus 3DFN mandwidth {stat_['mean']:.2f} mm",
        }


def read_ansur(data: Path) -> dict[str, list[dict]]:
    out = {}
    for sex, name in (("male", "ANSUR_II_MALE_Public.csv"), ("female", "ANSUR_II_FEMALE_Public.csv")):
        with (data / "ansur2" / name).open(encoding="latin-1", newline="") as handle:
            out[sex] = list(csv.DictReader(handle))
    return out


def derive_ansur(data: Path, min_group_n: int = MIN_GROUP_N) -> list[dict]:
    records = read_ansur(data)
    pops = []
    for code, group in ANSUR_GROUPS.items():
        sexes = {}
        for sex, rows in records.items():
            rows = [r for r in rows if int(r["DODRace"]) == code]
            if len(rows) < min_group_n:
                continue
            columns = {c: np.array([float(r[c]) * scale for r in rows]) for c, (_ids, scale, _t) in ANSUR_COLUMNS.items()}
            stats = {}
            for c, (ids, _scale, technique) in ANSUR_COLUMNS.items():
                x = columns[c]
                for mid in ids:
                    stats[mid] = stat(x.mean(), x.std(ddof=1), len(x), technique, f"ANSUR II column {c}",
                                      "computed from the individual records by scripts/derive_populations.py")
            ages = np.array([int(r["Age"]) for r in rows])
            source = f"ANSUR II, DODRace {code} ({group}), {sex}"
            body = ansur_body(rows, columns, source)
            head_slopes = {mid: slope_of(ages, columns[c]) for c, (ids, _s, _t) in ANSUR_COLUMNS.items() for mid in ids}
            body_slopes = {bid: slope_of(ages, x) for bid, x in ansur_body_values(rows).items()}
            spans, counts = record_ages(ages)
            sexes[sex] = {"n": len(rows), "age_min": int(ages.min()), "age_max": int(ages.max()), "stats": stats,
                          "correlation": correlation_block(columns, {c: v[0] for c, v in ANSUR_COLUMNS.items()},
                                                           source),
                          "body": {**body, "age_slope_per_year": {k: round(v, 5) for k, v in body_slopes.items()
                                                                  if np.isfinite(v)},
                                   "reference_age": round(float(ages.mean()), 3)},
                          "age": age_block(counts, spans, ages.mean(), head_slopes, "records", source)}
        ages = [s[k] for s in sexes.values() for k in ("age_min", "age_max")]
        pops.append({
            "id": f"ansur2-{group.lower()}",
            "label": f"ANSUR II (US Army 2012): {group}",
            "group": f"DODRace {code} = {group} (self-identified)",
            "age_range": f"{min(ages)}-{max(ages)} years (all ages in the public file)",
            "citation": ANSUR_CITATION,
            "data_file": {"path": "ansur2/", "sha256": {n: sha256(data / "ansur2" / n) for n in
                                                      ("ANSUR_II_MALE_Public.csv", "ANSUR_II_FEMALE_Public.csv")}},
            "sexes": sexes,
        })
    return pops


def ansur_body_values(rows: list[dict]) -> dict[str, np.ndarray]:
    return {bid: np.sum([np.array([float(r[c]) for r in rows]) for c in cols], axis=0) * scale
            for bid, (cols, scale, _unit, _t) in ANSUR_BODY.items()}


def ansur_body(rows: list[dict], head: dict[str, np.ndarray], source: str) -> dict:
    """The body measures of one group and sex, with their correlations to each other and to
    the head measures of the same records (one column per head measure: the right side)."""
    body = ansur_body_values(rows)
    stats = {bid: body_stat(x.mean(), x.std(ddof=1), len(x), ANSUR_BODY[bid][2], ANSUR_BODY[bid][3],
                            f"ANSUR II column(s) {' + '.join(ANSUR_BODY[bid][0])}") for bid, x in body.items()}
    columns = {**body, **head}
    ids_of = {**{bid: [bid] for bid in body}, **{c: [v[0][0]] for c, v in ANSUR_COLUMNS.items()}}
    return {"n": len(rows), "stats": stats, "correlation": correlation_block(columns, ids_of, source)}


def niosh_body(sel: list[dict], num, source: str) -> dict:
    """Stature, weight and neck girth of one group and sex (complete cases over these and the
    face columns), with their correlations to the face measures of the same records."""
    names = list(NIOSH_BODY) + list(NIOSH_COLUMNS)
    columns = {c: np.array([num(r[c]) for r in sel]) for c in names}
    complete = np.all([~np.isnan(v) for v in columns.values()], axis=0)
    columns = {c: v[complete] for c, v in columns.items()}
    stats = {bid: body_stat(columns[c].mean(), columns[c].std(ddof=1), len(columns[c]), unit, technique,
                            f"NIOSH 2003 column {c}") for c, (bid, unit, technique) in NIOSH_BODY.items()}
    ids_of = {**{c: [bid] for c, (bid, _u, _t) in NIOSH_BODY.items()}, **{c: [v[0][0]] for c, v in NIOSH_COLUMNS.items()}}
    ages = niosh_group_middles(sel)[complete]
    return {"n": int(complete.sum()), "stats": stats, "correlation": correlation_block(columns, ids_of, source),
            "age_slope_per_year": {bid: round(v, 5) for c, (bid, _u, _t) in NIOSH_BODY.items()
                                   if np.isfinite(v := slope_of(ages, columns[c]))},
            "reference_age": round(float(ages.mean()), 3)}


def niosh_group_middles(sel: list[dict]) -> np.ndarray:
    """Each record's age group's middle (years), the best a group tells of an age."""
    return np.array([sum(NIOSH_AGE_GROUPS[r["AGEGRP"]]) / 2 for r in sel])


def derive_niosh(data: Path, min_group_n: int = MIN_GROUP_N) -> list[dict]:
    path = data / "niosh2003" / "RespiratorUsersData-all-subjects.csv"
    with path.open(newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["SUBNO"].strip()]

    def num(v: str) -> float:
        x = float(v.replace(",", ""))
        return np.nan if x <= -9999 else x

    pops = []
    age_of = {code: f"{a}-{b}" for code, (a, b) in NIOSH_AGE_GROUPS.items()}
    for code, group in NIOSH_GROUPS.items():
        sexes = {}
        for sex_code, sex in (("1", "male"), ("2", "female")):
            sel = [r for r in rows if r["SEX"] == sex_code and r["RACEGRP"] == str(code)]
            columns = {c: np.array([num(r[c]) for r in sel]) for c in NIOSH_COLUMNS}
            complete = np.all([~np.isnan(v) for v in columns.values()], axis=0)
            columns = {c: v[complete] for c, v in columns.items()}
            n = int(complete.sum())
            if n < min_group_n:
                continue
            stats = {}
            for c, (ids, technique) in NIOSH_COLUMNS.items():
                for mid in ids:
                    x = columns[c]
                    stats[mid] = stat(x.mean(), x.std(ddof=1), len(x), technique, f"NIOSH 2003 column {c}",
                                      "computed from the individual records (complete cases) by scripts/derive_populations.py")
            groups = sorted({age_of[r["AGEGRP"]] for r in sel})
            source = f"NIOSH 2003, RACEGRP {code} ({group}), {sex}"
            ages = niosh_group_middles(sel)[complete]
            codes = np.array([r["AGEGRP"] for r in sel])[complete]
            present = [g for g in sorted(NIOSH_AGE_GROUPS) if (codes == g).any()]
            age = age_block(np.array([(codes == g).sum() for g in present]),
                            [NIOSH_AGE_GROUPS[g] for g in present], ages.mean(),
                            {mid: slope_of(ages, columns[c]) for c, (ids, _t) in NIOSH_COLUMNS.items() for mid in ids},
                            "groups", source)
            sexes[sex] = {"n": n, "age_groups": groups, "age": age, "stats": stats,
                          "correlation": correlation_block(columns, {c: v[0] for c, v in NIOSH_COLUMNS.items()},
                                                           source),
                          "body": niosh_body(sel, num, source)}
        pops.append({
            "id": f"niosh2003-{group.lower()}",
            "label": f"NIOSH 2003 US respirator users: {group}",
            "group": f"RACEGRP {code} = {group} (self-identified; codes inferred, see the data README)",
            "age_range": "18-66 years (all three NIOSH age groups)",
            "citation": NIOSH_CITATION,
            "data_file": {"path": "niosh2003/RespiratorUsersData-all-subjects.csv", "sha256": sha256(path)},
            "sexes": sexes,
        })
    return pops


def derive_populations(data: Path, min_group_n: int = MIN_GROUP_N,
                       tdfn_fields: dict[str, tuple[str, str]] = TDFN_FIELDS) -> list[dict]:
    """Every population document, as main() writes it, in the order it writes them.
    min_group_n and tdfn_fields exist so that a small synthetic data folder can be derived."""
    pops = [derive_3dfn(data, tdfn_fields)] + derive_ansur(data, min_group_n) + derive_niosh(data, min_group_n)
    for pop in pops:
        if pop["id"] in BODY_REFERENCE:
            pop["body_reference"] = {"population": BODY_REFERENCE[pop["id"]], "rule": BODY_REFERENCE_RULE}
    return [{"format": "crowdface-population/1", **pop, "generated_by": "scripts/derive_populations.py"}
            for pop in pops]


def write_populations(pops: list[dict], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for pop in pops:
        path = out / f"{pop['id']}.json"
        path.write_text(json.dumps(pop, indent=1) + "\n")
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=OUT, help="folder for the JSON files (default: the packaged one)")
    args = parser.parse_args(argv)
    pops = derive_populations(args.data)
    for pop, path in zip(pops, write_populations(pops, args.out)):
        sizes = ", ".join(f"{s} n={v['n']}" for s, v in pop["sexes"].items())
        shown = path.resolve().relative_to(ROOT) if path.resolve().is_relative_to(ROOT) else path
        print(f"wrote {shown}: {sizes}")


if __name__ == "__main__":
    main()
