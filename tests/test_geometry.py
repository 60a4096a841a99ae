"""Mesh operations and export topology: the intrinsic Delaunay Laplacian, triangulation, seam splitting."""

import numpy as np
import pytest
from scipy.spatial import Delaunay

from crowdface.geometry.objfile import read_obj
from crowdface.exchange.topology import build_topology
from crowdface.geometry.engine import face_engine
from crowdface.geometry.mesh import bounds, fan_triangulate, intrinsic_laplacian, triangle_normals


def flat_patch(seed=0, n=15):
    """A jittered grid in the plane z = 0, Delaunay-triangulated counter-clockwise."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.linspace(0, 10, n), np.linspace(0, 8, n)), -1).reshape(-1, 2)
    inner = (g[:, 0] > 0) & (g[:, 0] < 10) & (g[:, 1] > 0) & (g[:, 1] < 8)
    g[inner] += rng.uniform(-0.2, 0.2, (inner.sum(), 2))
    tris = Delaunay(g).simplices
    P = np.c_[g, np.zeros(len(g))]
    flip = triangle_normals(P, tris)[:, 2] < 0
    tris[flip] = tris[flip][:, ::-1]
    return P, tris, inner


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int16])
def test_bounds_are_each_columns_extremes_in_its_own_type(dtype):
    rng = np.random.default_rng(4)
    points = (rng.normal(0, 300, (1001, 3))).astype(dtype)[::2]  # a strided view, as a gather may give
    lo, hi = bounds(points)
    assert lo.dtype == hi.dtype == dtype
    np.testing.assert_array_equal(lo, points.min(axis=0))
    np.testing.assert_array_equal(hi, points.max(axis=0))
    assert [tuple(v) for v in bounds(points[:1])] == [tuple(points[0])] * 2


def test_laplacian_rows_sum_to_zero_and_it_is_symmetric():
    P, tris, _inner = flat_patch()
    L, mass = intrinsic_laplacian(P, tris)
    assert np.abs(L @ np.ones(len(P))).max() < 1e-12
    assert abs(L - L.T).max() < 1e-12
    assert np.linalg.eigvalsh(L.toarray()).max() < 1e-9  # negative semi-definite
    assert mass.sum() == pytest.approx(10 * 8, rel=1e-4)  # the patch's area (edges mollified by 1e-5)


def test_laplacian_has_linear_precision_on_a_flat_patch():
    P, tris, inner = flat_patch(seed=3)
    L, _mass = intrinsic_laplacian(P, tris)
    for a, b, c in ((1.0, 0.0, 0.0), (0.3, -2.0, 5.0)):
        f = a * P[:, 0] + b * P[:, 1] + c
        assert np.abs((L @ f)[inner]).max() < 1e-9  # harmonic inside: the rig reproduces affine motion
        assert np.abs((L @ f)[~inner]).max() > 1e-3  # the boundary is not (no neighbours outside)


def test_cotangent_weight_of_one_edge():
    # Two triangles sharing edge 0-1, with angles 90 and 45 degrees opposite it: (cot 90 + cot 45) / 2.
    P = np.array([[0.0, 0, 0], [2, 0, 0], [1, 1, 0], [2, -2, 0]])
    tris = np.array([[0, 1, 2], [1, 0, 3]])
    L, _ = intrinsic_laplacian(P, tris)
    assert L[0, 1] == pytest.approx((0.0 + 1.0) / 2, rel=1e-4)  # a Delaunay edge keeps its cotangent weight


def test_a_sliver_gets_no_negative_or_huge_weight():
    # A flat 20 x 1 parallelogram cut along its long diagonal into two slivers: the mesh's own
    # cotangents weigh the cut edge -0.5 and the short sides 10.25 each; the intrinsic Delaunay
    # triangulation flips the cut to the other diagonal, so the weights are 1 on the short
    # sides, 0.05 across, none negative.
    P = np.array([[0.0, 0, 0], [20, 0, 0], [20.5, 1, 0], [0.5, 1, 0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    L, _ = intrinsic_laplacian(P, tris)
    off = L.toarray() - np.diag(L.diagonal())
    assert off.min() > -1e-9
    assert off.max() < 1.0 + 1e-3


def test_fan_triangulation_keeps_the_winding():
    tris, uv = fan_triangulate([np.array([4, 5, 6, 7]), np.array([1, 2, 3])],
                               [np.array([0, 1, 2, 3]), np.array([], dtype=int)])
    assert tris.tolist() == [[4, 5, 6], [4, 6, 7], [1, 2, 3]]
    assert uv.tolist() == [[0, 1, 2], [0, 2, 3], [-1, -1, -1]]


@pytest.fixture(scope="module")
def base():
    return face_engine().base


@pytest.mark.parametrize("region", ["full", "bust"])
def test_seam_splitting_keeps_positions_and_uvs(base, region, tmp_path):
    from crowdface.exchange.gltf import DEFAULT_LOOK
    from crowdface.exchange.obj import obj_text

    engine = face_engine()
    top = build_topology(base) if region == "full" else build_topology(base, engine.head_vertices)
    # Every triangle corner (vertex, uv) becomes the one glTF vertex with that vertex and that uv.
    corners_v = top.triangles.ravel()
    corners_uv = np.concatenate([[t[0], t[j], t[j + 1]] for t in top.face_uvs for j in range(1, len(t) - 1)])
    gl = top.gl_indices
    assert np.array_equal(top.gl_source[gl], corners_v)  # a split vertex keeps its position
    np.testing.assert_allclose(top.gl_uv[gl], np.c_[top.uvs[corners_uv, 0], 1 - top.uvs[corners_uv, 1]], atol=1e-7)
    pairs = np.unique(np.c_[corners_v, corners_uv], axis=0)
    assert len(top.gl_source) == len(pairs)  # one glTF vertex per distinct (vertex, uv), no more
    seams = np.bincount(top.gl_source) > 1
    assert seams.sum() > 100  # the base mesh has UV seams, and they were split
    # The OBJ written from the same topology reads back with the same polygons and UVs.
    path = tmp_path / "m.obj"
    path.write_text(obj_text(top, base.positions, "m", 0.0, DEFAULT_LOOK))
    obj = read_obj(path)
    assert len(obj.faces) == len(top.faces)
    assert all(np.array_equal(a, b) for a, b in zip(obj.faces, top.faces))
    assert all(np.array_equal(a, b) for a, b in zip(obj.face_uvs, top.face_uvs))
    np.testing.assert_allclose(obj.uvs, top.uvs, atol=1e-6)
    np.testing.assert_allclose(obj.positions, base.positions[top.vertices], atol=1e-4)
