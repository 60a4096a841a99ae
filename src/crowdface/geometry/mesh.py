"""Mesh operations shared by the rig, the engine, the exports and the renderer.

Positions are (..., V, 3) arrays (any unit; crowdface uses mm), triangles (T, 3) vertex
indices with counter-clockwise winding seen from outside.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

# The intrinsic Delaunay Laplacian's mollification (Sharp & Crane 2020, "A Laplacian for
# Nonmanifold Triangle Meshes", SGP; robust_laplacian's own default): every edge is lengthened
# by this fraction of the mean edge length so that no triangle is degenerate.
LAPLACIAN_MOLLIFY = 1e-5


def fan_triangulate(faces: list[np.ndarray], face_uvs: list[np.ndarray] | None = None):
    """Polygons -> triangles (f0, fj, fj+1), keeping each polygon's winding.

    With `face_uvs`, also the UV index of each triangle corner (-1 where a polygon has no UVs).
    """
    tris, tri_uv = [], []
    for k, f in enumerate(faces):
        t = face_uvs[k] if face_uvs is not None else None
        for j in range(1, len(f) - 1):
            tris.append((f[0], f[j], f[j + 1]))
            if face_uvs is not None:
                tri_uv.append((t[0], t[j], t[j + 1]) if len(t) == len(f) else (-1, -1, -1))
    tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if face_uvs is None:
        return tris
    return tris, np.asarray(tri_uv, dtype=np.int64).reshape(-1, 3)


def triangle_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unnormalised normals (..., T, 3): their length is twice the triangle's area.

    One coordinate at a time, each gathered from its own contiguous copy, the cross product
    written out: half the time of gathering (..., T, 3) corners and np.cross on them (1.0
    against 1.9 ms on a 28,044-triangle body), as every exported member pays it."""
    x, y, z = (np.ascontiguousarray(column) for column in np.moveaxis(np.asarray(positions), -1, 0))
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    xa, ya, za = x[..., a], y[..., a], z[..., a]
    ux, uy, uz = x[..., b] - xa, y[..., b] - ya, z[..., b] - za
    vx, vy, vz = x[..., c] - xa, y[..., c] - ya, z[..., c] - za
    return np.stack([uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx], axis=-1)


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): each column's minimum and maximum of points (N, D), in their dtype. Over a
    contiguous copy of the columns: numpy reduces an (N, 3) array along its first axis about
    forty times slower (0.6 against 0.015 ms on a body's 15,300 glTF vertices), and every
    exported member's accessors need their bounds."""
    columns = np.ascontiguousarray(np.asarray(points).T)
    return columns.min(axis=1), columns.max(axis=1)


def flipped_triangles(positions: np.ndarray, triangles: np.ndarray, reference_normals: np.ndarray) -> np.ndarray:
    """(..., T) True where a triangle's normal turned more than 90 degrees from its reference."""
    return np.einsum("...tc,tc->...t", triangle_normals(positions, triangles), reference_normals) <= 0


def vertex_normal_sum(triangles: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Sparse (V, T) incidence: applied to triangle normals it gives area-weighted vertex normals."""
    return sp.csr_matrix((np.ones(triangles.size), (triangles.ravel(), np.repeat(np.arange(len(triangles)), 3))),
                         shape=(n_vertices, len(triangles)))


def unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


def unique_edges(triangles: np.ndarray) -> np.ndarray:
    """(E, 2) undirected edges, each once, smaller index first."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def intrinsic_laplacian(positions: np.ndarray, triangles: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Laplacian L (n, n; negative semi-definite, rows sum to zero) and lumped mass (n,) of the
    intrinsic Delaunay triangulation of the mesh (robust_laplacian, Sharp & Crane 2020).

    The cotangent Laplacian of the mesh's own triangles has negative weights across obtuse
    angles and huge ones across slivers (a 0.5 degree corner weighs its edge 115 times a
    regular one), so a biharmonic field on a mesh with slivers, as simplified or artists'
    heads have, bends sharply there: a crowd on a half-simplified MakeHuman head folded 3-5
    triangles per member with clipped cotangents, none with this. Where the mesh is already
    Delaunay the two are the same operator."""
    import robust_laplacian  # compiled; only the rig needs it

    lap, mass = robust_laplacian.mesh_laplacian(np.asarray(positions, dtype=float), np.asarray(triangles, dtype=np.int64),
                                                mollify_factor=LAPLACIAN_MOLLIFY)
    return (-lap).tocsr(), np.asarray(mass.diagonal()).ravel()
