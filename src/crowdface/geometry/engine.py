"""Faces: requested measurements -> landmarks (solver) -> meshes (rig) -> files.

Everything that is the same for every member (the rig operator, the solver's factorised
system, the export topology) is built once per base mesh; members are processed in
batches, so the per-member cost is a few small matrix products.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from crowdface.exchange.atomic import atomic_write_bytes, atomic_write_text
from crowdface.geometry.basemesh import LANDMARK_FORMAT, BaseMesh, load_base_mesh
from crowdface.crowd import requested_matrix
from crowdface.errors import CrowdfaceError
from crowdface.exchange.gltf import MTL_NAME, Topology, build_topology, gallery_glb, member_glb, mtl_text, obj_text
from crowdface.anthropometry.measurements import MeasurementSet, load_measurement_set
from crowdface.anthropometry.populations import complete_norms, load_populations
from crowdface.geometry.rig import Rig, load_rig, neck_levels
from crowdface.geometry.solver import SOLVERS, JointSolver, solve_thesis

MESH_DIR = "meshes"
# Contact-sheet framing: the neck 25 mm below gnathion shows the jaw line without the
# shoulders; a half-width of 0.62 x the framed height leaves a 12 % margin around the
# head and room for the widest ears in profile (checked on the demo's contact sheet).
CONTACT_SHEET_BELOW_CHIN_MM = 25.0
CONTACT_SHEET_MARGIN = 0.62
BATCH = 128


@dataclass
class FaceEngine:
    """Solver, rig and export topologies of one base mesh, built once."""

    base: BaseMesh
    mset: MeasurementSet
    rig: Rig
    solver: JointSolver
    base_landmarks: np.ndarray  # (L, 3) mm
    head_vertices: np.ndarray  # vertices of the head-and-neck region (what the rig moves, and a bust)
    skin_tris: np.ndarray  # (T, 3) skin triangles of the head, checked for folds
    skin_normals: np.ndarray  # (T, 3) their base normals

    def solve(self, targets: np.ndarray, sd: np.ndarray, derived: np.ndarray | None = None,
              mode: str = "joint", guessed: np.ndarray | None = None) -> np.ndarray:
        """Landmarks (N, L, 3) mm for requests (N, M) mm; sd and derived weight the joint solver."""
        if mode not in SOLVERS:
            raise CrowdfaceError(f"unknown solver '{mode}' (use {' or '.join(SOLVERS)})")
        if mode == "thesis":
            return np.array([solve_thesis(self.mset, self.base_landmarks, t) for t in np.atleast_2d(targets)])
        return self.solver.solve(targets, sd, derived, guessed)

    def deform(self, landmarks: np.ndarray) -> np.ndarray:
        """Meshes (N, V, 3) mm for landmarks (N, L, 3) mm."""
        return self.rig.deform_batch(landmarks)

    def flipped(self, positions: np.ndarray) -> np.ndarray:
        """Skin triangles (..., T) whose normal turned more than 90 degrees from the base mesh's."""
        t = self.skin_tris
        p0 = positions[..., t[:, 0], :]
        n = np.cross(positions[..., t[:, 1], :] - p0, positions[..., t[:, 2], :] - p0)
        return np.einsum("...tc,tc->...t", n, self.skin_normals) <= 0

    @cached_property
    def full_topology(self) -> Topology:
        """Export topology of the whole kept mesh (body, new head, eyes, teeth, ...)."""
        return build_topology(self.base)

    @cached_property
    def bust_topology(self) -> Topology:
        """Export topology of the head-and-neck region: head-only exports, gallery busts, the studio."""
        return build_topology(self.base, self.head_vertices)

    @cached_property
    def head_frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Triangles of the head above the chin-neck line and one camera frame (mm) for every member,
        so contact sheets compare faces at one scale."""
        positions = self.base.positions
        lm = self.base.landmark_positions()
        floor = lm["gn"][1] - CONTACT_SHEET_BELOW_CHIN_MM
        tris = self.base.triangles
        head_tris = tris[(positions[tris][:, :, 1] > floor).all(axis=1)]
        centre = np.array([0.0, (lm["v"][1] + floor) / 2, lm["t_l"][2]])
        extent = CONTACT_SHEET_MARGIN * (lm["v"][1] - floor)
        return head_tris, centre, extent

    def landmarks_on(self, positions: np.ndarray) -> np.ndarray:
        """Landmark positions (N, L, 3) read off meshes (N, V, 3) through the landmark file."""
        out = np.zeros((len(positions), len(self.mset.landmark_ids), 3))
        for k, lid in enumerate(self.mset.landmark_ids):
            lm = self.base.landmarks[lid]
            out[:, k] = np.einsum("nvc,v->nc", positions[:, lm.vertices], lm.weights)
        return out

    def measure_meshes(self, positions: np.ndarray) -> np.ndarray:
        return self.mset.measure(self.landmarks_on(positions))


@lru_cache(maxsize=4)
def _engine(mesh_key: str, landmark_key: str) -> FaceEngine:
    base = load_base_mesh(Path(mesh_key) if mesh_key else None, Path(landmark_key) if landmark_key else None)
    mset = load_measurement_set()
    missing = [lid for lid in mset.landmark_ids if lid not in base.landmarks]
    if missing:
        raise CrowdfaceError(f"landmark file {base.landmark_file} lacks landmark(s) {', '.join(missing)}")
    rig = load_rig(base, mset.landmark_ids, mset.used_landmarks)
    lm = base.landmark_positions()
    X0 = np.array([lm[lid] for lid in mset.landmark_ids])
    fixed_y, _ = neck_levels(base, lm)
    head = np.where(base.positions[:, 1] > fixed_y)[0]
    tris = base.skin_triangles
    tris = tris[(base.positions[tris][:, :, 1] > fixed_y).all(axis=1)]
    P = base.positions
    normals = np.cross(P[tris[:, 1]] - P[tris[:, 0]], P[tris[:, 2]] - P[tris[:, 0]])
    return FaceEngine(base, mset, rig, JointSolver.build(mset, X0), X0, head, tris, normals)


def face_engine(mesh_path: Path | None = None, landmark_path: Path | None = None) -> FaceEngine:
    return _engine(str(mesh_path or ""), str(landmark_path or ""))


def member_weights(doc: dict, mset: MeasurementSet) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per member, the SD (mm) of each measurement's norm, whether it is derived, and whether
    it is only the base-mesh rule's guess (no population measured it)."""
    pops = load_populations()
    base_values = doc["base_mesh"]["base_values_mm"]
    cache: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    out = []
    for m in doc["members"]:
        key = (m["population"], m["sex"])
        if key not in cache:
            if key[0] not in pops:
                raise CrowdfaceError(f"crowd uses population '{key[0]}', which is not installed here")
            norms = complete_norms(pops[key[0]], key[1], base_values, mset, pops)
            cache[key] = (np.array([norms[mid].sd for mid in mset.ids]),
                          np.array([norms[mid].derived for mid in mset.ids]),
                          np.array([norms[mid].derived and norms[mid].method == "rule" for mid in mset.ids]))
        out.append(cache[key])
    return out


def solve_members(engine: FaceEngine, targets: np.ndarray,
                  weights: list[tuple[np.ndarray, np.ndarray, np.ndarray]], mode: str) -> np.ndarray:
    """Landmarks for every member; members sharing a population and sex share one solve."""
    landmarks = np.zeros((len(targets), len(engine.mset.landmark_ids), 3))
    groups: dict[bytes, list[int]] = {}
    for i, (sd, derived, guessed) in enumerate(weights):
        groups.setdefault(sd.tobytes() + derived.tobytes() + guessed.tobytes(), []).append(i)
    for idx in groups.values():
        sd, derived, guessed = weights[idx[0]]
        for start in range(0, len(idx), BATCH):
            chunk = idx[start:start + BATCH]
            landmarks[chunk] = engine.solve(targets[chunk], sd, derived, mode, guessed)
    return landmarks


def export_landmark_file(engine: FaceEngine, topology: Topology, unit_mm: float, mesh_name: str) -> dict:
    """The landmark file for exported meshes, in the export's own vertex numbering."""
    new_id = np.full(len(engine.base.positions), -1)
    new_id[topology.vertices] = np.arange(len(topology.vertices))
    landmarks = {}
    for lid, lm in engine.base.landmarks.items():
        ids = new_id[lm.vertices]
        if (ids < 0).any():
            continue
        landmarks[lid] = ({"vertex": int(ids[0])} if len(ids) == 1 else
                          {"vertices": [int(i) for i in ids], "weights": [float(w) for w in lm.weights]})
    return {"format": LANDMARK_FORMAT, "name": f"crowdface export of {engine.base.name}", "mesh": mesh_name,
            "mesh_unit_mm": unit_mm, "axes": "Y up, Z forward (out of the face), +X toward the subject's left",
            "vertex_numbering": "0-based indices into the exported mesh's vertex list", "skin_group": None,
            "landmarks": landmarks}


def build_meshes(doc: dict, out_dir: Path, *, formats: list[str], solver: str = "joint", gallery: bool = True,
                 contact_sheet: bool = True, head_only: bool = False, mesh_path: Path | None = None,
                 landmark_path: Path | None = None, progress: Callable[[str], None] | None = None) -> list[Path]:
    """Solve, deform and export every member of `doc`; record achieved values in `doc`."""
    progress = progress or (lambda _msg: None)
    out_dir = Path(out_dir)
    started = time.perf_counter()
    engine = face_engine(mesh_path, landmark_path)
    mset = engine.mset
    progress(f"base mesh and rig ready in {time.perf_counter() - started:.2f} s")
    targets = requested_matrix(doc, mset)
    landmarks = solve_members(engine, targets, member_weights(doc, mset), solver)
    bust = engine.bust_topology
    topology = bust if head_only else engine.full_topology
    mesh_dir = out_dir / MESH_DIR
    ground_mm = float(engine.base.positions[:, 1].min())
    written: list[Path] = []
    gallery_members: list[tuple[str, np.ndarray]] = []
    sheet_members: list[tuple[str, np.ndarray]] = []
    n = len(doc["members"])
    achieved = np.zeros_like(targets)
    t0 = time.perf_counter()
    for start in range(0, n, BATCH):
        positions = engine.deform(landmarks[start:start + BATCH])
        achieved[start:start + BATCH] = engine.measure_meshes(positions)
        for k, pos in enumerate(positions):
            member = doc["members"][start + k]
            name = member["id"]
            if "obj" in formats:
                path = mesh_dir / f"{name}.obj"
                atomic_write_text(path, obj_text(topology, pos, name))
                written.append(path)
            if "glb" in formats:
                path = mesh_dir / f"{name}.glb"
                atomic_write_bytes(path, member_glb(topology, pos, name, ground_mm))
                written.append(path)
            if gallery:  # only the bust, in float32: a 10,000-member gallery stays in memory
                gallery_members.append((name, pos[bust.vertices].astype(np.float32)))
            if contact_sheet and len(sheet_members) < CONTACT_SHEET_MEMBERS:
                sheet_members.append((f"{name}  {member['sex'][0].upper()}  {member['population']}", pos))
        done = min(start + BATCH, n)
        elapsed = time.perf_counter() - t0
        progress(f"faces {done}/{n} ({elapsed / done * 1000:.1f} ms per member, exports included)")
    for member, row in zip(doc["members"], achieved):
        for mid, value in zip(mset.ids, row):
            member["measurements"][mid]["achieved"] = round(float(value), 4)
    if "obj" in formats:
        atomic_write_text(mesh_dir / MTL_NAME, mtl_text())
    unit_files = {}
    for fmt, unit in (("obj", 1.0), ("glb", 1000.0)):
        if fmt in formats:
            path = mesh_dir / f"landmarks_{fmt}.json"
            atomic_write_text(path, json.dumps(export_landmark_file(engine, topology, unit, f"{MESH_DIR}/<member>.{fmt}"),
                                               indent=1) + "\n")
            unit_files[fmt] = {"unit": "millimetres" if fmt == "obj" else "metres", "mesh_unit_mm": unit,
                               "landmark_file": str(path.relative_to(out_dir)),
                               "vertical_offset_mm": 0.0 if fmt == "obj" else -ground_mm}
    if gallery:
        path = out_dir / "gallery.glb"
        atomic_write_bytes(path, gallery_glb(bust, gallery_members, ground_mm))
        written.append(path)
        path = out_dir / "gallery_landmarks.json"
        atomic_write_text(path, json.dumps(export_landmark_file(engine, bust, 1000.0, "gallery.glb (each mesh)"),
                                           indent=1) + "\n")
        unit_files["gallery"] = {"unit": "metres", "mesh_unit_mm": 1000.0,
                                 "landmark_file": "gallery_landmarks.json", "layout": "grid of busts",
                                 "positions": "quantised (KHR_mesh_quantization): apply each node's scale and "
                                              "translation before re-measuring"}
    if contact_sheet and sheet_members:
        from crowdface.exchange.render import render_contact_sheet

        path = out_dir / "contact_sheet.png"
        render_contact_sheet(engine, sheet_members, path)
        written.append(path)
    residual = np.abs(achieved - targets)
    doc["faces"] = {
        "solver": solver, "region": "head only" if head_only else "full body, new head",
        "files": unit_files, "mesh_dir": MESH_DIR, "formats": formats,
        "accuracy_mm": {"mean_abs": round(float(residual.mean()), 4), "max_abs": round(float(residual.max()), 4)},
    }
    progress(f"meshes done in {time.perf_counter() - started:.1f} s; |achieved - requested| mean "
             f"{residual.mean():.3f} mm, max {residual.max():.2f} mm")
    return written


CONTACT_SHEET_MEMBERS = 16
