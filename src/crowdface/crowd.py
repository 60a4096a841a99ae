"""The crowd: one typed object that the CLI, the report, the studio and the benchmarks share.

A `Crowd` owns its request (`CrowdSpec`), how its faces are made (`FaceSettings`), its
base mesh (`BaseMeshRef`, and through it the one face engine of that mesh), the norms each
member was drawn from (`NormTable` per population and sex, fixed when the crowd is made),
and per member its landmark configuration (N x L x 3, mm: the member itself) and the
sampled, requested and achieved values (N x M arrays, mm, in the order of `measurement_ids`,
each taken as its norm's source defines it). Its arrays are read-only: a read never changes a crowd, and an edit
(`with_member`) returns a new one. JSON exists only at the file boundary: `Crowd.load` and
`Crowd.save` (atomic; measurements.csv first, crowd.json, the source of truth, last).

crowd.json, format `crowdface-crowd/4` (format 3 loads as a crowd without bodies; formats 1
and 2 through a migration: their faces are solved from their requested values, under today's
definitions and norms):
- `spec`: name, size, female_percent, mix (percent), seed, sampler, truncate_sd, asymmetry,
  palette, nuance, ages and randomize_faces (false: every face is its group's mean at its
  age; files from before it have none and load as true);
- `faces`: solver, head_only and region, and once meshes are exported: mesh_dir, formats,
  per format its unit, landmark file and vertical offset (mm), and the accuracy (mm);
- `base_mesh`: `default: true` (MakeHuman's mesh in the installed anny wheel and the landmark
  file shipped in crowdface's data), or `mesh_file` and `landmark_file` relative to the
  crowd's folder (a custom pair is copied into `base_mesh/` there), with their digests,
  checked on load;
  and the base mesh's own measurement values (mm);
- `populations` (label, file version, ages, citation), `measurement_set` (file, version, ids);
- `norms`: per "population/sex" the mean and SD (mm), derived flag, method, source and
  definition (x, y, z: a projection on that axis; 3d: the straight line) of every
  measurement, in `measurement_set.ids` order, at the records' own age, with each mean's
  change per year (`age_slope_mm_per_year`) and that age (`reference_age_years`);
- `members`: id, index, sex, population, `age_years` (whole years; null: unknown), rerolls, `landmarks_mm` (L x 3, in
  `measurement_set.landmark_ids` order) and `sampled_mm`, `requested_mm`, `achieved_mm`
  (null until a mesh was measured), each in `measurement_set.ids` order; with bodies also
  `body_requested` and `body_achieved` (mm, weight kg, in `bodies.ids` order; achieved null
  until a mesh was measured), `body_controls` (MakeHuman target weights, `bodies.controls`),
  `makehuman_age_weights` (the young and old stages its macro targets were blended by; a
  record, decided by the age) and `nuance` (weights of `bodies.nuance_axes`);
- `bodies` (MakeHuman's mesh only): ids, units, controls, nuance_axes, and per
  "population/sex" the body norms (mean, SD, derived, source, change per year and its
  reference age) and how the body follows the head (head_ids, gain, residual:
  anthropometry.body.BodyNorms).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
import zipfile
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from crowdface import __version__
from crowdface.anthropometry.ages import valid_ages
from crowdface.anthropometry.body import BODY_IDS, BODY_MEASURES, BodyNorms, tolerance
from crowdface.anthropometry.measurements import DEFINITIONS, MeasurementSet, load_measurement_set
from crowdface.anthropometry.populations import (SEXES, Norm, Population, complete_norms, definitions_of,
                                                 load_populations)
from crowdface.cache import VERSION_DIGITS, file_digest
from crowdface.data import DEFAULT_LANDMARK_FILE, MEASUREMENT_FILE
from crowdface.appearance import Look, Palette, member_look
from crowdface.errors import CrowdfaceError, NotFound
from crowdface.exchange.clusters import GALLERY_CLUSTERS
from crowdface.atomic import atomic_file, atomic_write_bytes, atomic_write_text, folder_lock
from crowdface.geometry.basemesh import DEFAULT_MESH_IN_ANNY, base_values, read_landmark_file
from crowdface.geometry.engine import BATCH, FaceEngine, MemberGeometry, SolverWeights, face_engine
from crowdface.geometry.body import AGE_STAGES, CONTROL_LIMITS, CONTROLS, age_weights, body_shaper
from crowdface.geometry.nuance import NUANCE_IDS, nuance_basis, valid_strength
from crowdface.geometry.solver import SOLVERS

CROWD_FORMAT = "crowdface-crowd/6"
FORMAT_5 = "crowdface-crowd/5"  # format 6 with every member's arrays inline: loads as it is
LEGACY_FORMAT_1 = "crowdface-crowd/1"
LEGACY_FORMAT_2 = "crowdface-crowd/2"
FORMAT_3 = "crowdface-crowd/3"  # format 4 without bodies: loads as a crowd whose members keep the base body
FORMAT_4 = "crowdface-crowd/4"  # format 5 without ages: loads as a crowd of members at their norms' own age
CROWD_FILE = "crowd.json"
# Past this many members, the members' arrays (landmarks, values, body values, target
# weights, nuance) go to a numpy sidecar beside crowd.json, crowdface-members-<digest>.npz,
# which crowd.json names: a 10,000-member crowd.json with them inline is 34 MB and took 7 s to
# save and 4 s to load here (the JSON coder's time); a 100,000-member one, extrapolated, a
# minute and 2 GB. Up to it, everything stays in crowd.json, readable with any JSON parser.
INLINE_MEMBERS = 1000
MEMBER_ARRAYS_PREFIX = "crowdface-members-"
# The per-member arrays (crowd.json member keys, Crowd fields): mm, body values mm (weight kg).
MEMBER_ARRAYS = {"landmarks_mm": "landmarks", "sampled_mm": "sampled", "requested_mm": "requested",
                 "achieved_mm": "achieved"}
BODY_ARRAYS = {"body_requested": "body_requested", "body_achieved": "body_achieved",
               "body_controls": "body_controls", "nuance": "nuance"}
CSV_FILE = "measurements.csv"
BASE_MESH_DIR = "base_mesh"
# Values are stored to 0.1 um: far below any anthropometric precision (calipers read 1 mm,
# 3D scans ~0.1 mm), and short enough that a 10,000-member crowd.json stays tens of MB.
STORED_DECIMALS = 4
# How near a half (in units of the last stored digit) a scaled value must come for
# stored_array to round it with Python's round(): far above x * 10^4's floating error (2e-9
# for 2 m in mm), far below any real value's chance of landing there (2 in a million).
STORED_HALF_MARGIN = 1e-6
# The fold guard (Crowd._unfolded): how much higher a folded member's macro height is held, and
# how often. Derived from the one member it was made for (folded up to height 0, clean from
# 0.5, solved to -0.21): steps of a quarter reach 0.5 in three.
FOLD_HEIGHT_STEP = 0.25
FOLD_RETRIES = 4
UNITS = {"measurements": "mm", "mesh_exports": "glTF in metres, OBJ in millimetres; Y up, Z forward"}


def stored(value: float) -> float:
    return round(float(value), STORED_DECIMALS)


def stored_array(values: np.ndarray) -> np.ndarray:
    """stored() of every value, as every earlier crowd was written (Python's correctly rounded
    round()), vectorised: numpy's k / 10^d for the integer k nearest x * 10^d is the same double
    wherever x * 10^d is not within its floating error of a half; those few values (and huge or
    non-finite ones) go through round() itself. Five times faster, for 50 million values."""
    x = np.asarray(values, dtype=float)
    scale = 10.0 ** STORED_DECIMALS
    scaled = x * scale
    out = np.round(scaled) / scale
    with np.errstate(invalid="ignore"):
        doubtful = ~(np.abs(scaled - np.floor(scaled) - 0.5) > STORED_HALF_MARGIN) | ~(np.abs(scaled) < 2.0 ** 52)
    out[doubtful] = [stored(v) for v in x[doubtful]]
    return out


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array)
    array.flags.writeable = False
    return array


def member_id(index: int, size: int) -> str:
    return f"crowd_{index + 1:0{max(4, len(str(size)))}d}"


def parse_mix(text: str) -> dict[str, float]:
    """'POP_A=40,POP_B=60' -> {'POP_A': 40.0, 'POP_B': 60.0}."""
    mix: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if "=" not in part:
            raise CrowdfaceError(f"mix entry '{part}' must look like POPULATION=PERCENT")
        key, _, value = part.partition("=")
        key = key.strip()
        try:
            pct = float(value)
        except ValueError:
            raise CrowdfaceError(f"mix entry '{part}': '{value}' is not a percentage") from None
        if key in mix:
            raise CrowdfaceError(f"population '{key}' appears twice in the mix")
        mix[key] = pct
    return mix


# The gaussian sampler's default truncation: each factor and measurement within +/- 3 SD
# (3DFN women's fitted model keeps 7,631 of its 8,192 faces inside on all 74 measurements).
DEFAULT_TRUNCATE_SD = 3.0


def valid_truncation(sd) -> bool:
    return isinstance(sd, (int, float)) and not isinstance(sd, bool) and bool(np.isfinite(sd)) and sd > 0


def valid_asymmetry(strength) -> bool:
    return (isinstance(strength, (int, float)) and not isinstance(strength, bool) and bool(np.isfinite(strength))
            and 0 <= strength <= 1)


@dataclass(frozen=True)
class CrowdSpec:
    """What the artist asked for: values in percent, the seed, the sampler."""

    name: str
    size: int
    female_percent: float
    mix: dict[str, float]
    seed: int
    sampler: str = "gaussian"
    truncate_sd: float = DEFAULT_TRUNCATE_SD
    asymmetry: float = 1.0  # left/right asymmetry strength: 1 is the thesis's +/- 5 % per region, 0 none
    palette: Palette = Palette()  # the skin and iris colours members draw from (crowdface.appearance)
    nuance: float = 1.0  # the shape between landmarks (geometry.nuance): 0 none, 1 its documented default
    # Whole years, inclusive (anthropometry.ages); None: each population's own adults, at the
    # ages its records have them.
    ages: tuple[int, int] | None = None
    # False: every member's face is its population's mean for its sex and age (the thesis's
    # "Randomize facial measures: Off"); sexes, populations, ages and bodies are drawn as ever.
    randomize_faces: bool = True

    def __post_init__(self):
        """What a request is on its own; what it asks of the populations is `request_errors`'s."""
        if not (isinstance(self.name, str) and 0 < len(self.name) <= 200 and self.name.isprintable()
                and "/" not in self.name and "\\" not in self.name):
            raise CrowdfaceError(f"the crowd name {self.name!r} must be 1-200 printable characters without / or \\")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**63:
            raise CrowdfaceError(f"the seed must be a whole number from 0 to 2^63 - 1, got {self.seed}")
        if not valid_truncation(self.truncate_sd):
            raise CrowdfaceError(f"--truncate must be a positive, finite number of SDs, got {self.truncate_sd}")
        if not valid_asymmetry(self.asymmetry):
            raise CrowdfaceError(f"--asymmetry must be a strength from 0 (none) to 1 (the thesis's +/- 5 %), "
                                 f"got {self.asymmetry}")
        if not valid_strength(self.nuance):
            raise CrowdfaceError(f"--nuance must be a strength from 0 (none) to 1 (the default), got {self.nuance}")
        if not isinstance(self.palette, Palette):
            raise CrowdfaceError("the palette must be a crowdface.appearance.Palette")
        if self.ages is not None:
            object.__setattr__(self, "ages", valid_ages(self.ages))
        if not (isinstance(self.female_percent, (int, float)) and np.isfinite(self.female_percent)):
            raise CrowdfaceError(f"the share of women must be a finite percentage, got {self.female_percent}")
        if not isinstance(self.randomize_faces, bool):
            raise CrowdfaceError(f"randomize_faces must be true or false, got {self.randomize_faces!r}")

    def as_json(self) -> dict:
        return {**asdict(self), "palette": self.palette.as_json()}

    @classmethod
    def from_json(cls, doc: dict) -> "CrowdSpec":
        return cls(name=str(doc["name"]), size=int(doc["size"]), female_percent=float(doc["female_percent"]),
                   mix={str(k): float(v) for k, v in doc["mix"].items()}, seed=int(doc["seed"]),
                   sampler=str(doc.get("sampler", "gaussian")),
                   truncate_sd=float(doc.get("truncate_sd", DEFAULT_TRUNCATE_SD)),
                   asymmetry=float(doc.get("asymmetry", 1.0)), palette=Palette.from_json(doc.get("palette")),
                   nuance=float(doc.get("nuance", 1.0)),
                   ages=None if doc.get("ages") is None else tuple(int(v) for v in doc["ages"]),
                   # As written (a non-bool is refused by name); crowds from before it were randomized.
                   randomize_faces=doc.get("randomize_faces", True))


@dataclass(frozen=True)
class FaceSettings:
    """How the crowd's faces are made; every consumer (export, report, studio) uses these."""

    solver: str = "joint"
    head_only: bool = False

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise CrowdfaceError(f"unknown solver '{self.solver}' (use {' or '.join(SOLVERS)})")

    @property
    def region(self) -> str:
        return "head only" if self.head_only else "full body, new head"


@dataclass(frozen=True)
class BaseMeshRef:
    """The crowd's base mesh: MakeHuman's default pair (both paths None) or a custom pair."""

    mesh_path: Path | None = None
    landmark_path: Path | None = None

    def __post_init__(self):
        if (self.mesh_path is None) != (self.landmark_path is None):
            raise CrowdfaceError("a custom base mesh needs both the mesh (OBJ) and its landmark file")

    @property
    def default(self) -> bool:
        return self.mesh_path is None

    @property
    def name(self) -> str:
        return read_landmark_file(self.landmark_path or DEFAULT_LANDMARK_FILE).get("name", "")

    def engine(self) -> FaceEngine:
        return face_engine(self.mesh_path, self.landmark_path)

    def values(self, mset: MeasurementSet) -> dict[str, float]:
        """The base mesh's own measurement values (mm)."""
        return base_values(self.mesh_path, self.landmark_path, mset)


@dataclass(frozen=True, eq=False)
class NormTable:
    """The norms of one population and sex, per measurement (M,), as the crowd was drawn from them."""

    mean: np.ndarray  # mm
    sd: np.ndarray  # mm
    derived: np.ndarray  # bool
    method: tuple[str, ...]  # "" for data; transfer, rule or convention when derived
    source: tuple[str, ...]
    definitions: tuple[str, ...]  # how each is measured: x, y, z (projection) or 3d (straight line)
    # The means' change per year of age (M,) mm/year (the population model's, see
    # LandmarkModel.set_ages) and the age the means are at; None / NaN: no change with age.
    age_slope: np.ndarray | None = None
    reference_age: float = float("nan")

    @classmethod
    def from_norms(cls, norms: dict[str, Norm], mset: MeasurementSet) -> "NormTable":
        ids = mset.ids
        return cls(_frozen([norms[i].mean for i in ids]), _frozen([norms[i].sd for i in ids]),
                   _frozen([bool(norms[i].derived) for i in ids]), tuple(norms[i].method for i in ids),
                   tuple(norms[i].source for i in ids), definitions_of(norms, mset))

    def with_ages(self, slope: np.ndarray | None, reference_age: float) -> "NormTable":
        if slope is None or not np.isfinite(reference_age):
            return self
        return replace(self, age_slope=_frozen(slope), reference_age=float(reference_age))

    def at_age(self, age: float) -> "NormTable":
        """These norms for a member aged `age` years: the means moved along their slopes (the
        SDs stay: anthropometry.ages); unchanged for an unknown age or norms without ages."""
        if self.age_slope is None or not (np.isfinite(age) and np.isfinite(self.reference_age)):
            return self
        return replace(self, mean=_frozen(self.means_at(np.array([age]))[0]))

    def means_at(self, ages: np.ndarray) -> np.ndarray:
        """(N, M) mm: the means for members aged `ages` (N,) years (NaN: the records' own age)."""
        ages = np.asarray(ages, dtype=float)
        if self.age_slope is None or not np.isfinite(self.reference_age):
            return np.repeat(self.mean[None], len(ages), axis=0)
        return self.mean[None] + self.age_slope[None] * np.nan_to_num(ages - self.reference_age)[:, None]

    @property
    def mset(self) -> MeasurementSet:
        """The measurement set as these norms' sources measured it."""
        return _measurement_set_defined(self.definitions)

    @cached_property
    def weights(self) -> SolverWeights:
        guessed = self.derived & np.array([m == "rule" for m in self.method])
        return SolverWeights(self.sd, self.derived, guessed)

    def as_json(self) -> dict:
        ages = ({} if self.age_slope is None else
                {"age_slope_mm_per_year": [float(v) for v in self.age_slope], "reference_age_years": self.reference_age})
        return {"mean_mm": [float(v) for v in self.mean], "sd_mm": [float(v) for v in self.sd],
                "derived": [bool(v) for v in self.derived], "method": list(self.method), "source": list(self.source),
                "definition": list(self.definitions), **ages}

    @classmethod
    def from_json(cls, doc: dict, order: np.ndarray) -> "NormTable":
        definitions = tuple(str(doc["definition"][k]) for k in order)
        if any(d not in DEFINITIONS for d in definitions):
            raise CrowdfaceError(f"norms: a definition is not one of {', '.join(DEFINITIONS)}")
        table = cls(_frozen(np.asarray(doc["mean_mm"], float)[order]), _frozen(np.asarray(doc["sd_mm"], float)[order]),
                    _frozen(np.asarray(doc["derived"], bool)[order]), tuple(doc["method"][k] for k in order),
                    tuple(doc["source"][k] for k in order), definitions)
        if "age_slope_mm_per_year" in doc:
            slope = np.asarray(doc["age_slope_mm_per_year"], float)[order]
            table = table.with_ages(slope, float(doc["reference_age_years"]))
        return table


@lru_cache(maxsize=64)
def _measurement_set_defined(definitions: tuple[str, ...]) -> MeasurementSet:
    return load_measurement_set().with_definitions(definitions)


@dataclass(frozen=True)
class PopulationRecord:
    """Which population file a crowd was drawn from (its version is the file's digest)."""

    label: str
    version: str
    file: str
    age_range: str
    citation: str

    @classmethod
    def of(cls, pop: Population) -> "PopulationRecord":
        return cls(pop.label, pop.version, pop.path.name, pop.age_range, pop.citation)

    @classmethod
    def from_json(cls, doc: dict) -> "PopulationRecord":
        return cls(str(doc["label"]), str(doc["version"]), str(doc["file"]), str(doc.get("age_range", "")),
                   str(doc.get("citation", "")))


@dataclass(frozen=True)
class ExportedFiles:
    """One kind of exported mesh file: its unit, its landmark file (relative to the crowd) and,
    for per-member files, the offset (mm) from the base mesh's frame to the file's frame."""

    unit: str
    mesh_unit_mm: float
    landmark_file: str
    vertical_offset_mm: float | None = None
    layout: str | None = None
    positions: str | None = None

    def as_json(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class ExportRecord:
    """What the last export wrote, and how close its meshes came to the requests (mm)."""

    formats: tuple[str, ...]
    mesh_dir: str
    files: dict[str, ExportedFiles]
    mean_abs_error_mm: float
    max_abs_error_mm: float
    rig: str = "none"  # the skeleton in the member GLBs (geometry.skeleton.RIG_NAMES), or none
    morphs: tuple[str, ...] = ()  # the morph groups in the member GLBs (pipeline.MORPH_GROUPS)
    gallery_encoding: str = "plain"  # exchange.gltf.GALLERY_ENCODINGS
    lods: int = 1  # levels of detail per member GLB (exchange.topology.LOD_RATIOS); 0 without GLBs
    gallery_lod: int = 0  # the gallery busts' level of detail
    # Past this many members the gallery's similar members share busts (exchange.clusters); 0: never.
    gallery_clusters: int = GALLERY_CLUSTERS

    def options(self) -> dict:
        """What pipeline.export_meshes needs to export the crowd again as it was exported: the
        rig, morphs and levels where the last export had formats that carry them, else the
        defaults."""
        options = {"gallery_encoding": self.gallery_encoding, "gallery_lod": self.gallery_lod,
                   "gallery_clusters": self.gallery_clusters}
        if any(f in ("glb", "usd", "fbx") for f in self.formats):
            options.update(rig=self.rig, morphs=list(self.morphs) or ["none"])
        if self.lods:
            options["lods"] = self.lods
        return options

    def as_json(self) -> dict:
        return {"mesh_dir": self.mesh_dir, "formats": list(self.formats), "rig": self.rig,
                "morphs": list(self.morphs), "gallery_encoding": self.gallery_encoding, "lods": self.lods,
                "gallery_lod": self.gallery_lod, "gallery_clusters": self.gallery_clusters,
                "files": {k: f.as_json() for k, f in self.files.items()},
                "accuracy_mm": {"mean_abs": self.mean_abs_error_mm, "max_abs": self.max_abs_error_mm}}

    @classmethod
    def from_json(cls, doc: dict) -> "ExportRecord | None":
        if "files" not in doc:
            return None
        return cls(tuple(doc.get("formats", ())), str(doc.get("mesh_dir", "meshes")),
                   {k: ExportedFiles(**f) for k, f in doc["files"].items()},
                   float(doc["accuracy_mm"]["mean_abs"]), float(doc["accuracy_mm"]["max_abs"]),
                   str(doc.get("rig", "none")), tuple(str(m) for m in doc.get("morphs", ())),
                   str(doc.get("gallery_encoding", "quantized" if "gallery" in doc["files"] else "plain")),
                   int(doc.get("lods", 1)), int(doc.get("gallery_lod", 0)),
                   int(doc.get("gallery_clusters", GALLERY_CLUSTERS)))


def group_key(population: str, sex: str) -> str:
    return f"{population}/{sex}"


@dataclass(frozen=True)
class Member:
    """One member, read-only: values (M,) in mm in the crowd's measurement order."""

    index: int
    id: str
    sex: str
    population: str
    rerolls: int
    landmarks: np.ndarray  # (L, 3)
    sampled: np.ndarray
    requested: np.ndarray
    achieved: np.ndarray  # NaN until a mesh was measured
    norms: NormTable
    body_requested: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (B,) mm, weight kg; empty: no body
    body_achieved: np.ndarray = field(default_factory=lambda: np.zeros(0))  # NaN until a mesh was measured
    body_controls: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (C,) MakeHuman target weights
    body_norms: BodyNorms | None = None
    age: float = float("nan")  # whole years; NaN: unknown (an older crowd, a population without ages)


@dataclass(frozen=True, eq=False)
class Crowd:
    spec: CrowdSpec
    faces: FaceSettings
    base_mesh: BaseMeshRef
    measurement_ids: tuple[str, ...]
    base_values: dict[str, float]  # mm, the base mesh's own values
    populations: dict[str, PopulationRecord]
    norms: dict[str, NormTable]  # per group_key(population, sex)
    ids: tuple[str, ...]
    sexes: tuple[str, ...]
    member_populations: tuple[str, ...]
    rerolls: np.ndarray  # (N,) int
    landmarks: np.ndarray  # (N, L, 3) mm: each member's face, in the measurement set's landmark order
    sampled: np.ndarray  # (N, M) mm
    requested: np.ndarray  # (N, M) mm
    achieved: np.ndarray  # (N, M) mm, NaN rows where no mesh was measured
    exports: ExportRecord | None = None  # what the last export wrote
    measurement_set_version: str | None = None  # digest of the measurement file it was made with (None: this one)
    # Bodies (anthropometry.body, geometry.body): none (an older crowd, a custom base mesh) or
    # per member the body measures (N, B; mm, weight kg) it asks for and reaches, and the
    # MakeHuman target weights (N, C) that shape it, in BODY_IDS and CONTROLS order.
    body_norms: dict[str, BodyNorms] = field(default_factory=dict)  # per group_key(population, sex)
    body_requested: np.ndarray | None = None
    body_achieved: np.ndarray | None = None
    body_controls: np.ndarray | None = None
    nuance: np.ndarray | None = None  # (N, A) weights of geometry.nuance's axes, with bodies
    ages: np.ndarray | None = None  # (N,) whole years (anthropometry.ages); NaN: unknown

    def __post_init__(self):
        n, m = len(self.ids), len(self.measurement_ids)
        ages = np.full(n, np.nan) if self.ages is None else np.asarray(self.ages, dtype=float)
        if ages.shape != (n,):
            raise CrowdfaceError(f"crowd '{self.spec.name}': ages has shape {ages.shape}, expected ({n},)")
        object.__setattr__(self, "ages", _frozen(ages))
        b, c, a = (len(BODY_IDS), len(CONTROLS), len(NUANCE_IDS)) if self.body_norms else (0, 0, 0)
        for name, width, fill in (("body_requested", b, 0.0), ("body_achieved", b, np.nan),
                                  ("body_controls", c, 0.0), ("nuance", a, 0.0)):
            array = getattr(self, name)
            array = None if array is None else np.asarray(array, dtype=float)
            if array is None or (array.size == 0 and width):  # none yet: not measured, not shaped
                array = np.full((n, width), fill)
            if array.shape != (n, width):
                raise CrowdfaceError(f"crowd '{self.spec.name}': {name} has shape {array.shape}, expected ({n}, {width})")
            object.__setattr__(self, name, _frozen(array))
        if self.body_norms:
            missing = sorted({group_key(p, s) for p, s in zip(self.member_populations, self.sexes)} - set(self.body_norms))
            if missing:
                raise CrowdfaceError(f"crowd '{self.spec.name}': no body norms for {', '.join(missing)}")
        for name in ("sampled", "requested", "achieved"):
            array = getattr(self, name)
            if array.shape != (n, m):
                raise CrowdfaceError(f"crowd '{self.spec.name}': {name} has shape {array.shape}, expected ({n}, {m})")
            object.__setattr__(self, name, _frozen(np.asarray(array, dtype=float)))
        landmarks = np.asarray(self.landmarks, dtype=float)
        if landmarks.shape != (n, len(self.mset.landmark_ids), 3) or not np.isfinite(landmarks).all():
            raise CrowdfaceError(f"crowd '{self.spec.name}': landmarks must be ({n}, {len(self.mset.landmark_ids)}, 3) "
                                 f"finite mm, got shape {landmarks.shape}")
        object.__setattr__(self, "landmarks", _frozen(landmarks))
        object.__setattr__(self, "rerolls", _frozen(np.asarray(self.rerolls, dtype=int)))

    # ------------------------------------------------------------ reading

    @property
    def name(self) -> str:
        return self.spec.name

    def __len__(self) -> int:
        return len(self.ids)

    def index_of(self, member_id: str) -> int:
        try:
            return self._index[member_id]
        except KeyError:
            raise NotFound(f"no member '{member_id}' in crowd '{self.name}'") from None

    @cached_property
    def _index(self) -> dict[str, int]:
        return {mid: i for i, mid in enumerate(self.ids)}

    def member(self, which: int | str) -> Member:
        i = self.index_of(which) if isinstance(which, str) else int(which)
        return Member(i, self.ids[i], self.sexes[i], self.member_populations[i], int(self.rerolls[i]),
                      self.landmarks[i], self.sampled[i], self.requested[i], self.achieved[i], self.norms_of(i),
                      self.body_requested[i], self.body_achieved[i], self.body_controls[i],
                      self.body_norms_of(i), float(self.ages[i]))

    def members(self) -> list[Member]:
        return [self.member(i) for i in range(len(self))]

    def export_options(self) -> dict:
        """What pipeline.export_meshes needs to export the crowd again as it was last exported
        (ExportRecord.options); {} (the defaults) for a crowd never exported."""
        return self.exports.options() if self.exports else {}

    def look(self, i: int) -> Look:
        """Member i's skin and iris colours: a function of (seed, i, its population) and the palette."""
        return member_look(self.spec.palette, self.spec.seed, i, self.member_populations[i])

    def norms_of(self, i: int) -> NormTable:
        """Member i's norms at its age (the group's, in `norms`, are at the records' own)."""
        return self.norms[group_key(self.member_populations[i], self.sexes[i])].at_age(float(self.ages[i]))

    def body_norms_of(self, i: int) -> BodyNorms | None:
        """Member i's body norms at its age; None for a crowd without bodies."""
        norms = self.body_norms.get(group_key(self.member_populations[i], self.sexes[i]))
        return None if norms is None else norms.at_age(float(self.ages[i]))

    @property
    def groups(self) -> list[tuple[str, str]]:
        """(population, sex) per member."""
        return list(zip(self.member_populations, self.sexes))

    @cached_property
    def mset(self) -> MeasurementSet:
        return load_measurement_set()

    @cached_property
    def engine(self) -> FaceEngine:
        """The face engine of this crowd's own base mesh: no consumer can pick another."""
        return self.base_mesh.engine()

    def __getstate__(self) -> dict:
        """Pickled without its engine (a cluster worker builds its own, once, from the base
        mesh and the disk cache, rather than receiving tens of MB with every crowd)."""
        state = dict(self.__dict__)
        state.pop("engine", None)
        state.pop("body", None)
        return state

    @property
    def has_achieved(self) -> bool:
        return bool(np.isfinite(self.achieved).all(axis=1).any())

    def mset_of(self, i: int) -> MeasurementSet:
        """The measurement set as member i's norms define each measurement."""
        return self.norms_of(i).mset

    def geometry(self, i: int, requested: np.ndarray | None = None) -> MemberGeometry:
        """Member i's face, on its body; given `requested` values (mm), the face solved from
        member i's landmarks by the change from its current requests (what an edit would
        make): values left as they are keep the face as it is, also where a thesis-sampled
        face does not meet its request."""
        table = self.norms_of(i)
        offsets = self.body_offsets([i])
        offsets = None if offsets is None else offsets[0]
        if requested is None or np.array_equal(np.asarray(requested, dtype=float), self.requested[i]):
            return self.engine.member_geometry(self.landmarks[i], table.mset, offsets=offsets)
        target = table.mset.measure(self.landmarks[i]) + (np.asarray(requested, dtype=float) - self.requested[i])
        return self.engine.member_geometry(self.landmarks[i], table.mset, target, table.weights, self.faces.solver,
                                           offsets=offsets)

    @property
    def has_bodies(self) -> bool:
        return bool(self.body_norms)

    @cached_property
    def body(self):
        """The body shaper of this crowd's base mesh (geometry.body), or None without bodies."""
        return body_shaper(self.engine) if self.has_bodies else None

    def body_offsets(self, rows, controls: np.ndarray | None = None) -> np.ndarray | None:
        """(N, V, 3) mm: the bodies of members `rows` (their sex shape and target weights, or
        `controls` (N, C) in their place) and their nuance; None for a crowd without bodies."""
        if not self.has_bodies:
            return None
        rows = np.asarray(rows, dtype=int)
        controls = self.body_controls[rows] if controls is None else np.atleast_2d(controls)
        out = nuance_basis(self.engine).offsets(self.nuance[rows])
        for sex in set(self.sexes[i] for i in rows):
            mine = np.array([k for k, i in enumerate(rows) if self.sexes[i] == sex])
            out[mine] += self.body.offsets(sex, controls[mine], self.ages[rows[mine]])
        return out

    def meshes(self, start: int, stop: int, landmarks: np.ndarray | None = None,
               controls: np.ndarray | None = None) -> np.ndarray:
        """(stop - start, V, 3) mm: members start..stop-1, faces on their bodies (their target
        weights, or `controls` in their place), standing on the base mesh's floor (the body
        frame of full-body exports)."""
        landmarks = self.landmarks[start:stop] if landmarks is None else landmarks
        return self.engine.deform_with(landmarks, self.body_offsets(np.arange(start, stop), controls))

    def head_frame(self, meshes: np.ndarray, start: int) -> np.ndarray:
        """Meshes of members start.. in the head frame (busts, head-only exports, the studio):
        each moved so that its landmarks are the member's `landmarks`."""
        if not self.has_bodies:
            return meshes
        return self.engine.head_frame_of(meshes, self.landmarks[start:start + len(meshes)])

    def rest_meshes(self, start: int, stop: int) -> np.ndarray | None:
        """Members start..stop-1's bodies with the base mesh's face (what a body alone made:
        the reference a face's folds are judged against); None without bodies."""
        if not self.has_bodies:
            return None
        return self.meshes(start, stop, np.repeat(self.engine.base_landmarks[None], stop - start, axis=0))

    def mesh_batches(self):
        """(first member index, meshes (B, V, 3) mm) of every member, B at a time, so a large
        crowd never holds all its meshes at once."""
        for start in range(0, len(self), BATCH):
            yield start, self.meshes(start, min(start + BATCH, len(self)))

    def solve_bodies(self, rows, requested: np.ndarray, landmarks: np.ndarray | None = None,
                     progress=None) -> np.ndarray:
        """(N, C) target weights that shape members `rows` to body values `requested` (N, B),
        with their faces (`landmarks` (N, L, 3) mm, default theirs) on top: stature includes
        the head the face pipeline made. `progress(done)` hears of every batch solved."""
        rows = np.asarray(rows, dtype=int)
        requested = np.atleast_2d(requested)
        landmarks = self.landmarks[rows] if landmarks is None else np.asarray(landmarks)
        controls = np.zeros((len(rows), len(CONTROLS)))
        # Solved together: one sex of one export batch (members start..start+BATCH-1), so a
        # member's weights come out the same, bit for bit, whichever batches, processes or
        # machines solve the crowd (numpy's batched products need not round alike otherwise).
        for key in sorted({(i // BATCH, self.sexes[i]) for i in rows}):
            chunk = np.array([k for k, i in enumerate(rows) if (i // BATCH, self.sexes[i]) == key])

            # Each member's face and nuance on the base body; its body's offsets are added as the
            # face rig carries them (FaceEngine.carried), so each step's mesh is the exported one.
            rest = self.engine.deform_with(landmarks[chunk], nuance_basis(self.engine).offsets(self.nuance[rows[chunk]]))
            solved, reached = self.body.solve(key[1], requested[chunk], rest, self.ages[rows[chunk]], self.engine.carried)
            controls[chunk] = self._unfolded(rows[chunk], key[1], requested[chunk], rest, landmarks[chunk], solved, reached)
            if progress:
                progress(len(chunk))
        return controls

    def _unfolded(self, rows: np.ndarray, sex: str, requested: np.ndarray, rest: np.ndarray, landmarks: np.ndarray,
                  controls: np.ndarray, reached: np.ndarray) -> np.ndarray:
        """Members whose body values the targets cannot all meet are driven to the controls'
        bounds, where MakeHuman's targets combine as no measured body does: one such, a +3 SD
        NIOSH African-American woman (weight and muscle at their bounds), was solved to macro
        height -0.21, where her face folded 44 triangles under the jaw (MakeHuman's height
        target scales the head too); she folds at any height up to 0 and at none from 0.5.
        Such a member whose face folds is solved again with her macro height held
        FOLD_HEIGHT_STEP higher, up to FOLD_RETRIES times: `controls` (N, C) so mended.
        Members that meet their values are not checked (a fold costs two deformations to find):
        of 360 members drawn to 3 SD, the one that folded had missed her weight."""
        missed = np.flatnonzero((np.abs(reached - requested) > tolerance(requested)).any(axis=1))
        height = list(CONTROLS).index("height")
        controls = controls.copy()
        for _ in range(FOLD_RETRIES):
            if not len(missed):
                break
            offsets = self.body_offsets(rows[missed], controls[missed])
            base_face = np.repeat(self.engine.base_landmarks[None], len(missed), axis=0)
            folds = self.engine.flipped(self.engine.deform_with(landmarks[missed], offsets),
                                        self.engine.deform_with(base_face, offsets)).any(axis=1)
            missed = missed[folds]
            if not len(missed):
                break
            lower = np.tile(-CONTROL_LIMITS, (len(missed), 1))
            lower[:, height] = np.minimum(controls[missed, height] + FOLD_HEIGHT_STEP, CONTROL_LIMITS[height])
            controls[missed], _reached = self.body.solve(sex, requested[missed], rest[missed], self.ages[rows[missed]],
                                                         self.engine.carried, lower)
        return controls

    @property
    def bodies_shaped(self) -> bool:
        """Whether every member's target weights are solved (sampling leaves them NaN when the
        export's batches are to solve them: pipeline.sample_crowd)."""
        return not self.has_bodies or bool(np.isfinite(self.body_controls).all())

    def measure_bodies(self, meshes: np.ndarray) -> np.ndarray:
        """(N, B) body measures (mm, weight kg) of member meshes (N, V, 3); (N, 0) without bodies."""
        return self.body.measure(meshes) if self.has_bodies else np.zeros((len(meshes), 0))

    def measure(self, landmarks: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Values (N, M) mm of landmark configurations (N, L, 3) of members `rows` (default:
        all), each taken as that member's norms define it."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows)
        out = np.zeros((len(rows), len(self.measurement_ids)))
        for key in {group_key(self.member_populations[i], self.sexes[i]) for i in rows}:
            mine = np.array([k for k, i in enumerate(rows)
                             if group_key(self.member_populations[i], self.sexes[i]) == key])
            out[mine] = self.norms[key].mset.measure(landmarks[mine])
        return out

    def column(self, measurement_id: str) -> int:
        """The column of a measurement in the crowd's arrays; unknown ids are refused."""
        self.mset.get(measurement_id)
        return self._column[measurement_id]

    @cached_property
    def _column(self) -> dict[str, int]:
        return {mid: k for k, mid in enumerate(self.measurement_ids)}

    # ------------------------------------------------------------ editing (a new crowd each time)

    def with_member(self, i: int, *, landmarks=None, sampled=None, requested=None, achieved=None,
                    rerolls=None, body_requested=None, body_achieved=None, body_controls=None,
                    nuance=None) -> "Crowd":
        changes = {}
        for name, row in (("landmarks", landmarks), ("sampled", sampled), ("requested", requested),
                          ("achieved", achieved), ("body_requested", body_requested),
                          ("body_achieved", body_achieved), ("body_controls", body_controls), ("nuance", nuance)):
            if row is not None:
                array = np.array(getattr(self, name))
                array[i] = row
                changes[name] = array
        if rerolls is not None:
            counts = np.array(self.rerolls)
            counts[i] = rerolls
            changes["rerolls"] = counts
        return replace(self, **changes)

    def with_achieved(self, achieved: np.ndarray, exports: ExportRecord | None = None,
                      body_achieved: np.ndarray | None = None) -> "Crowd":
        changes = {} if body_achieved is None else {"body_achieved": stored_array(body_achieved)}
        return replace(self, achieved=stored_array(achieved), exports=self.exports if exports is None else exports,
                       **changes)

    # ------------------------------------------------------------ files

    def write_measurements_csv(self, handle) -> None:
        """measurements.csv to a text file: one row per member, one column per measurement
        (mm): the requested value, and the achieved value on the mesh where meshes exist.
        Row by row, so a crowd of any size never holds the whole text."""
        with_achieved = self.has_achieved
        writer = csv.writer(handle, lineterminator="\n")
        body_units = [m.unit for m in BODY_MEASURES] if self.has_bodies else []
        body_ids = BODY_IDS if self.has_bodies else ()
        header = ["id", "sex", "population", "age_years"] + [f"{mid}_mm" for mid in self.measurement_ids]
        header += [f"{bid}_{unit}" for bid, unit in zip(body_ids, body_units)]
        if with_achieved:
            header += [f"{mid}_achieved_mm" for mid in self.measurement_ids]
            header += [f"{bid}_achieved_{unit}" for bid, unit in zip(body_ids, body_units)]
        writer.writerow(header)
        # Each row's numbers by one %-format of the whole row (a quarter of the time of an
        # f-string per value: 100,000 members' rows took 9 s); the same digits either way.
        requested = np.concatenate([self.requested, self.body_requested], axis=1)
        achieved = np.concatenate([self.achieved, self.body_achieved], axis=1) if with_achieved else requested[:, :0]
        requested_format, achieved_format = (",".join(["%.3f"] * a.shape[1]) for a in (requested, achieved))
        unmeasured = ~np.isfinite(achieved).all(axis=1)

        def fields(form: str, values: np.ndarray) -> list[str]:
            return (form % tuple(values.tolist())).split(",") if form else []

        for i in range(len(self)):
            age = f"{self.ages[i]:.0f}" if np.isfinite(self.ages[i]) else ""
            row = [self.ids[i], self.sexes[i], self.member_populations[i], age] + fields(requested_format, requested[i])
            if with_achieved:
                measured = fields(achieved_format, achieved[i])
                if unmeasured[i]:  # a value the mesh has none of stays empty
                    measured = ["" if not np.isfinite(v) else text for v, text in zip(achieved[i], measured)]
                row += measured
            writer.writerow(row)

    def save(self, directory: Path) -> None:
        """A custom base mesh first (copied beside the crowd), then measurements.csv, and
        crowd.json last: crowd.json is the source of truth."""
        if not self.bodies_shaped:  # a programming error, never a user's: the export solves them
            raise CrowdfaceError(f"crowd '{self.spec.name}': its bodies are not shaped yet (pipeline.shape_bodies)")
        directory = Path(directory)
        _copy_base_mesh(self.base_mesh, directory)
        sidecar = self._write_member_arrays(directory) if len(self) > INLINE_MEMBERS else None
        doc = self.to_json(directory, sidecar)
        with atomic_file(directory / CSV_FILE) as tmp, open(tmp, "w", encoding="utf-8", newline="") as handle:
            self.write_measurements_csv(handle)
        # Compact JSON: the C encoder writes it in a blink.
        atomic_write_text(directory / CROWD_FILE, json.dumps(doc, separators=(",", ":")) + "\n")
        for old in directory.glob(f"{MEMBER_ARRAYS_PREFIX}*.npz"):  # an earlier save's, now unnamed
            if old.name != sidecar:
                old.unlink(missing_ok=True)

    def _member_arrays(self) -> dict[str, np.ndarray]:
        fields = {**MEMBER_ARRAYS, **(BODY_ARRAYS if self.has_bodies else {})}
        return {key: np.ascontiguousarray(getattr(self, name), dtype=float) for key, name in fields.items()}

    def _write_member_arrays(self, directory: Path) -> str:
        """The sidecar of the members' arrays (float64, NaN rows where nothing was measured),
        named by the digest of its contents, so a crowd.json never names another save's."""
        arrays = self._member_arrays()
        name = f"{MEMBER_ARRAYS_PREFIX}{_arrays_digest(arrays)}.npz"
        if not (directory / name).exists():
            with atomic_file(directory / name) as tmp:
                np.savez(tmp, **arrays)
        return name

    def to_json(self, directory: Path, sidecar: str | None = None) -> dict:
        """crowd.json's document; with `sidecar`, the members' arrays are in that file
        (_write_member_arrays), not in their entries."""
        inline = sidecar is None
        old = age_weights(self.ages) if self.has_bodies else None
        return {
            "format": CROWD_FORMAT, "crowdface_version": __version__, "name": self.name, "units": UNITS,
            "spec": self.spec.as_json(),
            "faces": self.faces_json(),
            "populations": {pid: asdict(record) for pid, record in self.populations.items()},
            "measurement_set": {"file": MEASUREMENT_FILE.name,
                                "version": self.measurement_set_version or file_digest(MEASUREMENT_FILE, VERSION_DIGITS),
                                "ids": list(self.measurement_ids)},
            "base_mesh": {**_base_mesh_json(self.base_mesh, Path(directory)),
                          "base_values_mm": {k: float(v) for k, v in self.base_values.items()}},
            "norms": {key: table.as_json() for key, table in self.norms.items()},
            "members": [{"id": self.ids[i], "index": i, "sex": self.sexes[i], "population": self.member_populations[i],
                         "age_years": float(self.ages[i]) if np.isfinite(self.ages[i]) else None,
                         "rerolls": int(self.rerolls[i]),
                         **({"landmarks_mm": self.landmarks[i].tolist(), "sampled_mm": self.sampled[i].tolist(),
                             "requested_mm": self.requested[i].tolist(),
                             "achieved_mm": self.achieved[i].tolist() if np.isfinite(self.achieved[i]).all() else None}
                            if inline else {}),
                         **(self._body_json(i, inline, old[i]) if self.has_bodies else {})}
                        for i in range(len(self))],
            **({} if inline else {"member_arrays": {
                "file": sidecar, "format": "numpy .npz, float64, one row per member in members' order",
                "arrays": {key: list(array.shape) for key, array in self._member_arrays().items()},
                "units": "landmarks and values mm; body values mm, weight kg; achieved rows NaN where no "
                         "mesh was measured"}}),
            **({"bodies": {"ids": list(BODY_IDS), "units": [m.unit for m in BODY_MEASURES],
                           "controls": list(CONTROLS), "nuance_axes": list(NUANCE_IDS),
                           "norms": {key: norms.as_json() for key, norms in self.body_norms.items()}}}
               if self.has_bodies else {}),
        }

    def _body_json(self, i: int, inline: bool, age_weights_i: np.ndarray) -> dict:
        achieved = self.body_achieved[i]
        arrays = {"body_requested": self.body_requested[i].tolist(),
                  "body_achieved": achieved.tolist() if np.isfinite(achieved).all() else None,
                  "body_controls": self.body_controls[i].tolist(), "nuance": self.nuance[i].tolist()}
        # What MakeHuman's macro targets were blended by (recorded, not read back: the age decides them).
        return {**(arrays if inline else {}), "makehuman_age_weights": dict(zip(AGE_STAGES, age_weights_i.tolist()))}

    def faces_json(self) -> dict:
        out = {"solver": self.faces.solver, "head_only": self.faces.head_only, "region": self.faces.region}
        return {**out, **self.exports.as_json()} if self.exports else out

    @classmethod
    def load(cls, path: Path) -> "Crowd":
        path = Path(path)
        if path.is_dir():
            if not (path / CROWD_FILE).exists() and any(path.glob(f"{STAGING_PREFIX}*/{SWAP_MANIFEST}")):
                # The one write a read does: finishing a crowd that a killed run was swapping in.
                with folder_lock(path):
                    recover_interrupted_runs(path)
            path = path / CROWD_FILE
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise NotFound(f"no crowd at {path}") from None
        except OSError as exc:
            raise CrowdfaceError(f"cannot read {path}: {exc.strerror}") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CrowdfaceError(f"{path} is not a valid crowd file: {exc}") from exc
        if not isinstance(doc, dict) or doc.get("format") not in (CROWD_FORMAT, FORMAT_5, FORMAT_4, FORMAT_3,
                                                                  LEGACY_FORMAT_1, LEGACY_FORMAT_2):
            raise CrowdfaceError(f"{path} is not a crowd file (expected \"format\": \"{CROWD_FORMAT}\")")
        if not isinstance(doc.get("members"), list):
            raise CrowdfaceError(f"{path}: 'members' is missing or not a list")
        try:
            if doc["format"] == LEGACY_FORMAT_1:
                doc = migrate_format_1(doc)
            return cls.from_json(doc, path.parent)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            what = f"missing field {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"
            raise CrowdfaceError(f"{path}: malformed crowd file ({what})") from None

    @classmethod
    def from_json(cls, doc: dict, directory: Path) -> "Crowd":
        mset = load_measurement_set()
        legacy = doc.get("format") not in (CROWD_FORMAT, FORMAT_5, FORMAT_4, FORMAT_3)
        file_ids = list(doc["measurement_set"]["ids"])
        if not legacy and sorted(file_ids) != sorted(mset.ids):
            missing = sorted(set(mset.ids) - set(file_ids)) or sorted(set(file_ids) - set(mset.ids))
            raise CrowdfaceError(f"crowd '{doc.get('name')}' was made with another measurement set "
                                 f"(differs in {', '.join(missing[:5])})")
        # Columns of today's measurements in the file; a legacy file may lack some (filled below).
        column = np.array([file_ids.index(mid) if mid in file_ids else -1 for mid in mset.ids])
        members = doc["members"]
        if not isinstance(members, list) or not members:
            raise CrowdfaceError("'members' must be a non-empty list")
        m, n_lm = len(mset.ids), len(mset.landmark_ids)

        arrays = _read_member_arrays(doc["member_arrays"], Path(directory), members) if "member_arrays" in doc else None

        def matrix(key: str, measured: bool = False) -> np.ndarray:
            """Requests must be positive lengths; a value measured on a mesh only finite (a
            torn face can measure negative along an axis, and says so)."""
            if arrays is not None:
                values = _sidecar_array(arrays, key, (len(members), len(file_ids)))
                finite = np.isfinite(values).all(axis=1)
                good = (finite | np.isnan(values).all(axis=1)) if measured else (finite & (values > 0).all(axis=1))
                if not good.all():
                    kind = "finite values" if measured else "positive lengths"
                    raise CrowdfaceError(f"member {members[int(np.argmin(good))].get('id')}: {key} must be "
                                         f"{len(file_ids)} {kind} in mm")
                return np.where(column >= 0, values[:, np.maximum(column, 0)], np.nan)
            rows = []
            for member in members:
                row = member.get(key)
                if row is None and measured:
                    rows.append(np.full(m, np.nan))
                    continue
                values = np.asarray(row, dtype=float)
                if values.shape != (len(file_ids),) or not np.isfinite(values).all() or \
                        not (measured or (values > 0).all()):
                    kind = "finite values" if measured else "positive lengths"
                    raise CrowdfaceError(f"member {member.get('id')}: {key} must be {len(file_ids)} {kind} in mm")
                rows.append(np.where(column >= 0, values[np.maximum(column, 0)], np.nan))
            return np.array(rows).reshape(len(members), m)

        def landmark_array() -> np.ndarray:
            if arrays is not None:
                X = _sidecar_array(arrays, "landmarks_mm", (len(members), n_lm, 3))
                good = np.isfinite(X).all(axis=(1, 2))
                if not good.all():
                    raise CrowdfaceError(f"member {members[int(np.argmin(good))].get('id')}: landmarks_mm must be "
                                         f"{n_lm} x 3 finite mm")
                return X
            out = []
            for member in members:
                X = np.asarray(member.get("landmarks_mm"), dtype=float)
                if X.shape != (n_lm, 3) or not np.isfinite(X).all():
                    raise CrowdfaceError(f"member {member.get('id')}: landmarks_mm must be {n_lm} x 3 finite mm")
                out.append(X)
            return np.array(out)

        sexes = tuple(str(member["sex"]) for member in members)
        pops = tuple(str(member["population"]) for member in members)
        for member, sex in zip(members, sexes):
            if sex not in SEXES:
                raise CrowdfaceError(f"member {member.get('id')}: sex '{sex}' is not female or male")
        base_mesh = _base_mesh_from_json(doc["base_mesh"], Path(directory))
        base_vals = {k: float(v) for k, v in doc["base_mesh"]["base_values_mm"].items()}
        if legacy:
            if any(mid not in base_vals for mid in mset.ids):  # measurements added since
                base_vals = {**base_mesh.values(mset), **{k: v for k, v in base_vals.items() if k in mset.by_id}}
            norms = _legacy_norms(set(zip(pops, sexes)), base_vals, mset)
        else:
            norms = {key: NormTable.from_json(table, column) for key, table in doc["norms"].items()}
        for member, sex, pop in zip(members, sexes, pops):
            if group_key(pop, sex) not in norms:
                raise CrowdfaceError(f"member {member.get('id')}: no norms recorded for {pop} {sex}")
        faces = doc.get("faces", {})
        bodies = _bodies_from_json(doc.get("bodies"), members, set(zip(pops, sexes)), arrays)
        crowd = cls(spec=CrowdSpec.from_json(doc["spec"]),
                    faces=FaceSettings(str(faces.get("solver", "joint")), bool(faces.get("head_only", False))),
                    base_mesh=base_mesh, measurement_ids=tuple(mset.ids), base_values=base_vals,
                    populations={pid: PopulationRecord.from_json(r) for pid, r in doc["populations"].items()},
                    norms=norms,
                    ids=tuple(str(member["id"]) for member in members), sexes=sexes, member_populations=pops,
                    rerolls=np.array([int(member.get("rerolls", 0)) for member in members], dtype=int),
                    landmarks=np.zeros((len(members), n_lm, 3)) if legacy else landmark_array(),
                    sampled=matrix("sampled_mm"), requested=matrix("requested_mm"),
                    achieved=matrix("achieved_mm", measured=True), exports=ExportRecord.from_json(faces),
                    measurement_set_version=doc["measurement_set"].get("version"),
                    ages=np.array([_age_of(member) for member in members]), **bodies)
        return crowd._solved_from_requests() if legacy else crowd

    def _solved_from_requests(self) -> "Crowd":
        """A format-1 or -2 crowd kept numbers only: its faces are solved from its requested
        values (from the base landmarks, as those formats did), under today's definitions. A
        measurement the file lacks takes the base mesh's value as a guess, met softly, and then
        the value the solved face has; achieved values wait for the next export."""
        engine = self.engine
        landmarks = np.zeros(self.landmarks.shape)
        requested, sampled = np.array(self.requested), np.array(self.sampled)
        unknown = ~np.isfinite(requested[0])
        base = np.array([self.base_values.get(mid, np.nan) for mid in self.measurement_ids])
        if not np.isfinite(base[unknown]).all():
            base[unknown] = engine.mset.measure(engine.base_landmarks)[unknown]
        for key, table in self.norms.items():
            rows = np.array([i for i in range(len(self)) if group_key(self.member_populations[i], self.sexes[i]) == key])
            if not len(rows):
                continue
            weights = SolverWeights(table.sd, table.derived | unknown, table.weights.guessed | unknown)
            landmarks[rows] = engine.solve(np.where(unknown, base, requested[rows]), weights, self.faces.solver,
                                           table.mset)
        measured = self.measure(landmarks)
        requested[:, unknown] = measured[:, unknown]
        sampled[:, unknown] = measured[:, unknown]
        return replace(self, landmarks=stored_array(landmarks), requested=stored_array(requested),
                       sampled=stored_array(sampled), achieved=np.full(requested.shape, np.nan), exports=None)


def _age_of(member: dict) -> float:
    age = member.get("age_years")
    if age is None:
        return float("nan")
    if not isinstance(age, (int, float)) or isinstance(age, bool) or not 0 <= age <= 150:
        raise CrowdfaceError(f"member {member.get('id')}: age_years must be a number of years, got {age!r}")
    return float(age)


def _arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """16 hex digits of SHA-256 over the arrays' names, shapes and float64 bytes."""
    digest = hashlib.sha256()
    for key in sorted(arrays):
        array = np.ascontiguousarray(arrays[key], dtype=float)
        digest.update(f"{key}{array.shape}".encode())
        digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()[:16]


def _read_member_arrays(doc: dict, directory: Path, members: list) -> dict[str, np.ndarray]:
    """The members' arrays from the sidecar crowd.json names, checked against the digest in
    its name (a sidecar of another save, or a damaged one, is refused)."""
    name = str(doc.get("file", ""))
    if not re.fullmatch(re.escape(MEMBER_ARRAYS_PREFIX) + r"[0-9a-f]{16}\.npz", name):
        raise CrowdfaceError(f"member_arrays.file must be {MEMBER_ARRAYS_PREFIX}<16 hex digits>.npz, got {name!r}")
    try:
        with np.load(directory / name, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except FileNotFoundError:
        raise CrowdfaceError(f"the members' arrays are missing: {directory / name} (crowd.json names it)") from None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:  # an .npz is a zip archive
        raise CrowdfaceError(f"cannot read the members' arrays {directory / name}: {exc}") from None
    if _arrays_digest(arrays) != name[len(MEMBER_ARRAYS_PREFIX):-len(".npz")]:
        raise CrowdfaceError(f"{directory / name} does not hold what its name says (damaged, or replaced by hand)")
    return arrays


def _sidecar_array(arrays: dict[str, np.ndarray], key: str, shape: tuple) -> np.ndarray:
    if key not in arrays:
        raise CrowdfaceError(f"the members' arrays lack '{key}'")
    values = np.asarray(arrays[key], dtype=float)
    if values.shape != shape:
        raise CrowdfaceError(f"the members' arrays: {key} has shape {values.shape}, expected {shape}")
    return values


def _bodies_from_json(doc: dict | None, members: list, groups, arrays: dict | None = None) -> dict:
    """The Crowd fields of a crowd.json `bodies` block and its members' body rows, from their
    entries or the sidecar's `arrays` (none: {})."""
    if doc is None:
        return {}
    if (list(doc.get("ids", [])) != list(BODY_IDS) or list(doc.get("controls", [])) != list(CONTROLS)
            or list(doc.get("nuance_axes", [])) != list(NUANCE_IDS)):
        raise CrowdfaceError("this crowd's bodies were made with other body measures or MakeHuman targets than this "
                             "crowdface has; regenerate it")
    norms = {key: BodyNorms.from_json(table) for key, table in doc["norms"].items()}
    missing = sorted({group_key(p, s) for p, s in groups} - set(norms))
    if missing:
        raise CrowdfaceError(f"bodies: no body norms recorded for {', '.join(missing)}")
    b, c = len(BODY_IDS), len(CONTROLS)

    def rows(key: str, width: int, optional: bool = False) -> np.ndarray:
        if arrays is not None:
            values = _sidecar_array(arrays, key, (len(members), width))
            good = np.isfinite(values).all(axis=1) | (optional & np.isnan(values).all(axis=1))
            if not good.all():
                raise CrowdfaceError(f"member {members[int(np.argmin(good))].get('id')}: {key} must be {width} "
                                     "finite numbers")
            return values
        out = []
        for member in members:
            row = member.get(key)
            if row is None and optional:
                out.append(np.full(width, np.nan))
                continue
            values = np.asarray(row, dtype=float)
            if values.shape != (width,) or not np.isfinite(values).all():
                raise CrowdfaceError(f"member {member.get('id')}: {key} must be {width} finite numbers")
            out.append(values)
        return np.array(out).reshape(len(members), width)

    requested = rows("body_requested", b)
    if (requested <= 0).any():
        raise CrowdfaceError("bodies: every requested body measure must be positive (mm, weight kg)")
    return {"body_norms": norms, "body_requested": requested, "body_achieved": rows("body_achieved", b, True),
            "body_controls": rows("body_controls", c), "nuance": rows("nuance", len(NUANCE_IDS))}


def _legacy_norms(groups, base: dict[str, float], mset: MeasurementSet) -> dict[str, NormTable]:
    """A legacy crowd's norms, from the installed populations (format 1 never stored them;
    format 2 stored them without definitions, for an older measurement set)."""
    pops = load_populations()
    missing = sorted({p for p, _ in groups if p not in pops})
    if missing:
        raise CrowdfaceError(f"this older crowd file needs population(s) {', '.join(missing)}, not installed here")
    return norm_tables(groups, base, mset, pops)


def norm_tables(groups, base: dict[str, float], mset: MeasurementSet,
                pops: dict[str, Population]) -> dict[str, NormTable]:
    """The norms of each (population, sex) group, derived once for the whole crowd."""
    return {group_key(p, s): NormTable.from_norms(complete_norms(pops[p], s, base, mset, pops), mset)
            for p, s in sorted(set(groups))}


def _base_mesh_json(ref: BaseMeshRef, directory: Path) -> dict:
    """Default: named by the packages that hold it. Custom: the copy beside the crowd
    (`_copy_base_mesh`), named relative to the crowd's folder, with its digests."""
    if ref.default:
        return {"default": True, "name": ref.name,
                "mesh_file": f"anny:data/{DEFAULT_MESH_IN_ANNY}",
                "landmark_file": f"crowdface:data/{DEFAULT_LANDMARK_FILE.name}"}
    out = {"default": False, "name": ref.name}
    for key, path in (("mesh_file", ref.mesh_path), ("landmark_file", ref.landmark_path)):
        out[key] = f"{BASE_MESH_DIR}/{path.name}"
        out[key.replace("_file", "_version")] = file_digest(path, VERSION_DIGITS)
    return out


def _copy_base_mesh(ref: BaseMeshRef, directory: Path) -> None:
    """A custom pair travels with its crowd: copied into BASE_MESH_DIR unless already there."""
    if ref.default:
        return
    for path in (ref.mesh_path, ref.landmark_path):
        target = directory / BASE_MESH_DIR / path.name
        if not (target.exists() and file_digest(target) == file_digest(path)):
            atomic_write_bytes(target, Path(path).read_bytes())


def _base_mesh_from_json(doc: dict, directory: Path) -> BaseMeshRef:
    default = doc.get("default")
    if default is True:
        return BaseMeshRef()
    if default is not False:
        raise CrowdfaceError("base_mesh.default must be true or false")
    paths = []
    for key in ("mesh_file", "landmark_file"):
        path = Path(doc[key])
        path = path if path.is_absolute() else directory / path
        if not path.exists():
            raise CrowdfaceError(f"the crowd's base mesh file {path} is missing ({key} in crowd.json)")
        recorded = doc.get(key.replace("_file", "_version"))
        if recorded and file_digest(path, VERSION_DIGITS) != recorded:
            raise CrowdfaceError(f"the crowd's base mesh file {path} changed since the crowd was made "
                                 f"(digest {recorded}): its members' faces would not be theirs")
        paths.append(path.resolve())
    return BaseMeshRef(*paths)


def migrate_format_1(doc: dict) -> dict:
    """A `crowdface-crowd/1` document as `crowdface-crowd/2` (which `Crowd.from_json` then
    brings to format 3: norms from the installed populations, faces solved).

    Format 1 kept per member a dict of {sampled, requested, achieved, derived} per measurement,
    re-derived the norms from the installed populations on every read, and named a custom
    base mesh by the paths as typed on the command line (absolute, or relative to where the
    command ran): those are used if they exist from here, else looked up beside the crowd.
    """
    mset = load_measurement_set()
    ids = list(doc.get("measurement_set", {}).get("ids") or mset.ids)
    base = dict(doc["base_mesh"])
    base_vals = {k: float(v) for k, v in base["base_values_mm"].items()}
    members = []
    for member in doc["members"]:
        values = member["measurements"]
        row = {key: [values[mid][key] for mid in ids] for key in ("sampled", "requested")}
        achieved = [values[mid].get("achieved") for mid in ids]
        members.append({"id": member["id"], "index": member.get("index", len(members)), "sex": member["sex"],
                        "population": member["population"], "rerolls": member.get("rerolls", 0),
                        "sampled_mm": row["sampled"], "requested_mm": row["requested"],
                        "achieved_mm": achieved if all(a is not None for a in achieved) else None})
    faces = dict(doc.get("faces", {}))
    faces.setdefault("solver", "joint")
    faces["head_only"] = faces.get("region") == "head only"
    if base.get("default", True):
        base_json = {"default": True, "base_values_mm": base_vals}
    else:
        as_typed = {key: Path(base[key]) for key in ("mesh_file", "landmark_file")}
        base_json = {"default": False, "base_values_mm": base_vals,
                     **{key: os.fspath(path.resolve() if path.exists() else path) for key, path in as_typed.items()}}
    return {**doc, "format": LEGACY_FORMAT_2, "measurement_set": {**doc.get("measurement_set", {}), "ids": ids},
            "faces": faces, "base_mesh": base_json, "norms": {}, "members": members}


def check_output_dir(out_dir: Path, force: bool) -> None:
    out_dir = Path(out_dir)
    try:
        exists, is_dir, has_crowd = out_dir.exists(), out_dir.is_dir(), (out_dir / CROWD_FILE).exists()
    except OSError as exc:  # a name too long for the file system, a folder we may not read
        raise CrowdfaceError(f"output {str(out_dir)[:80]}: {exc.strerror or exc}") from None
    if exists and not is_dir:
        raise CrowdfaceError(f"output {out_dir} exists and is not a directory")
    if has_crowd and not force:
        raise CrowdfaceError(f"{out_dir / CROWD_FILE} already exists; use --force to overwrite it")


# ------------------------------------------------------------ the crowd folder

MESH_DIR = "meshes"
GALLERY_FILE = "gallery.glb"
GALLERY_LANDMARK_FILE = "gallery_landmarks.json"
CONTACT_SHEET_FILE = "contact_sheet.png"
LINEUP_FILE = "lineup.png"
REPORT_DIR = "report"
STAGING_PREFIX = ".crowdface-staging-"
# Everything a crowd folder holds that describes one crowd: replaced together by a new one.
CROWD_ENTRIES = (CROWD_FILE, CSV_FILE, MESH_DIR, GALLERY_FILE, GALLERY_LANDMARK_FILE, CONTACT_SHEET_FILE, LINEUP_FILE,
                 BASE_MESH_DIR, REPORT_DIR)


SWAP_MANIFEST = "SWAPPING"  # in a staging folder: its crowd is complete and is being moved in


def swap_in(staging: Path, out_dir: Path) -> None:
    """Move the complete crowd in `staging`/new into `out_dir`, replacing the old crowd.

    Resumable: the manifest written first lists the new crowd's entries, so a run killed
    half-way is finished by `recover_interrupted_runs` (the new crowd.json comes last; until
    then no reader takes old files for new ones or the other way round)."""
    new, trash = staging / "new", staging / "old"
    manifest = staging / SWAP_MANIFEST
    if not manifest.exists():
        names = sorted(p.name for p in new.iterdir())
        atomic_write_text(manifest, json.dumps(names))
    names = json.loads(manifest.read_text())
    trash.mkdir(exist_ok=True)
    old_arrays = sorted(p.name for p in out_dir.glob(f"{MEMBER_ARRAYS_PREFIX}*.npz"))
    for name in (*CROWD_ENTRIES, *old_arrays):  # the old crowd out, except what is already the new one
        here = out_dir / name
        if not (here.exists() or here.is_symlink()) or (name in names and not (new / name).exists()):
            continue
        if (trash / name).exists():
            shutil.rmtree(trash / name, ignore_errors=True) if (trash / name).is_dir() else (trash / name).unlink()
        here.replace(trash / name)
    for name in sorted(names, key=lambda n: n == CROWD_FILE):  # the new crowd in, crowd.json last
        if (new / name).exists():
            (new / name).replace(out_dir / name)


def recover_interrupted_runs(out_dir: Path) -> None:
    """Under the folder lock: a run killed while swapping its crowd in is finished; one killed
    before (its crowd incomplete, the old crowd untouched) is discarded."""
    for staging in Path(out_dir).glob(f"{STAGING_PREFIX}*"):
        recover_interrupted_runs_one(staging, out_dir)


def recover_interrupted_runs_one(staging: Path, out_dir: Path) -> None:
    """recover_interrupted_runs for one staging folder."""
    if (staging / SWAP_MANIFEST).exists():
        swap_in(staging, out_dir)
    shutil.rmtree(staging, ignore_errors=True)
