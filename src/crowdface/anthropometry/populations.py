"""Populations: per sex and measurement, a mean and SD in mm with where each came from.

A population file (data/populations/*.json, written by scripts/derive_populations.py, or
imported by `crowdface populations import`) holds only numbers taken from data. Every
measurement a population lacks is filled when it is used, by the rule below, and marked
`derived` everywhere it appears.

Derivation rule for a measurement without data, in order (each marked derived, with the
rule and the numbers it used in its `source`):
1. Transfer from a reference population that measured it (DONORS: 3DFN, then ANSUR II
   White, then NIOSH White, same sex): mean and SD = the donor's x r, where r is the median,
   over the measures both populations measured, of (this population's mean / donor's mean).
   Real faces' proportions, scaled to this population's measured size.
2. If no donor measured it, the thesis's rule (3.1.4.3.2) on the base mesh: SD/mean = the
   region's average SD/mean over the measured measures (RPIM - 1), and the mean is the base
   mesh's value scaled by the region's average ratio of population mean to base value
   (the thesis uses the base value itself; scaling keeps a small population small).
   A region with no measured measure uses the averages over all measured measures.
Rule 1 replaces the thesis rule where it can because the base mesh is a CG model, not a
measured face: on MakeHuman's mesh en-en is 40.7 mm against 32.9 mm (3DFN men).

Correlations ("a stated structure elsewhere"):
- between measures a population's own individual records cover: their Pearson correlation;
- a population without individual records (3DFN) borrows, by measurement id, the
  correlations of the population named in `borrow_correlation_from`; NIOSH/ANSUR sellion
  measures (se-sn, se-gn) stand in for the nasion ones (n-sn, n-gn) there;
- every other pair: what the geometry implies (anthropometry.landmark_model: the landmark
  model's own correlations there, so near-collinear chords vary together as they must);
- the merged matrix is made positive definite by clipping eigenvalues (nearest_correlation)
  before the model's factors are built from it; the records' numbers stay the targets.
"""

from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crowdface.anthropometry.ages import AgeModel
from crowdface.atomic import atomic_write_bytes, atomic_write_text
from crowdface.cache import VERSION_DIGITS, bytes_digest
from crowdface.data import POPULATION_DIR
from crowdface.errors import CrowdfaceError
from crowdface.anthropometry.measurements import DEFINITIONS, MeasurementSet, load_measurement_set

PACKAGED_DIR = POPULATION_DIR
POPULATION_FORMAT = "crowdface-population/1"
SEXES = ("female", "male")
SELLION_STANDS_FOR_NASION = {"se-sn": "n-sn", "se-gn": "n-gn"}


def user_population_dir() -> Path:
    return Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share")) / "crowdface" / "populations"


def population_dirs() -> list[Path]:
    dirs = [PACKAGED_DIR, user_population_dir()]
    extra = os.environ.get("CROWDFACE_POPULATIONS")
    if extra:
        dirs.extend(Path(p) for p in extra.split(os.pathsep) if p)
    return dirs


@dataclass(frozen=True)
class Norm:
    mean: float  # mm
    sd: float  # mm
    derived: bool
    source: str
    technique: str = ""
    n: int | None = None
    method: str = ""
    definition: str = ""  # how the source measured it (x, y, z or 3d); "" for the measurement set's own

    def as_json(self) -> dict:
        out = {"mean": round(self.mean, 3), "sd": round(self.sd, 3), "derived": self.derived, "source": self.source}
        if self.definition:
            out["definition"] = self.definition
        if self.technique:
            out["technique"] = self.technique
        if self.n is not None:
            out["n"] = self.n
        if self.method:
            out["method"] = self.method
        return out


@dataclass
class Population:
    id: str
    label: str
    group: str
    age_range: str
    citation: str
    path: Path
    version: str  # sha256 of the file, first 16 hex digits
    sexes: dict[str, dict]  # raw per-sex blocks from the file
    doc: dict = field(repr=False, default_factory=dict)

    def measured(self, sex: str) -> dict[str, Norm]:
        """Norms taken from data, in crowdface's conventions (skin landmarks).

        A published number in another convention (3DFN's bone-pressed gonion) carries its
        measured offset to the skin convention; the converted norm is marked derived."""
        block = self.sex_block(sex)
        out = {}
        for mid, s in block["stats"].items():
            norm = Norm(float(s["mean"]), float(s["sd"]), False, s.get("source", self.citation),
                        s.get("technique", ""), s.get("n"), s.get("method", ""), s.get("definition", ""))
            convert = s.get("to_skin_convention_mm")
            if convert:
                norm = Norm(norm.mean + float(convert["offset"]), norm.sd, True,
                            f"derived: {norm.source} ({s.get('convention', '')}) {norm.mean:.2f} mm + "
                            f"{float(convert['offset']):.2f} mm to the skin convention ({convert['method']})",
                            norm.technique, norm.n, "convention", norm.definition)
            out[mid] = norm
        return out

    def ages(self, sex: str) -> AgeModel | None:
        """Which ages this population's records of that sex cover and how its norms change
        with age (anthropometry.ages); None where its file records no ages (an imported table)."""
        block = self.sex_block(sex).get("age")
        return AgeModel.from_block(block) if block else None

    def sex_block(self, sex: str) -> dict:
        if sex not in self.sexes:
            raise CrowdfaceError(f"population '{self.id}' has no {sex} data (it has: {', '.join(self.sexes)})")
        return self.sexes[sex]

    def summary(self) -> dict:
        ages = {s: list(b["age"]["coverage"]) for s, b in self.sexes.items() if b.get("age")}
        return {"id": self.id, "label": self.label, "group": self.group, "age_range": self.age_range, "ages": ages,
                "sexes": list(self.sexes), "citation": self.citation, "version": self.version,
                "sample_sizes": {s: b.get("n") for s, b in self.sexes.items()}}


def _validate_population(doc: dict, path: Path, mset: MeasurementSet) -> None:
    if not isinstance(doc, dict) or doc.get("format") != POPULATION_FORMAT:
        raise CrowdfaceError(f"population file {path}: expected \"format\": \"{POPULATION_FORMAT}\"")
    for key in ("id", "label", "sexes"):
        if key not in doc:
            raise CrowdfaceError(f"population file {path}: missing field '{key}'")
    for sex, block in doc["sexes"].items():
        if sex not in SEXES:
            raise CrowdfaceError(f"population file {path}: unknown sex '{sex}' (use female or male)")
        for mid, s in block.get("stats", {}).items():
            mset.get(mid)
            mean, sd = s.get("mean"), s.get("sd")
            if not isinstance(mean, (int, float)) or not isinstance(sd, (int, float)) or mean <= 0 or sd <= 0:
                raise CrowdfaceError(f"population file {path}: {sex} {mid} needs a positive mean and sd in mm")
            if s.get("definition", "") not in ("", *DEFINITIONS):
                raise CrowdfaceError(f"population file {path}: {sex} {mid} definition '{s['definition']}' is not one of "
                                     f"{', '.join(DEFINITIONS)}")


def read_population(path: Path) -> Population:
    path = Path(path)
    try:
        raw = path.read_bytes()
        doc = json.loads(raw.decode("utf-8"))
    except OSError as exc:
        raise CrowdfaceError(f"cannot read population file {path}: {exc.strerror}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CrowdfaceError(f"population file {path} is not valid JSON: {exc}") from exc
    _validate_population(doc, path, load_measurement_set())
    return Population(doc["id"], doc["label"], doc.get("group", ""), doc.get("age_range", "unknown"),
                      doc.get("citation", ""), path, bytes_digest(raw, VERSION_DIGITS), doc["sexes"], doc)


def load_populations() -> dict[str, Population]:
    pops: dict[str, Population] = {}
    for directory in population_dirs():
        if not directory.is_dir():
            continue
        for path in sorted(directory.glob("*.json")):
            pop = read_population(path)
            pops[pop.id] = pop
    return pops


def get_population(pop_id: str, pops: dict[str, Population] | None = None) -> Population:
    pops = load_populations() if pops is None else pops
    if pop_id not in pops:
        raise CrowdfaceError(f"unknown population '{pop_id}' (known: {', '.join(sorted(pops))})")
    return pops[pop_id]


# ---------------------------------------------------------------- derivation rule

DONORS = ("3dfn-eur", "ansur2-white", "niosh2003-white")


def complete_norms(pop: Population, sex: str, base_values: dict[str, float],
                   mset: MeasurementSet | None = None, pops: dict[str, Population] | None = None) -> dict[str, Norm]:
    """A norm for every measurement: the population's data, or the documented rule."""
    mset = mset or load_measurement_set()
    pops = load_populations() if pops is None else pops
    measured = pop.measured(sex)
    region_of = {m.id: m.region for m in mset.measurements}
    all_ids = [i for i in measured if i in base_values]
    if not all_ids:
        raise CrowdfaceError(f"population '{pop.id}' ({sex}) has no measurement crowdface can use")

    donors = []
    for donor_id in DONORS:
        donor = pops.get(donor_id)
        if donor is None or donor.id == pop.id or sex not in donor.sexes:
            continue
        theirs = donor.measured(sex)
        shared = [i for i in all_ids if i in theirs]
        if shared:
            ratio = float(np.median([measured[i].mean / theirs[i].mean for i in shared]))
            donors.append((donor, theirs, ratio, len(shared)))

    def base_rule(ids: list[str]) -> tuple[float, float]:
        ratio = float(np.mean([measured[i].mean / base_values[i] for i in ids]))
        cv = float(np.mean([measured[i].sd / measured[i].mean for i in ids]))
        return ratio, cv

    out: dict[str, Norm] = {}
    for m in mset.measurements:
        if m.id in measured:
            out[m.id] = measured[m.id]
            continue
        donor_hit = next(((d, t, r, k) for d, t, r, k in donors if m.id in t), None)
        if donor_hit:
            donor, theirs, ratio, shared = donor_hit
            src = theirs[m.id]
            out[m.id] = Norm(src.mean * ratio, src.sd * ratio, True,
                             f"derived: {donor.id} {sex} {src.mean:.2f} +/- {src.sd:.2f} mm x {ratio:.4f} (median ratio "
                             f"of {pop.id} to {donor.id} over {shared} shared measures); donor source: {src.source}",
                             technique=src.technique, method="transfer", definition=src.definition)
            continue
        in_region = [i for i in all_ids if region_of[i] == m.region]
        ratio, cv = base_rule(in_region) if in_region else base_rule(all_ids)
        scope = f"region '{m.region}'" if in_region else "all measured measures (none in this region)"
        mean = base_values[m.id] * ratio
        out[m.id] = Norm(mean, mean * cv, True,
                         f"derived (no population measured it): base mesh {base_values[m.id]:.2f} mm x {ratio:.4f}, "
                         f"SD/mean {cv:.4f}: averages over {scope} of {pop.id} (thesis 3.1.4.3.2, scaled)",
                         method="rule")
    return out


def definitions_of(norms: dict[str, Norm], mset: MeasurementSet) -> tuple[str, ...]:
    """How each measurement is taken for these norms: as its source measured it, else as the
    measurement set (the thesis's Table D.1) defines it."""
    return tuple(norms[m.id].definition or m.axis for m in mset.measurements)


# ---------------------------------------------------------------- correlation structure

def correlation_pairs(pop: Population, sex: str, pops: dict[str, Population] | None = None) -> tuple[dict, str]:
    """Known correlations {(id_a, id_b): r} for one population and sex, and where they came from."""
    block = pop.sex_block(sex)
    corr = block.get("correlation")
    source = f"{pop.id} individual records"
    rename: dict[str, str] = {}
    if not corr and pop.doc.get("borrow_correlation_from"):
        donor_id = pop.doc["borrow_correlation_from"]
        donor = get_population(donor_id, pops)
        corr = donor.sex_block(sex).get("correlation")
        source = f"borrowed from {donor_id} ({sex}) by landmark pair"
        own = set(block["stats"])
        rename = {k: v for k, v in SELLION_STANDS_FOR_NASION.items() if k not in own}
    pairs = {}
    if corr:
        ms = [rename.get(m, m) for m in corr["measures"]]
        mat = corr["matrix"]
        for i, a in enumerate(ms):
            for j, b in enumerate(ms):
                if i != j:
                    pairs[(a, b)] = float(mat[i][j])
    return pairs, source


def nearest_correlation(matrix: np.ndarray, floor: float = 1e-4) -> np.ndarray:
    w, v = np.linalg.eigh((matrix + matrix.T) / 2)
    if w.min() >= floor:
        return matrix
    fixed = (v * np.maximum(w, floor)) @ v.T
    d = np.sqrt(np.diag(fixed))
    return fixed / np.outer(d, d)


# ---------------------------------------------------------------- import of Farkas-shaped tables

IMPORT_COLUMNS = ("group", "sex", "measure", "mean", "sd", "source")


# An imported norm's SD may be at most a third of its mean: the samplers reach 3 SD, and a
# wider norm would ask for lengths of zero or less there.
IMPORT_MAX_CV = 1 / 3
POPULATION_ID = re.compile(r"[a-z0-9][a-z0-9-]{0,63}")


def import_table(path: Path, into: Path | None = None, prefix: str = "farkas2005", replace: bool = False) -> list[Path]:
    """Turn a table (group, sex, measure, mean, sd, source) into population files.

    `measure` is a crowdface measurement id (see `crowdface measurements`). One file per
    group, all or none: every row is checked before anything is written, and a failed write
    puts back what was there. An installed population is never replaced unless `replace`.
    Returns the written paths.
    """
    path = Path(path)
    if not POPULATION_ID.fullmatch(prefix or ""):
        raise CrowdfaceError(f"--prefix '{prefix}' must be lower-case letters, digits and '-' (it names files)")
    mset = load_measurement_set()
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise CrowdfaceError(f"cannot read import table {path}: {exc.strerror}") from exc
    except UnicodeDecodeError:
        raise CrowdfaceError(f"import table {path} is not UTF-8 text") from None
    lines = text.splitlines()
    dialect = "excel-tab" if lines and "\t" in lines[0] else "excel"
    reader = csv.DictReader(lines, dialect=dialect)
    header = [h.strip().lower() for h in (reader.fieldnames or [])]
    rows = list(reader)
    missing = [c for c in IMPORT_COLUMNS if c not in header]
    if missing:
        raise CrowdfaceError(f"import table {path}: missing column(s) {', '.join(missing)}; "
                             f"expected {', '.join(IMPORT_COLUMNS)}")
    if not rows:
        raise CrowdfaceError(f"import table {path} has a header but no rows")
    groups: dict[str, dict] = {}
    for lineno, row in enumerate(rows, 2):
        row = {k.strip().lower(): (v or "").strip() for k, v in row.items() if k}
        group = row["group"]
        if not group:
            raise CrowdfaceError(f"{path}:{lineno}: empty group")
        sex = {"f": "female", "female": "female", "m": "male", "male": "male"}.get(row["sex"].lower())
        if sex is None:
            raise CrowdfaceError(f"{path}:{lineno}: sex '{row['sex']}' is not female/male")
        measure = row["measure"]
        if measure not in mset.by_id:
            raise CrowdfaceError(f"{path}:{lineno}: unknown measurement '{measure}' (see 'crowdface measurements')")
        try:
            mean, sd = float(row["mean"]), float(row["sd"])
        except ValueError:
            raise CrowdfaceError(f"{path}:{lineno}: mean '{row['mean']}' and sd '{row['sd']}' must be numbers in mm") from None
        if not (np.isfinite(mean) and np.isfinite(sd) and mean > 0 and sd > 0):
            raise CrowdfaceError(f"{path}:{lineno}: mean {mean} and sd {sd} must be positive mm")
        if sd > IMPORT_MAX_CV * mean:
            raise CrowdfaceError(f"{path}:{lineno}: sd {sd} mm is over a third of the mean {mean} mm: "
                                 "not a plausible facial norm (3 SD would reach zero)")
        if not row["source"]:
            raise CrowdfaceError(f"{path}:{lineno}: every number needs a source")
        stats = groups.setdefault(group, {}).setdefault(sex, {"stats": {}})["stats"]
        if measure in stats:
            raise CrowdfaceError(f"{path}:{lineno}: {group} {sex} {measure} appears twice")
        stats[measure] = {"mean": mean, "sd": sd, "source": row["source"], "technique": "as published",
                          "method": f"copied from the published table via {path.name}"}
    into = Path(into) if into else user_population_dir()
    installed = load_populations()
    docs: dict[str, dict] = {}
    for group, sexes in groups.items():
        slug = "-".join("".join(c if c.isalnum() else " " for c in group.lower()).split())
        pop_id = f"{prefix}-{slug}"
        if not slug or not POPULATION_ID.fullmatch(pop_id):
            raise CrowdfaceError(f"{path}: group '{group}' does not make a population id (letters and digits)")
        if pop_id in docs:
            raise CrowdfaceError(f"{path}: groups '{docs[pop_id]['group']}' and '{group}' both become '{pop_id}'")
        if pop_id in installed and not replace:
            raise CrowdfaceError(f"population '{pop_id}' is already installed ({installed[pop_id].path}); "
                                 "use --replace to replace it, or another --prefix")
        docs[pop_id] = {
            "format": POPULATION_FORMAT, "id": pop_id, "label": f"Farkas et al. 2005: {group}", "group": group,
            "age_range": "as published (Farkas et al. 2005: young adults)",
            "citation": "Farkas LG, Katic MJ, Forrest CR, et al. (2005) International anthropometric study of "
                        "facial morphology in various ethnic groups/races. J Craniofac Surg 16(4):615-646",
            "imported_from": path.name, "sexes": {s: {"n": None, **b} for s, b in sexes.items()}}
    targets = {pop_id: into / f"{pop_id}.json" for pop_id in docs}
    previous = {pop_id: target.read_bytes() if target.exists() else None for pop_id, target in targets.items()}
    written: list[Path] = []
    try:
        for pop_id, doc in docs.items():
            atomic_write_text(targets[pop_id], json.dumps(doc, indent=1) + "\n")
            written.append(targets[pop_id])
    except CrowdfaceError:
        for pop_id, target in targets.items():
            if target in written:
                if previous[pop_id] is None:
                    target.unlink(missing_ok=True)
                else:
                    atomic_write_bytes(target, previous[pop_id])
        raise
    return written
