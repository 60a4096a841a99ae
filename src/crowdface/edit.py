"""Editing one member of a crowd: the operations the studio (and scripts) perform.

Every operation goes through the same engine as `crowdface generate`: the sampler, the
landmark solver, the rig and the mesh measurement. Values are millimetres.
"""

from __future__ import annotations

import numpy as np

from crowdface.errors import CrowdfaceError
from crowdface.geometry.engine import FaceEngine, face_engine, member_weights, solve_members
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.anthropometry.populations import complete_norms, load_populations
from crowdface.anthropometry.sampling import MEASURE_STREAM, CrowdSampler


def find_member(doc: dict, member_id: str) -> tuple[int, dict]:
    for i, m in enumerate(doc["members"]):
        if m["id"] == member_id:
            return i, m
    raise CrowdfaceError(f"no member '{member_id}' in crowd '{doc.get('name')}'")


def _engine_for(doc: dict) -> FaceEngine:
    base = doc.get("base_mesh", {})
    if base.get("default", True):
        return face_engine()
    return face_engine(base.get("mesh_file") or None, base.get("landmark_file") or None)


def member_landmarks(doc: dict, member: dict) -> np.ndarray:
    """The solved landmarks (L, 3) mm of one member's current request."""
    mset = load_measurement_set()
    engine = _engine_for(doc)
    targets = np.array([[member["measurements"][mid]["requested"] for mid in mset.ids]])
    solver = doc.get("faces", {}).get("solver", "joint")
    one = {"members": [member], "base_mesh": doc["base_mesh"]}
    return solve_members(engine, targets, member_weights(one, mset), solver)[0]


def member_mesh(doc: dict, member: dict, measure: bool = True) -> np.ndarray:
    """The member's mesh (V, 3) in mm; with `measure`, the achieved values are re-measured on it."""
    engine = _engine_for(doc)
    positions = engine.deform(member_landmarks(doc, member)[None])
    if not measure:
        return positions[0]
    achieved = engine.measure_meshes(positions)[0]
    for mid, value in zip(engine.mset.ids, achieved):
        member["measurements"][mid]["achieved"] = round(float(value), 4)
    return positions[0]


def set_requested(doc: dict, member_id: str, values: dict[str, float]) -> dict:
    """Set requested values (mm) of one member; unknown ids and non-positive values are refused."""
    mset = load_measurement_set()
    _i, member = find_member(doc, member_id)
    for mid, value in values.items():
        mset.get(mid)
        value = float(value)
        if not np.isfinite(value) or value <= 0:
            raise CrowdfaceError(f"{mid}: {value} is not a positive length in mm")
        member["measurements"][mid]["requested"] = round(value, 4)
    member_mesh(doc, member)
    return member


def reset_member(doc: dict, member_id: str, ids: list[str] | None = None) -> dict:
    _i, member = find_member(doc, member_id)
    for mid, m in member["measurements"].items():
        if ids is None or mid in ids:
            m["requested"] = m["sampled"]
    member_mesh(doc, member)
    return member


def reroll_member(doc: dict, member_id: str, locked: list[str]) -> dict:
    """Draw the member anew (a fresh, reproducible stream per re-roll), keeping `locked` values."""
    index, member = find_member(doc, member_id)
    spec = doc["spec"]
    pops = load_populations()
    sampler = CrowdSampler(spec["size"], spec["female_percent"], spec["mix"], spec["seed"], spec["sampler"],
                           doc["base_mesh"]["base_values_mm"], pops, spec.get("truncate_sd", 3.0))
    rerolls = int(member.get("rerolls", 0)) + 1
    draw = sampler.member(index, stream=MEASURE_STREAM + rerolls)
    for mid, value in zip(sampler.mset.ids, draw.values):
        if mid in locked:
            continue
        m = member["measurements"][mid]
        m["sampled"] = m["requested"] = round(float(value), 4)
    member["rerolls"] = rerolls
    member_mesh(doc, member)
    return member


def move_landmark(doc: dict, member_id: str, landmark: str, position_mm: list[float]) -> dict:
    """Direct landmark editing (thesis 3.2): the measurements that use the landmark follow it."""
    mset = load_measurement_set()
    if landmark not in mset.landmark_index:
        raise CrowdfaceError(f"unknown landmark '{landmark}'")
    _i, member = find_member(doc, member_id)
    X = member_landmarks(doc, member)
    k = mset.landmark_index[landmark]
    X[k] = np.asarray(position_mm, dtype=float)
    if mset.midline[k]:
        X[k, 0] = 0.0
    values = mset.measure(X)
    for j, m in enumerate(mset.measurements):
        if landmark in (m.a, m.b, m.centre):
            member["measurements"][m.id]["requested"] = round(float(values[j]), 4)
    member_mesh(doc, member)
    return member


def member_view(doc: dict, member_id: str) -> dict:
    """Everything the studio shows for a member: measurements by region with their norms."""
    mset = load_measurement_set()
    _i, member = find_member(doc, member_id)
    pops = load_populations()
    if member["population"] not in pops:
        raise CrowdfaceError(f"population '{member['population']}' is not installed")
    norms = complete_norms(pops[member["population"]], member["sex"], doc["base_mesh"]["base_values_mm"], mset, pops)
    on_mesh = _engine_for(doc).landmarks_on(member_mesh(doc, member)[None])[0]
    rows = []
    for m in mset.measurements:
        values = member["measurements"][m.id]
        n = norms[m.id]
        rows.append({"id": m.id, "name": m.name, "region": m.region, "axis": m.axis, "pair": m.pair,
                     "landmarks": [m.a, m.b], "sampled": values["sampled"], "requested": values["requested"],
                     "achieved": values.get("achieved"), "derived": values["derived"],
                     "norm": {"mean": n.mean, "sd": n.sd, "source": n.source}})
    return {"id": member["id"], "sex": member["sex"], "population": member["population"],
            "rerolls": member.get("rerolls", 0), "measurements": rows,
            "landmarks": {lid: [round(float(v), 3) for v in on_mesh[k]] for k, lid in enumerate(mset.landmark_ids)}}
