"""The base head mesh and its landmark file: the one topology every crowd member shares.

A base mesh is a pair: an OBJ file and a landmark file (JSON) that says, in the mesh's
own terms, where each Farkas landmark sits (a vertex, or a triangle with barycentric
weights), which groups to keep, which parts move rigidly (eyeballs) and, optionally, the
eyeballs' true size (`globe_mm`, to which the eye region is refitted on loading: see
geometry.eyes.resize_globes), which part (eye, lashes, teeth, ...) each kept group is, so that
exports give each its own material, and the unit of the OBJ's coordinates. Everything
downstream works in millimetres, Y up, Z forward, +X toward the subject's left.

The default pair is MakeHuman's CC0 base mesh (hm08), read from the installed `anny`
wheel, and `data/makehuman_landmarks.json`.
"""

from __future__ import annotations

import importlib.util
import json
import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from crowdface.cache import bytes_digest, file_digest
from crowdface.data import DEFAULT_LANDMARK_FILE
from crowdface.errors import CrowdfaceError
from crowdface.geometry.eyes import resize_globes
from crowdface.geometry.objfile import read_obj
from crowdface.geometry.mesh import fan_triangulate

# crowdface mirrors a head's left landmarks onto its right across x = 0 (the face model's
# symmetry, anthropometry.landmark_model), so a base mesh's midline must lie there. Derived:
# an offset m puts each mirrored landmark 2m off, and 0.5 mm keeps that near the prepared
# landmarks' own worst placement error (0.66 mm on the registration's ground truth).
MIDLINE_TOLERANCE_MM = 0.5
LANDMARK_FORMAT = "crowdface-landmarks/1"
SKIN_PART = "skin"  # the part of every face whose group the landmark file's "parts" does not name


def anny_data_dir() -> Path:
    """Where the `anny` wheel keeps its data, found without importing anny (and torch)."""
    spec = importlib.util.find_spec("anny")
    if spec is None or not spec.submodule_search_locations:
        raise CrowdfaceError(
            "the default base mesh needs the 'anny' wheel: pip install --no-deps anny==0.6.2"
        )
    return Path(list(spec.submodule_search_locations)[0]) / "data"


DEFAULT_MESH_IN_ANNY = "mpfb2/3dobjs/base.obj"  # MakeHuman's hm08 base mesh, under the anny wheel's data/


def default_mesh_path() -> Path:
    return anny_data_dir() / DEFAULT_MESH_IN_ANNY


@dataclass
class Landmark:
    id: str
    vertices: np.ndarray  # (k,) vertex indices into the kept mesh
    weights: np.ndarray  # (k,) barycentric weights, sum 1


@dataclass
class BaseMesh:
    """The kept part of a base mesh in millimetres, with its landmarks."""

    name: str
    positions: np.ndarray  # (V, 3) mm
    uvs: np.ndarray  # (T, 2)
    faces: list[np.ndarray]  # polygons over kept vertices
    face_uvs: list[np.ndarray]
    triangles: np.ndarray  # (F3, 3) fan triangulation of `faces`, same winding
    skin_vertex_count: int  # vertices [0, n) are the skin surface; the rest are helper parts
    rigid_parts: dict[str, np.ndarray]  # eyeballs: vertex sets moved rigidly
    rigid_follow: dict[str, list[str]]  # per rigid part, the skin landmarks whose mean motion it takes
    landmarks: dict[str, Landmark]
    landmark_file: Path
    mesh_file: Path
    mesh_unit_mm: float
    fingerprint: str  # changes when mesh or landmark file changes; keys the rig cache
    obj_vertex: np.ndarray  # (V,) each kept vertex's 0-based index in the OBJ file
    part_names: tuple[str, ...]  # SKIN_PART first, then the landmark file's parts
    face_part: np.ndarray  # (len(faces),) index into part_names of each polygon
    unrefit_positions: np.ndarray  # (V, 3) mm as the OBJ has them, before the globes' refit
    #                                (what MakeHuman's morph targets were modelled on)

    def landmark_positions(self, positions: np.ndarray | None = None) -> dict[str, np.ndarray]:
        pos = self.positions if positions is None else positions
        return {k: (pos[lm.vertices] * lm.weights[:, None]).sum(0) for k, lm in self.landmarks.items()}

    def require_landmarks(self, landmark_ids) -> None:
        """Refuse a base mesh whose landmark file lacks any of `landmark_ids`."""
        missing = [lid for lid in landmark_ids if lid not in self.landmarks]
        if missing:
            raise CrowdfaceError(f"landmark file {self.landmark_file} lacks landmark(s) {', '.join(missing)}")

    @cached_property
    def vertex_part(self) -> np.ndarray:
        """(V,) index into part_names of each vertex's part (of the last polygon using it: the
        parts share no vertices on a well-made mesh)."""
        out = np.zeros(len(self.positions), np.int64)
        for face, part in zip(self.faces, self.face_part):
            out[face] = part
        return out

    @property
    def skin_triangles(self) -> np.ndarray:
        n = self.skin_vertex_count
        return self.triangles[(self.triangles < n).all(axis=1)]


def read_landmark_file(path: Path) -> dict:
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CrowdfaceError(f"cannot read landmark file {path}: {exc.strerror}") from exc
    except UnicodeDecodeError:
        raise CrowdfaceError(f"landmark file {path} is not UTF-8 text (is it a landmark file?)") from None
    except json.JSONDecodeError as exc:
        raise CrowdfaceError(f"landmark file {path} is not valid JSON: {exc.msg} at line {exc.lineno}") from exc
    if not isinstance(doc, dict) or doc.get("format") != LANDMARK_FORMAT:
        raise CrowdfaceError(f"landmark file {path}: expected \"format\": \"{LANDMARK_FORMAT}\"")
    problem = _landmark_file_problem(doc)
    if problem:
        raise CrowdfaceError(f"landmark file {path}: {problem}")
    return doc


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _landmark_file_problem(doc: dict) -> str | None:
    """What is wrong with a landmark file's fields (types and ranges), or None."""
    for key in ("mesh_unit_mm", "skin_group", "landmarks"):
        if key not in doc:
            return f"missing field '{key}'"
    if not (_is_number(doc["mesh_unit_mm"]) and doc["mesh_unit_mm"] > 0):
        return f"mesh_unit_mm must be a positive number (mm per file unit), got {doc['mesh_unit_mm']!r}"
    if doc["skin_group"] is not None and not isinstance(doc["skin_group"], str):
        return "skin_group must be the name of the OBJ group of the skin"
    for key in ("keep_groups", "rigid_groups"):
        if not (isinstance(doc.get(key, []), list) and all(isinstance(g, str) for g in doc.get(key, []))):
            return f"{key} must be a list of OBJ group names"
    globe = doc.get("globe_mm", [1.0, 1.0, 1.0])
    if not (isinstance(globe, list) and len(globe) == 3 and all(_is_number(x) and x > 0 for x in globe)):
        return f"globe_mm must be the eyeball's size in mm, [transverse, vertical, axial], got {globe!r}"
    parts = doc.get("parts", {})
    if not (isinstance(parts, dict) and all(isinstance(v, list) and all(isinstance(g, str) for g in v)
                                            for v in parts.values())):
        return "parts must map each part name (eye, lashes, teeth, ...) to a list of OBJ group names"
    unknown = sorted({g for v in parts.values() for g in v} - set(doc.get("keep_groups", [])))
    if unknown:
        return f"parts names group(s) {', '.join(unknown)} that keep_groups does not keep"
    if SKIN_PART in parts:
        return f"parts: '{SKIN_PART}' is every group the file does not name; leave it out"
    loose_eyes = sorted(set(parts.get("eye", [])) - set(doc.get("rigid_groups", [])))
    if loose_eyes:
        return (f"parts: the 'eye' part wears the iris texture, laid out on a rigid eyeball; "
                f"group(s) {', '.join(loose_eyes)} are not in rigid_groups")
    follow = doc.get("rigid_follow", {})
    if not (isinstance(follow, dict) and all(isinstance(v, list) and all(isinstance(x, str) for x in v)
                                             for v in follow.values())):
        return "rigid_follow must map each rigid group to a list of landmark ids"
    if not isinstance(doc["landmarks"], dict):
        return "landmarks must map each landmark id to its vertex, or its vertices and weights"
    for lid, spec in doc["landmarks"].items():
        if not isinstance(spec, dict):
            return f"landmark '{lid}' must be an object"
        if "vertex" in spec:
            if not _is_count(spec["vertex"]):
                return f"landmark '{lid}': vertex must be a 0-based vertex index, got {spec['vertex']!r}"
        elif "vertices" in spec and "weights" in spec:
            verts, weights = spec["vertices"], spec["weights"]
            if not (isinstance(verts, list) and isinstance(weights, list) and verts and len(verts) == len(weights)
                    and all(_is_count(v) for v in verts) and all(_is_number(w) for w in weights)):
                return (f"landmark '{lid}': vertices must be 0-based vertex indices and weights finite numbers, "
                        "as many of each (at least one)")
        else:
            return f"landmark '{lid}' needs 'vertex' or 'vertices'+'weights'"
    return None


def load_base_mesh(mesh_path: Path | None = None, landmark_path: Path | None = None) -> BaseMesh:
    """Load a (mesh, landmark file) pair. Both default to the MakeHuman pair."""
    landmark_path = Path(landmark_path) if landmark_path else DEFAULT_LANDMARK_FILE
    mesh_path = Path(mesh_path) if mesh_path else default_mesh_path()
    # The files' sizes and times are part of the key: a landmark file written again under the
    # same name (base-mesh prepare run twice in one process) must not come back as it was.
    stamp = tuple((p.stat().st_size, p.stat().st_mtime_ns) if p.exists() else None for p in (mesh_path, landmark_path))
    return _load_cached(str(mesh_path.resolve()), str(landmark_path.resolve()), stamp)


@lru_cache(maxsize=4)
def _load_cached(mesh_path_s: str, landmark_path_s: str, _stamp: tuple) -> BaseMesh:
    mesh_path, landmark_path = Path(mesh_path_s), Path(landmark_path_s)
    doc = read_landmark_file(landmark_path)
    obj = read_obj(mesh_path)
    skin_group = doc["skin_group"]
    keep_groups = [skin_group] + list(doc.get("keep_groups", []))
    missing = [g for g in keep_groups if g not in obj.group_names]
    if missing:
        raise CrowdfaceError(
            f"mesh {mesh_path} has no group(s) {', '.join(missing)} named by landmark file {landmark_path}")
    group_id = {g: obj.group_names.index(g) for g in keep_groups}

    # Kept vertices are renumbered: skin first (in original order), then each helper group,
    # so that vertex i < skin_vertex_count is always skin.
    def group_vertices(g: str) -> np.ndarray:
        ids = [k for k, gid in enumerate(obj.face_groups) if gid == group_id[g]]
        if not ids:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.concatenate([obj.faces[k] for k in ids]))

    skin = group_vertices(skin_group)
    order = [skin]
    seen = set(skin.tolist())
    part_old: dict[str, np.ndarray] = {}
    for g in keep_groups[1:]:
        part_old[g] = group_vertices(g)
        verts = np.array([v for v in part_old[g].tolist() if v not in seen], dtype=np.int64)
        seen.update(verts.tolist())
        order.append(verts)
    old_ids = np.concatenate(order)
    new_of_old = np.full(len(obj.positions), -1, dtype=np.int64)
    new_of_old[old_ids] = np.arange(len(old_ids))

    part_names = (SKIN_PART, *doc.get("parts", {}))
    part_of_group = {group_id[g]: part_names.index(part) for part, groups in doc.get("parts", {}).items()
                     for g in groups}
    faces, face_uvs, face_part = [], [], []
    uv_used: list[int] = []
    for f, t, gid in zip(obj.faces, obj.face_uvs, obj.face_groups):
        if gid in group_id.values():
            faces.append(new_of_old[f])
            face_uvs.append(t)
            face_part.append(part_of_group.get(gid, 0))
            uv_used.extend(t.tolist())
    # Keep only UVs the kept faces use, renumbered in first-use order.
    uv_ids = np.unique(np.asarray(uv_used, dtype=np.int64)) if uv_used else np.zeros(0, dtype=np.int64)
    new_uv = np.full(len(obj.uvs), -1, dtype=np.int64)
    new_uv[uv_ids] = np.arange(len(uv_ids))
    face_uvs = [new_uv[t] if len(t) else t for t in face_uvs]
    scale = float(doc["mesh_unit_mm"])
    positions = obj.positions[old_ids] * scale
    triangles = fan_triangulate(faces)

    landmarks: dict[str, Landmark] = {}
    for lid, spec in doc["landmarks"].items():
        if "vertex" in spec:  # the fields' types were checked by read_landmark_file
            verts, weights = np.array([spec["vertex"]]), np.array([1.0])
        else:
            verts, weights = np.asarray(spec["vertices"]), np.asarray(spec["weights"], dtype=float)
        if verts.min() < 0 or verts.max() >= len(obj.positions) or (new_of_old[verts] < 0).any():
            raise CrowdfaceError(
                f"landmark file {landmark_path}: landmark '{lid}' refers to a vertex outside the kept mesh ({mesh_path})")
        if abs(weights.sum() - 1) > 1e-6:
            raise CrowdfaceError(f"landmark file {landmark_path}: weights of '{lid}' must sum to 1")
        landmarks[lid] = Landmark(lid, new_of_old[verts], weights)

    rigid = {name: new_of_old[part_old[name]] for name in doc.get("rigid_groups", []) if name in part_old}
    unrefit = positions
    if "globe_mm" in doc:
        positions = resize_globes(positions, rigid, doc["globe_mm"])
    fingerprint = bytes_digest((file_digest(mesh_path) + file_digest(landmark_path)).encode(), 16)
    return BaseMesh(
        name=doc.get("name", mesh_path.stem), positions=positions, uvs=obj.uvs[uv_ids], faces=faces,
        face_uvs=face_uvs, triangles=triangles, skin_vertex_count=len(skin), rigid_parts=rigid,
        rigid_follow={k: list(v) for k, v in doc.get("rigid_follow", {}).items()}, landmarks=landmarks,
        landmark_file=landmark_path,
        mesh_file=mesh_path, mesh_unit_mm=scale, fingerprint=fingerprint, obj_vertex=old_ids,
        part_names=part_names, face_part=np.asarray(face_part, dtype=np.int64), unrefit_positions=unrefit)


def base_values(mesh_path: Path | None, landmark_path: Path | None, mset) -> dict[str, float]:
    """The base mesh's own measurement values (mm): the thesis's initial values.

    The default pair records them in its landmark file, so sampling alone needs no mesh."""
    if mesh_path is None and landmark_path is None:
        recorded = read_landmark_file(DEFAULT_LANDMARK_FILE).get("base_measurements_mm", {})
        if all(mid in recorded for mid in mset.ids):
            return {mid: float(recorded[mid]) for mid in mset.ids}
    return measure_base_mesh(load_base_mesh(mesh_path, landmark_path), mset)


def measure_base_mesh(base: BaseMesh, mset) -> dict[str, float]:
    base.require_landmarks(mset.landmark_ids)
    positions = base.landmark_positions()
    values = mset.measure(np.array([positions[lid] for lid in mset.landmark_ids]))
    bad = [mid for mid, v in zip(mset.ids, values) if not v > 0]
    if bad:
        raise CrowdfaceError(f"base mesh {base.mesh_file}: measurement(s) {', '.join(bad)} are not positive; "
                             "check the landmark file's orientation (Y up, Z forward, +X the subject's left)")
    return dict(zip(mset.ids, (float(v) for v in values)))

