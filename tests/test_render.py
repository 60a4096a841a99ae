"""The vectorised rasteriser against the per-triangle loop it replaced (never on timings)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageDraw

from crowdface.exchange import render
from crowdface.exchange.render import render_view, rotation_y


def reference_render_view(positions, triangles, yaw_degrees=0.0, size=256, centre=None, extent=None,
                          markers=None):
    """The original per-triangle loop, kept as the fast path's oracle; its lighting is smooth
    (each vertex lit by its area-weighted normal, the light interpolated across the triangle)."""
    rot = rotation_y(yaw_degrees)
    used = np.unique(triangles)
    if centre is None:
        centre = (positions[used].min(0) + positions[used].max(0)) / 2
    p = (positions - centre) @ rot.T
    if extent is None:
        extent = float(np.abs(p[used, :2]).max()) * 1.05
    scale = size / (2 * extent)
    sx = (p[:, 0] * scale + size / 2)
    sy = (size / 2 - p[:, 1] * scale)
    depth = p[:, 2]

    tri = triangles
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    keep = (normals[:, 2] > 0) & (lengths > 0)
    vertex_normals = np.zeros_like(p)
    for k in range(3):
        np.add.at(vertex_normals, tri[:, k], normals)
    vertex_normals /= np.maximum(np.linalg.norm(vertex_normals, axis=1, keepdims=True), 1e-12)
    tri = tri[keep]
    key = np.array([-0.4, 0.5, 0.77])
    key /= np.linalg.norm(key)
    fill = np.array([0.6, 0.1, 0.8])
    fill /= np.linalg.norm(fill)
    lit = 0.18 + 0.62 * np.clip(vertex_normals @ key, 0, 1) + 0.25 * np.clip(vertex_normals @ fill, 0, 1)
    shade = lit[tri]

    zbuf = np.full((size, size), -np.inf)
    image = np.full((size, size), 0.93)
    x0, y0, x1, y1 = sx[tri[:, 0]], sy[tri[:, 0]], sx[tri[:, 1]], sy[tri[:, 1]]
    x2, y2 = sx[tri[:, 2]], sy[tri[:, 2]]
    xmin = np.clip(np.floor(np.minimum(np.minimum(x0, x1), x2)), 0, size - 1).astype(int)
    xmax = np.clip(np.ceil(np.maximum(np.maximum(x0, x1), x2)), 0, size - 1).astype(int)
    ymin = np.clip(np.floor(np.minimum(np.minimum(y0, y1), y2)), 0, size - 1).astype(int)
    ymax = np.clip(np.ceil(np.maximum(np.maximum(y0, y1), y2)), 0, size - 1).astype(int)
    z0, z1, z2 = depth[tri[:, 0]], depth[tri[:, 1]], depth[tri[:, 2]]
    for i in range(len(tri)):
        if xmax[i] < xmin[i] or ymax[i] < ymin[i]:
            continue
        gx, gy = np.meshgrid(np.arange(xmin[i], xmax[i] + 1) + 0.5, np.arange(ymin[i], ymax[i] + 1) + 0.5)
        d = (y1[i] - y2[i]) * (x0[i] - x2[i]) + (x2[i] - x1[i]) * (y0[i] - y2[i])
        if abs(d) < 1e-12:
            continue
        w0 = ((y1[i] - y2[i]) * (gx - x2[i]) + (x2[i] - x1[i]) * (gy - y2[i])) / d
        w1 = ((y2[i] - y0[i]) * (gx - x2[i]) + (x0[i] - x2[i]) * (gy - y2[i])) / d
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6)
        if not inside.any():
            continue
        z = w0 * z0[i] + w1 * z1[i] + w2 * z2[i]
        rows = gy.astype(int)
        cols = gx.astype(int)
        region = zbuf[rows, cols]
        win = inside & (z > region)
        zbuf[rows[win], cols[win]] = z[win]
        image[rows[win], cols[win]] = w0[win] * shade[i, 0] + w1[win] * shade[i, 1] + w2[win] * shade[i, 2]
    rgb = np.stack([image * 0.95, image * 0.86, image * 0.80], axis=-1)
    img = Image.fromarray((np.clip(rgb, 0, 1) * 255).astype(np.uint8), "RGB")
    if markers is not None and len(markers):
        draw = ImageDraw.Draw(img)
        q = (markers - centre) @ rot.T
        for (mx, my, mz) in q:
            px, py = mx * scale + size / 2, size / 2 - my * scale
            ix, iy = int(px), int(py)
            visible = 0 <= ix < size and 0 <= iy < size and mz >= zbuf[iy, ix] - 0.02 * extent
            r = max(2, size // 120)
            draw.ellipse([px - r, py - r, px + r, py + r],
                         fill=(220, 30, 30) if visible else None, outline=(220, 30, 30))
    return img


@pytest.fixture(scope="module")
def head():
    from crowdface.geometry.engine import face_engine

    e = face_engine()
    tris, centre, extent = e.head_frame
    return e.base.positions, tris, centre, extent


def pixels(img: Image.Image) -> np.ndarray:
    return np.asarray(img, dtype=np.int16)


@pytest.mark.parametrize("yaw", [0.0, 90.0])
def test_real_head_matches_reference_loop(head, yaw):
    P, tris, centre, extent = head
    # Markers too: their visible/hidden fill reads the z-buffer, not just the image.
    markers = P[np.unique(tris)][::400]
    new = pixels(render_view(P, tris, yaw, size=220, centre=centre, extent=extent, markers=markers))
    old = pixels(reference_render_view(P, tris, yaw, size=220, centre=centre, extent=extent, markers=markers))
    assert new.shape == (220, 220, 3)
    assert np.array_equal(new, old)
    # A real render, not two equally blank canvases: a head covers much of the frame in many shades.
    background = np.all(new == new[0, 0], axis=-1)
    assert 0.2 < (~background).mean() < 0.9
    assert len(np.unique(new[~background][:, 0])) > 50


def test_chunk_boundaries_do_not_change_the_image(head, monkeypatch):
    # The head fits one chunk at this size; a tiny odd chunk makes triangles straddle chunks.
    P, tris, centre, extent = head
    old = pixels(reference_render_view(P, tris, 30.0, size=120, centre=centre, extent=extent))
    monkeypatch.setattr(render, "_PAIR_CHUNK", 97)
    new = pixels(render_view(P, tris, 30.0, size=120, centre=centre, extent=extent))
    assert np.array_equal(new, old)


FRAME = dict(size=64, centre=np.zeros(3), extent=1.5)
# Counter-clockwise seen from +Z, so both face the camera; different slopes give different shades.
NEAR = np.array([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [0.0, 1.0, 0.5]])
FAR = np.array([[-1.2, -1.2, -0.5], [1.2, -1.2, -0.1], [0.0, 1.2, -0.5]])


def test_zbuffer_nearer_triangle_wins_in_either_order():
    P = np.vstack([NEAR, FAR])
    near_only = pixels(render_view(P, np.array([[0, 1, 2]]), **FRAME))
    far_only = pixels(render_view(P, np.array([[3, 4, 5]]), **FRAME))
    covered = np.any(near_only != near_only[0, 0], axis=-1)
    assert covered.sum() > 200
    assert not np.array_equal(near_only[covered], far_only[covered])
    for order in ([[0, 1, 2], [3, 4, 5]], [[3, 4, 5], [0, 1, 2]]):
        both = pixels(render_view(P, np.array(order), **FRAME))
        assert np.array_equal(both[covered], near_only[covered]), order
        assert np.array_equal(both[~covered], far_only[~covered]), order


@pytest.mark.parametrize("chunk", [None, 50])
def test_exact_depth_tie_goes_to_the_earlier_triangle(chunk, monkeypatch):
    # The loop overwrote only on strictly greater depth, so on an exact tie the first triangle
    # stayed. Shade follows the normal, so coplanar faces can't differ through render_view;
    # drive the rasteriser with the same face twice under two shades instead. A small chunk
    # puts the two copies in different chunks, where the tie is settled against the z-buffer.
    if chunk:
        monkeypatch.setattr(render, "_PAIR_CHUNK", chunk)
    sx = np.array([4.0, 28.0, 16.0])
    sy = np.array([28.0, 28.0, 4.0])
    depth = np.array([0.25, 0.25, 0.25])
    tris = np.array([[0, 1, 2], [0, 1, 2]])
    for shades in ([0.3, 0.7], [0.7, 0.3]):
        per_corner = np.repeat(np.array(shades)[:, None], 3, axis=1)  # flat: every corner lit alike
        zbuf, image = render._rasterise(sx, sy, depth, tris, per_corner, 32)
        drawn = np.isfinite(zbuf)
        assert drawn.sum() > 100
        assert np.allclose(image[drawn], shades[0], atol=1e-12)


def test_back_faces_are_culled():
    clockwise = NEAR[[0, 2, 1]]
    img = pixels(render_view(clockwise, np.array([[0, 1, 2]]), **FRAME))
    assert np.all(img == img[0, 0])
    counter_clockwise = pixels(render_view(NEAR, np.array([[0, 1, 2]]), **FRAME))
    assert np.any(counter_clockwise != img[0, 0])
