"""Mesh operations shared by the rig, the engine, the exports and the renderer.

Positions are (..., V, 3) arrays (any unit; crowdface uses mm), triangles (T, 3) vertex
indices with counter-clockwise winding seen from outside.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

# Cotangent weights are clipped to +/- COT_CLIP (x 1/2 per angle): an angle under ~5.7 degrees
# (cot > 10) on MakeHuman's sliver triangles at the lid and lip corners would otherwise give
# one edge a weight hundreds of times its neighbours' and make the biharmonic system
# ill-conditioned; clipping only changes those slivers (the usual remedy, e.g. libigl's
# cotmatrix users, short of an intrinsic Delaunay remesh).
COT_CLIP = 10.0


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
    """Unnormalised normals (..., T, 3): their length is twice the triangle's area."""
    p0 = positions[..., triangles[:, 0], :]
    return np.cross(positions[..., triangles[:, 1], :] - p0, positions[..., triangles[:, 2], :] - p0)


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


def cotangent_laplacian(positions: np.ndarray, triangles: np.ndarray, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent Laplacian L (n, n; negative semi-definite, rows sum to zero) and the
    barycentric lumped mass (a third of each incident triangle's area per vertex)."""
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    rows, cols, vals = [], [], []
    for (j, k), (p, q, r) in (((1, 2), (a, b, c)), ((2, 0), (b, c, a)), ((0, 1), (c, a, b))):
        # The angle at p weighs the opposite edge q-r.
        u, v = q - p, r - p
        cross = np.linalg.norm(np.cross(u, v), axis=1)
        cot = np.clip(np.einsum("ij,ij->i", u, v) / np.maximum(cross, 1e-12), -COT_CLIP, COT_CLIP) / 2
        qi, ri = triangles[:, j], triangles[:, k]
        rows += [qi, ri]
        cols += [ri, qi]
        vals += [cot, cot]
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    off = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    lap = off - sp.diags(np.asarray(off.sum(axis=1)).ravel())
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    mass = np.bincount(triangles.ravel(), weights=np.repeat(area / 3, 3), minlength=n)
    return lap, mass
