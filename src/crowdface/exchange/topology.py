"""Export topology: the part of a base mesh an export keeps, with what every member shares.

Built once per base mesh and region (full body, bust): the kept vertices and polygons, the
OBJ's static `vt`/`f` lines, and glTF's one-UV-per-vertex layout, where a vertex on a UV
seam is split into one glTF vertex per distinct UV (each copy keeps the vertex's position),
with each part's triangles (skin, eye, lashes, ...) apart, for a primitive and material each.
The eyeballs' glTF UVs are their own layout for the generated iris (exchange.materials);
everything else keeps the base mesh's UVs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from crowdface.geometry.basemesh import LANDMARK_FORMAT, BaseMesh
from crowdface.exchange.materials import eye_uvs
from crowdface.geometry.engine import FaceEngine
from crowdface.geometry.mesh import fan_triangulate, triangle_normals, vertex_normal_sum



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
    gl_parts: tuple[tuple[str, np.ndarray], ...]  # (part, its triangles' glTF indices) per part present
    obj_vt: str  # the OBJ's vt lines, identical for every member
    obj_faces: tuple[tuple[str, str], ...]  # (part, its f lines) per part, identical for every member
    part_faces: tuple[tuple[str, int, int], ...]  # (part, first, end) ranges of `faces`, in part order
    corner_sum: object  # sparse (V_kept, T): sums triangle normals into vertex normals

    def vertex_normals(self, positions: np.ndarray) -> np.ndarray:
        """Area-weighted unit vertex normals (V_kept, 3) of positions over the kept vertices."""
        summed = self.corner_sum @ triangle_normals(positions, self.triangles)
        # Lengths by einsum, not np.linalg.norm (a third of this function's time on a body):
        # these normals are written in float32 or fewer bits, where the two agree.
        return summed / np.maximum(np.sqrt(np.einsum("vc,vc->v", summed, summed))[:, None], 1e-12)


def eye_globes(base: BaseMesh) -> list[np.ndarray]:
    """The eyeballs that wear the iris texture: the rigid parts in the landmark file's 'eye'
    part (read_landmark_file refuses an 'eye' part that is not rigid)."""
    if "eye" not in base.part_names:
        return []
    eye = base.part_names.index("eye")
    return [globe for globe in base.rigid_parts.values() if (base.vertex_part[globe] == eye).all()]


def _face_uv(eye_uv: np.ndarray, own: np.ndarray) -> np.ndarray:
    """A kept polygon's UV indices: the eyeball's generated UVs at its eyeball corners, else the
    base mesh's own. A mesh without UVs (a prepared user head, say) has polygons with none
    (`own` empty): an eyeball polygon still gets the generated iris layout, so the eyes are
    textured, and any other polygon stays without UVs (empty)."""
    on_eye = eye_uv >= 0
    if len(own) == len(eye_uv):
        return np.where(on_eye, eye_uv, own)
    return eye_uv if on_eye.all() else own


def build_topology(base: BaseMesh, keep: np.ndarray | None = None) -> Topology:
    n_all = len(base.positions)
    keep_mask = np.ones(n_all, bool) if keep is None else np.isin(np.arange(n_all), keep)
    faces, face_uvs, parts = [], [], []
    for f, t, part in zip(base.faces, base.face_uvs, base.face_part):
        if keep_mask[f].all():
            faces.append(f)
            face_uvs.append(t)
            parts.append(part)
    # Faces grouped by part (stable), so each part is one run of triangles and of OBJ faces.
    order = np.argsort(parts, kind="stable")
    faces, face_uvs, parts = [faces[k] for k in order], [face_uvs[k] for k in order], [parts[k] for k in order]
    used = np.unique(np.concatenate(faces))
    new_id = np.full(n_all, -1)
    new_id[used] = np.arange(len(used))
    # The eyeballs' own UVs (one per eyeball vertex, OBJ's convention: v up) follow the base's.
    uvs = [base.uvs]
    uv_of_vertex = np.full(n_all, -1)
    for globe in eye_globes(base):
        kept_globe = np.sort(globe[keep_mask[globe]])
        if len(kept_globe):
            uv_of_vertex[kept_globe] = sum(len(u) for u in uvs) + np.arange(len(kept_globe))
            eye = eye_uvs(base.positions, kept_globe)
            uvs.append(np.c_[eye[:, 0], 1.0 - eye[:, 1]])
    uvs = np.concatenate(uvs)
    face_uvs = [_face_uv(uv_of_vertex[f], t) for f, t in zip(faces, face_uvs)]
    faces = [new_id[f] for f in faces]
    tris, tri_uv = fan_triangulate(faces, face_uvs)
    pairs = np.stack([tris.ravel(), tri_uv.ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    gl_uv = np.where(unique[:, 1:2] >= 0, uvs[np.maximum(unique[:, 1], 0)], 0.0)
    gl_uv = np.c_[gl_uv[:, 0], 1.0 - gl_uv[:, 1]]
    tri_part = np.repeat(np.asarray(parts), [len(f) - 2 for f in faces])
    gl_tris = inverse.reshape(-1, 3).astype(np.uint32)
    present = np.unique(tri_part)
    gl_parts = tuple((base.part_names[p], gl_tris[tri_part == p].ravel()) for p in present)
    # The OBJ's faces per part, in the glTF primitives' (and `faces`') order; vn k is vertex k's normal.
    obj_faces = tuple((base.part_names[p], "".join(
        "f " + " ".join(f"{a + 1}/{b + 1}/{a + 1}" if len(t) else f"{a + 1}//{a + 1}"
                        for a, b in zip(f, t if len(t) else f)) + "\n"
        for f, t, q in zip(faces, face_uvs, parts) if q == p)) for p in present)
    obj_vt = "\n".join(f"vt {u:.6f} {v:.6f}" for u, v in uvs) + "\n"
    part_of_face = np.asarray(parts)
    part_faces = tuple((base.part_names[p], int(np.searchsorted(part_of_face, p)),
                        int(np.searchsorted(part_of_face, p, side="right"))) for p in present)
    corner_sum = vertex_normal_sum(tris, len(used))
    return Topology(used, faces, face_uvs, uvs, tris, unique[:, 0], gl_uv.astype(np.float32),
                    inverse.ravel().astype(np.uint32), gl_parts, obj_vt, obj_faces, part_faces, corner_sum)


@lru_cache(maxsize=8)
def full_topology(engine: FaceEngine) -> Topology:
    """Export topology of the whole kept mesh (body, new head, eyes, teeth, ...), once per base mesh."""
    return build_topology(engine.base)


@lru_cache(maxsize=8)
def bust_topology(engine: FaceEngine) -> Topology:
    """Export topology of the head-and-neck region (head-only exports, gallery busts, the studio)."""
    return build_topology(engine.base, engine.head_vertices)


def landmark_file_for(base: BaseMesh, topology: Topology, unit_mm: float, mesh_name: str,
                      gltf: bool = False) -> dict:
    """The landmark file (crowdface-landmarks/1) of exported meshes, in the export's own vertex
    numbering and unit, so anyone can re-measure an exported member: the kept vertices' order
    (OBJ, USD), or with `gltf` the glTF vertices' (a vertex split at a UV seam is named by its
    first copy; every copy has its position)."""
    new_id = np.full(len(base.positions), -1)
    if gltf:
        gl_base = topology.vertices[topology.gl_source]
        order = np.argsort(gl_base, kind="stable")
        first = np.unique(gl_base[order], return_index=True)[1]
        new_id[gl_base[order][first]] = order[first]
    else:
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
            "vertex_numbering": ("0-based indices into the glTF mesh's vertices (its POSITION accessor)" if gltf else
                                 "0-based indices into the exported mesh's vertex list"), "skin_group": None,
            "landmarks": landmarks}


# Levels of detail, as shares of the full mesh's triangles: the 100 / 30 / 10 %, about
# a close-up, a mid-shot and a crowd in the distance.
LOD_RATIOS = (1.0, 0.3, 0.1)
# meshoptimizer stops collapsing edges past this error (a share of the mesh's extent); set
# high enough that every level reaches its triangle count (the 10 % body errs by 0.2 %).
LOD_MAX_ERROR = 0.05


@lru_cache(maxsize=16)
def lod_topology(engine: FaceEngine, head_only: bool, level: int) -> Topology:
    """The export topology at LOD `level` (0: the full mesh): every part simplified on the base
    mesh to LOD_RATIOS[level] of its triangles by meshoptimizer, which keeps UV seams closed,
    and its glTF vertices compacted. Every member shares it, as it shares the full topology:
    vertex attributes, skin weights and morph targets are the full level's, read through
    `gl_source`, and normals stay the full mesh's, so a lower level shades like the full one."""
    import meshoptimizer  # only exports with levels of detail need it

    full = bust_topology(engine) if head_only else full_topology(engine)
    if level == 0:
        return full
    ratio = LOD_RATIOS[level]
    positions = engine.base.positions[full.vertices][full.gl_source].astype(np.float32)
    parts = []
    for part, indices in full.gl_parts:
        target = max(3, int(len(indices) * ratio) // 3 * 3)
        out = np.zeros(len(indices), np.uint32)
        count = meshoptimizer.simplify(out, indices.astype(np.uint32), positions, target_index_count=target,
                                       target_error=LOD_MAX_ERROR)
        parts.append((part, out[:count]))
    kept = np.unique(np.concatenate([indices for _part, indices in parts]))
    renumber = np.full(len(full.gl_source), -1, np.int64)
    renumber[kept] = np.arange(len(kept))
    gl_parts = tuple((part, renumber[indices].astype(np.uint32)) for part, indices in parts)
    return replace(full, gl_source=full.gl_source[kept], gl_uv=full.gl_uv[kept],
                   gl_indices=np.concatenate([indices for _part, indices in gl_parts]), gl_parts=gl_parts)
