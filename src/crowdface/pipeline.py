"""The whole job: request -> demographics -> measurements -> landmarks -> meshes -> exports."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from crowdface.geometry.basemesh import DEFAULT_LANDMARK_FILE, load_base_mesh, read_landmark_file
from crowdface.crowd import (CrowdSpec, build_crowd_document, check_output_dir, member_record, write_crowd)
from crowdface.errors import CrowdfaceError
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.sampling import CrowdSampler

FORMATS = ("obj", "glb")


def base_values_for(mesh_path: Path | None, landmark_path: Path | None) -> dict[str, float]:
    """The base mesh's own measurement values (mm): the thesis's initial values.

    The default pair records them in its landmark file, so sampling alone needs no mesh.
    """
    mset = load_measurement_set()
    if mesh_path is None and landmark_path is None:
        recorded = read_landmark_file(DEFAULT_LANDMARK_FILE).get("base_measurements_mm", {})
        if all(mid in recorded for mid in mset.ids):
            return {mid: float(recorded[mid]) for mid in mset.ids}
    base = load_base_mesh(mesh_path, landmark_path)
    return base_values_of_mesh(base)


def base_values_of_mesh(base) -> dict[str, float]:
    import numpy as np

    mset = load_measurement_set()
    positions = base.landmark_positions()
    missing = [lid for lid in mset.landmark_ids if lid not in positions]
    if missing:
        raise CrowdfaceError(f"landmark file {base.landmark_file} lacks landmark(s) {', '.join(missing)}")
    values = mset.measure(np.array([positions[lid] for lid in mset.landmark_ids]))
    bad = [mid for mid, v in zip(mset.ids, values) if not v > 0]
    if bad:
        raise CrowdfaceError(f"base mesh {base.mesh_file}: measurement(s) {', '.join(bad)} are not positive; "
                             "check the landmark file's orientation (Y up, Z forward, +X the subject's left)")
    return dict(zip(mset.ids, (float(v) for v in values)))


def base_mesh_info(mesh_path: Path | None, landmark_path: Path | None) -> dict:
    landmark_path = Path(landmark_path) if landmark_path else DEFAULT_LANDMARK_FILE
    doc = read_landmark_file(landmark_path)
    return {"name": doc.get("name", ""), "mesh_file": str(mesh_path) if mesh_path else doc.get("mesh", ""),
            "landmark_file": str(landmark_path), "default": mesh_path is None}


def generate_crowd(spec: CrowdSpec, out_dir: Path, *, force: bool = False, meshes: bool = True,
                   formats: list[str] | None = None, solver: str = "joint", gallery: bool = True,
                   contact_sheet: bool = True, head_only: bool = False, mesh_path: Path | None = None,
                   landmark_path: Path | None = None,
                   progress: Callable[[str], None] | None = None) -> str:
    progress = progress or (lambda _msg: None)
    formats = list(FORMATS) if formats is None else formats
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise CrowdfaceError(f"unknown format(s) {', '.join(unknown)} (use {', '.join(FORMATS)})")
    out_dir = Path(out_dir)
    check_output_dir(out_dir, force)
    started = time.perf_counter()
    pops = load_populations()
    base_values = base_values_for(mesh_path, landmark_path)
    sampler = CrowdSampler(spec.size, spec.female_percent, spec.mix, spec.seed, spec.sampler, base_values, pops,
                           spec.truncate_sd)
    mset = sampler.mset
    draws = sampler.members()
    members = [member_record(d, spec.size, mset) for d in draws]
    doc = build_crowd_document(spec, sampler, pops, base_mesh_info(mesh_path, landmark_path), members)
    doc["base_mesh"]["base_values_mm"] = {k: round(v, 4) for k, v in base_values.items()}
    progress(f"sampled {len(members)} members in {time.perf_counter() - started:.2f} s")
    written = []
    if meshes:
        from crowdface.geometry.engine import build_meshes

        written = build_meshes(doc, out_dir, formats=formats, solver=solver, gallery=gallery,
                               contact_sheet=contact_sheet, head_only=head_only, mesh_path=mesh_path,
                               landmark_path=landmark_path, progress=progress)
    write_crowd(out_dir, doc)
    elapsed = time.perf_counter() - started
    extra = f", {len(written)} mesh files" if written else ""
    return f"wrote {out_dir / 'crowd.json'} and measurements.csv ({len(members)} members{extra}) in {elapsed:.1f} s"

