"""crowd.json, the crowd's source of truth, and measurements.csv beside it.

crowd.json records the request, the seed and sampler, the versions of the population
files and of the measurement set, the base mesh, and per member its sex, population and,
per measurement (mm): the sampled value, the requested value (the sampled one until an
artist edits it), whether its norm was measured or derived, and, once meshes exist, the
value achieved on the mesh. Every write is atomic.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from crowdface import __version__
from crowdface.exchange.atomic import atomic_write_text
from crowdface.errors import CrowdfaceError
from crowdface.anthropometry.measurements import DATA_FILE as MEASUREMENT_FILE
from crowdface.anthropometry.measurements import MeasurementSet, load_measurement_set
from crowdface.anthropometry.populations import Population
from crowdface.anthropometry.sampling import CrowdSampler, MemberDraw

CROWD_FORMAT = "crowdface-crowd/1"
CROWD_FILE = "crowd.json"
CSV_FILE = "measurements.csv"


@dataclass
class CrowdSpec:
    name: str
    size: int
    female_percent: float
    mix: dict[str, float]
    seed: int
    sampler: str = "gaussian"
    truncate_sd: float = 3.0

    def as_json(self) -> dict:
        return asdict(self)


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


def member_id(index: int, size: int) -> str:
    return f"crowd_{index + 1:0{max(4, len(str(size)))}d}"


def file_sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def member_record(draw: MemberDraw, size: int, mset: MeasurementSet) -> dict:
    return {
        "id": member_id(draw.index, size),
        "index": draw.index,
        "sex": draw.sex,
        "population": draw.population,
        "measurements": {
            mid: {"sampled": round(float(v), 4), "requested": round(float(v), 4), "derived": bool(d)}
            for mid, v, d in zip(mset.ids, draw.values, draw.derived)
        },
    }


def build_crowd_document(spec: CrowdSpec, sampler: CrowdSampler, pops: dict[str, Population],
                         base_mesh_info: dict, members: list[dict]) -> dict:
    return {
        "format": CROWD_FORMAT,
        "crowdface_version": __version__,
        "name": spec.name,
        "units": {"measurements": "mm", "mesh_exports": "glTF in metres, OBJ in millimetres; Y up, Z forward"},
        "spec": spec.as_json(),
        "populations": {pid: {"label": pops[pid].label, "version": pops[pid].version, "file": pops[pid].path.name,
                              "age_range": pops[pid].age_range, "citation": pops[pid].citation}
                        for pid in spec.mix},
        "measurement_set": {"file": MEASUREMENT_FILE.name, "version": file_sha(MEASUREMENT_FILE),
                            "ids": sampler.mset.ids},
        "base_mesh": base_mesh_info,
        "members": members,
    }


def measurements_csv(doc: dict, mset: MeasurementSet | None = None) -> str:
    """One row per member, one column per measurement (mm): the requested value, and the
    achieved value on the mesh where meshes exist."""
    mset = mset or load_measurement_set()
    achieved = any("achieved" in m for member in doc["members"] for m in member["measurements"].values())
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    header = ["id", "sex", "population"] + [f"{mid}_mm" for mid in mset.ids]
    if achieved:
        header += [f"{mid}_achieved_mm" for mid in mset.ids]
    writer.writerow(header)
    for member in doc["members"]:
        ms = member["measurements"]
        row = [member["id"], member["sex"], member["population"]] + [f"{ms[mid]['requested']:.3f}" for mid in mset.ids]
        if achieved:
            row += [f"{ms[mid]['achieved']:.3f}" if "achieved" in ms[mid] else "" for mid in mset.ids]
        writer.writerow(row)
    return buffer.getvalue()


def check_output_dir(out_dir: Path, force: bool) -> None:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise CrowdfaceError(f"output {out_dir} exists and is not a directory")
    if (out_dir / CROWD_FILE).exists() and not force:
        raise CrowdfaceError(f"{out_dir / CROWD_FILE} already exists; use --force to overwrite it")


def write_crowd(out_dir: Path, doc: dict) -> None:
    """measurements.csv first, crowd.json last: crowd.json is the source of truth."""
    out_dir = Path(out_dir)
    atomic_write_text(out_dir / CSV_FILE, measurements_csv(doc))
    # Compact JSON: a 10,000-member crowd is tens of MB, and the C encoder writes it in a blink.
    atomic_write_text(out_dir / CROWD_FILE, json.dumps(doc, separators=(",", ":")) + "\n")


def read_crowd(path: Path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / CROWD_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CrowdfaceError(f"no crowd at {path}") from None
    except OSError as exc:
        raise CrowdfaceError(f"cannot read {path}: {exc.strerror}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CrowdfaceError(f"{path} is not a valid crowd file: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != CROWD_FORMAT:
        raise CrowdfaceError(f"{path} is not a crowd file (expected \"format\": \"{CROWD_FORMAT}\")")
    if not isinstance(doc.get("members"), list):
        raise CrowdfaceError(f"{path}: 'members' is missing or not a list")
    return doc


def requested_matrix(doc: dict, mset: MeasurementSet | None = None) -> np.ndarray:
    mset = mset or load_measurement_set()
    try:
        return np.array([[m["measurements"][mid]["requested"] for mid in mset.ids] for m in doc["members"]])
    except KeyError as exc:
        raise CrowdfaceError(f"crowd file lacks measurement {exc} for a member") from None
