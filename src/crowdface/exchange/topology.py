"""Export topology: the part of a base mesh an export keeps, with what every member shares.

Built once per base mesh and region (full body, bust): the kept vertices and polygons, the
OBJ's static `vt`/`f` lines, and glTF's one-UV-per-vertex layout, where a vertex on a UV
seam is split into one glTF vertex per distinct UV (each copy keeps the vertex's position).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from crowdface.geometry.basemesh import LANDMARK_FORMAT, BaseMesh
from crowdface.geometry.engine import FaceEngine
from crowdface.geometry.mesh import fan_triangulate, triangle_normals, unit, vertex_normal_sum

SKIN_MATERIAL = "crowdface_skin"
SKIN_RGBA = [0.80, 0.64, 0.55, 1.0]  # a mid skin tone for untextured previews (linear RGBA)


@dataclass
class Topology:
    """The static part of an export: which vertices, polygons and UVs it keeps."""

    vertices: np.ndarray  # kept vertex ids (into the base mesh)
    faces: list[np.ndarray]  # polygons over kept vertices (renumbered)
    face_uvs: list[np.ndarray]
    uvs: np.ndarray
    triangles: np.ndarray  # (T, 3) over kept vertices
    # glTF wants one UV per vertex: corners are split where a vertex has several UVs.
    gl_source: np.ndarray  # (G,) kept-vertex index of each glTF vertex
    gl_uv: np.ndarray  # (G, 2) glTF UVs (V flipped: glTF's origin is top-left)
    gl_indices: np.ndarray  # (T*3,) uint32
    obj_static: str  # the vt and f lines, identical for every member
    corner_sum: object  # sparse (V_kept, T): sums triangle normals into vertex normals

    def vertex_normals(self, positions: np.ndarray) -> np.ndarray:
        """Area-weighted unit vertex normals (V_kept, 3) of positions over the kept vertices."""
        return unit(self.corner_sum @ triangle_normals(positions, self.triangles))


def build_topology(base: BaseMesh, keep: np.ndarray | None = None) -> Topology:
    n_all = len(base.positions)
    keep_mask = np.ones(n_all, bool) if keep is None else np.isin(np.arange(n_all), keep)
    faces, face_uvs = [], []
    for f, t in zip(base.faces, base.face_uvs):
        if keep_mask[f].all():
            faces.append(f)
            face_uvs.append(t)
    used = np.unique(np.concatenate(faces))
    new_id = np.full(n_all, -1)
    new_id[used] = np.arange(len(used))
    faces = [new_id[f] for f in faces]
    tris, tri_uv = fan_triangulate(faces, face_uvs)
    pairs = np.stack([tris.ravel(), tri_uv.ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    uvs = base.uvs
    gl_uv = np.where(unique[:, 1:2] >= 0, uvs[np.maximum(unique[:, 1], 0)], 0.0)
    gl_uv = np.c_[gl_uv[:, 0], 1.0 - gl_uv[:, 1]]
    lines = ["\n".join(f"vt {u:.6f} {v:.6f}" for u, v in uvs), f"usemtl {SKIN_MATERIAL}", "s 1"]
    lines.append("\n".join("f " + " ".join(f"{a + 1}/{b + 1}" for a, b in zip(f, t)) for f, t in zip(faces, face_uvs)))
    corner_sum = vertex_normal_sum(tris, len(used))
    return Topology(used, faces, face_uvs, uvs, tris, unique[:, 0], gl_uv.astype(np.float32),
                    inverse.ravel().astype(np.uint32), "\n".join(lines) + "\n", corner_sum)



@lru_cache(maxsize=8)
def full_topology(engine: FaceEngine) -> Topology:
    """Export topology of the whole kept mesh (body, new head, eyes, teeth, ...), once per base mesh."""
    return build_topology(engine.base)


@lru_cache(maxsize=8)
def bust_topology(engine: FaceEngine) -> Topology:
    """Export topology of the head-and-neck region (head-only exports, gallery busts, the studio)."""
    return build_topology(engine.base, engine.head_vertices)


def landmark_file_for(base: BaseMesh, topology: Topology, unit_mm: float, mesh_name: str) -> dict:
    """The landmark file (crowdface-landmarks/1) of exported meshes, in the export's own vertex
    numbering and unit, so anyone can re-measure an exported member."""
    new_id = np.full(len(base.positions), -1)
    new_id[topology.vertices] = np.arange(len(topology.vertices))
    landmarks = {}
    for lid, lm in base.landmarks.items():
        ids = new_id[lm.vertices]
        if (ids < 0).any():
            continue
        landmarks[lid] = ({"vertex": int(ids[0])} if len(ids) == 1 else
                          {"vertices": [int(i) for i in ids], "weights": [float(w) for w in lm.weights]})
    return {"format": LANDMARK_FORMAT, "name": f"crowdface export of {base.name}", "mesh": mesh_name,
            "mesh_unit_mm": unit_mm, "axes": "Y up, Z forward (out of the face), +X toward the subject's left",
            "vertex_numbering": "0-based indices into the exported mesh's vertex list", "skin_group": None,
            "landmarks": landmarks}
