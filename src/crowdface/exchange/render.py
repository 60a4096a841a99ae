"""Headless CPU rendering: a z-buffered orthographic rasteriser for previews and contact sheets.

No GPU, no display: pure numpy plus Pillow for text and PNG. Good enough to look at
shape (Lambert shading with a key and a fill light), not a production renderer.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from crowdface.atomic import atomic_write_bytes


# A portrait key light from the upper left front and a weaker fill from the right, over a
# little ambient: the three-point habit, enough to read the shape of a face in grey.
KEY_LIGHT = np.array([-0.4, 0.5, 0.77])
FILL_LIGHT = np.array([0.6, 0.1, 0.8])
AMBIENT, KEY_WEIGHT, FILL_WEIGHT = 0.18, 0.62, 0.25
SKIN_TINT = (0.95, 0.86, 0.80)  # warm grey: reads as skin without pretending to a skin tone
AUTO_FRAME_MARGIN = 0.05  # 5 % around the model when no frame is given
# A landmark marker counts as visible within 2 % of the frame of the surface in front of it:
# landmarks sit on the surface, so a strict depth test would hide half of them in z-fighting.
MARKER_DEPTH_SLACK = 0.02

def rotation_y(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def render_view(positions: np.ndarray, triangles: np.ndarray, yaw_degrees: float = 0.0,
                size: int = 256, centre: np.ndarray | None = None, extent: float | None = None,
                markers: np.ndarray | None = None, labels: list[str] | None = None,
                colours: list[tuple[int, int, int]] | None = None) -> Image.Image:
    """Render triangles seen from +Z after turning the model by `yaw_degrees` about Y.

    `centre` and `extent` (the half-width of the square view, in model units) frame the
    shot; passing the same values for every member keeps a contact sheet comparable.
    `markers` (M, 3) are drawn as dots (red, or `colours`), filled where they are visible;
    `labels` names each visible one beside its dot.
    """
    rot = rotation_y(yaw_degrees)
    used = np.unique(triangles)
    if centre is None:
        centre = (positions[used].min(0) + positions[used].max(0)) / 2
    p = (positions - centre) @ rot.T
    if extent is None:
        extent = float(np.abs(p[used, :2]).max()) * (1 + AUTO_FRAME_MARGIN)
    scale = size / (2 * extent)
    sx = (p[:, 0] * scale + size / 2)
    sy = (size / 2 - p[:, 1] * scale)
    depth = p[:, 2]

    tri = triangles
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    keep = (normals[:, 2] > 0) & (lengths > 0)  # back-face culling: counter-clockwise faces the camera
    # Smooth (Gouraud) shading: each vertex lit by its area-weighted normal, the light
    # interpolated across the triangle, so the mesh's facets do not show (a faceted face
    # reads older and rougher than the surface it stands for).
    vertex_normals = np.zeros_like(p)
    for k in range(3):
        np.add.at(vertex_normals, tri[:, k], normals)
    vertex_normals /= np.maximum(np.linalg.norm(vertex_normals, axis=1, keepdims=True), 1e-12)
    tri = tri[keep]
    key = KEY_LIGHT / np.linalg.norm(KEY_LIGHT)
    fill = FILL_LIGHT / np.linalg.norm(FILL_LIGHT)
    lit = (AMBIENT + KEY_WEIGHT * np.clip(vertex_normals @ key, 0, 1)
           + FILL_WEIGHT * np.clip(vertex_normals @ fill, 0, 1))
    shade = lit[tri]  # (T, 3): per corner

    zbuf, image = _rasterise(sx, sy, depth, tri, shade, size)
    rgb = image[..., None] * np.array(SKIN_TINT)
    img = Image.fromarray((np.clip(rgb, 0, 1) * 255).astype(np.uint8), "RGB")
    if markers is not None and len(markers):
        draw = ImageDraw.Draw(img)
        q = (markers - centre) @ rot.T
        for k, (mx, my, mz) in enumerate(q):
            px, py = mx * scale + size / 2, size / 2 - my * scale
            ix, iy = int(px), int(py)
            visible = 0 <= ix < size and 0 <= iy < size and mz >= zbuf[iy, ix] - MARKER_DEPTH_SLACK * extent
            r = max(2, size // 120)
            colour = colours[k] if colours is not None else (220, 30, 30)
            draw.ellipse([px - r, py - r, px + r, py + r], fill=colour if visible else None, outline=colour)
            if labels is not None and visible:
                draw.text((px + r + 1, py - 6), labels[k], fill=colour, stroke_width=2, stroke_fill=(255, 255, 255))
    return img


# Upper bound on (triangle, pixel) candidate pairs held at once: about a dozen
# float64/int64 arrays of this length, i.e. tens of MB whatever the mesh or view size.
_PAIR_CHUNK = 1 << 18


def _rasterise(sx: np.ndarray, sy: np.ndarray, depth: np.ndarray, tri: np.ndarray,
               shade: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer `tri` (already culled) into a (size, size) depth buffer and shade image;
    `shade` (T, 3) per corner is interpolated across each triangle.

    Hand-written on purpose: no maintained pure-numpy rasteriser fits, and the usual
    renderers (pyrender, moderngl, Open3D) need OpenGL or a display, which headless
    CI and report generation do not have.

    Every triangle's bounding box is flattened into one sequence of candidate pairs in
    triangle order, processed in fixed-size chunks so memory does not grow with the
    mesh or the image.
    """
    zbuf = np.full(size * size, -np.inf)
    image = np.full(size * size, 0.93)
    x0, y0, x1, y1 = sx[tri[:, 0]], sy[tri[:, 0]], sx[tri[:, 1]], sy[tri[:, 1]]
    x2, y2 = sx[tri[:, 2]], sy[tri[:, 2]]
    d = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
    ok = np.abs(d) >= 1e-12  # degenerate in screen space: nothing to draw, and w would divide by ~0
    x0, y0, x1, y1, x2, y2, d = x0[ok], y0[ok], x1[ok], y1[ok], x2[ok], y2[ok], d[ok]
    z0, z1, z2 = depth[tri[ok, 0]], depth[tri[ok, 1]], depth[tri[ok, 2]]
    shade = shade[ok]
    if not len(d):
        return zbuf.reshape(size, size), image.reshape(size, size)
    xmin = np.clip(np.floor(np.minimum(np.minimum(x0, x1), x2)), 0, size - 1).astype(np.int64)
    xmax = np.clip(np.ceil(np.maximum(np.maximum(x0, x1), x2)), 0, size - 1).astype(np.int64)
    ymin = np.clip(np.floor(np.minimum(np.minimum(y0, y1), y2)), 0, size - 1).astype(np.int64)
    ymax = np.clip(np.ceil(np.maximum(np.maximum(y0, y1), y2)), 0, size - 1).astype(np.int64)
    width = xmax - xmin + 1
    area = width * (ymax - ymin + 1)
    ends = np.cumsum(area)
    begins = ends - area
    # Per-triangle edge coefficients, the same subtractions the loop did as scalars.
    a0, b0 = y1 - y2, x2 - x1
    a1, b1 = y2 - y0, x0 - x2
    total = int(ends[-1])
    for lo in range(0, total, _PAIR_CHUNK):
        hi = min(lo + _PAIR_CHUNK, total)
        first = int(np.searchsorted(ends, lo, side="right"))
        last = int(np.searchsorted(ends, hi - 1, side="right"))
        counts = area[first:last + 1].copy()
        counts[0] -= lo - begins[first]
        counts[-1] -= ends[last] - hi
        t = np.repeat(np.arange(first, last + 1), counts)
        local = np.arange(lo, hi) - begins[t]
        row = ymin[t] + local // width[t]
        col = xmin[t] + local % width[t]
        gx = col + 0.5
        gy = row + 0.5
        dx, dy = gx - x2[t], gy - y2[t]
        dt = d[t]
        w0 = (a0[t] * dx + b0[t] * dy) / dt
        w1 = (a1[t] * dx + b1[t] * dy) / dt
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6)
        if not inside.any():
            continue
        t, w0, w1, w2 = t[inside], w0[inside], w1[inside], w2[inside]
        z = w0 * z0[t] + w1 * z1[t] + w2 * z2[t]
        pix = row[inside] * size + col[inside]
        # The loop let a triangle win only on strictly greater depth, so per pixel the
        # nearest z wins and, on an exact tie, the earliest triangle. lexsort is stable and
        # pairs arrive in triangle order, so the first entry of each pixel run is that winner;
        # NaN depths sort last and then fail the > test below, as they did in the loop.
        order = np.lexsort((-z, pix))
        pix_sorted = pix[order]
        head = np.empty(len(order), dtype=bool)
        head[0] = True
        np.not_equal(pix_sorted[1:], pix_sorted[:-1], out=head[1:])
        best = order[head]
        pix_best, z_best = pix[best], z[best]
        # Chunks are in triangle order too, so a later chunk must beat earlier ones strictly.
        win = z_best > zbuf[pix_best]
        zbuf[pix_best[win]] = z_best[win]
        chosen = best[win]
        image[pix_best[win]] = (w0[chosen] * shade[t[chosen], 0] + w1[chosen] * shade[t[chosen], 1]
                                + w2[chosen] * shade[t[chosen], 2])
    return zbuf.reshape(size, size), image.reshape(size, size)


def contact_sheet(tiles: list[tuple[str, list[Image.Image]]], columns: int = 4) -> Image.Image:
    """Grid of labelled tiles; each tile is a row of views of one member."""
    if not tiles:
        raise ValueError("contact sheet needs at least one tile")
    views = tiles[0][1]
    tile_w = sum(v.width for v in views)
    tile_h = views[0].height + 18
    rows = math.ceil(len(tiles) / columns)
    sheet = Image.new("RGB", (columns * tile_w, rows * tile_h), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for k, (label, images) in enumerate(tiles):
        ox, oy = (k % columns) * tile_w, (k // columns) * tile_h
        x = ox
        for im in images:
            sheet.paste(im, (x, oy + 18))
            x += im.width
        draw.text((ox + 4, oy + 3), label, fill=(20, 20, 20))
    return sheet


def save_png(image: Image.Image, path: Path) -> None:
    import io

    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    atomic_write_bytes(Path(path), buffer.getvalue())


# Contact-sheet views: 300 px a side shows a face's features (lids, alae, lip line) at
# about 1.2 px per mm; the 220 px sheet before blurred them.
CONTACT_SHEET_SIZE = 300
# Lineup: one square view per member and side, cropped to the body's width (front: arms in
# MakeHuman's A pose; side: the body's depth), 560 px high: about 3 px per cm of stature.
LINEUP_SIZE = 560
LINEUP_CROP = {0.0: 0.62, 90.0: 0.36}
LINEUP_LABEL_H = 34
LINEUP_COLUMNS = 6


def render_contact_sheet(engine, members: list[tuple[str, np.ndarray]], path: Path,
                         size: int = CONTACT_SHEET_SIZE) -> None:
    """Members (label, positions mm) front and profile, framed alike by the engine's head
    frame, each head brought to the base head's place (a body carries its head up or down)."""
    tris, centre, extent = engine.head_frame
    tiles = []
    for name, positions in members:
        positions = positions - head_ride(engine, positions)
        views = [render_view(positions, tris, yaw, size=size, centre=centre, extent=extent) for yaw in (0.0, 90.0)]
        tiles.append((name, views))
    save_png(contact_sheet(tiles, columns=4), path)


def head_ride(engine, positions: np.ndarray) -> np.ndarray:
    """(3,) mm: how far a member's head sits from the base head (the mean of its pinned landmarks')."""
    return (engine.landmarks_on(positions[None])[0] - engine.base_landmarks)[engine.pinned].mean(axis=0)


def render_lineup(engine, members: list[tuple[str, np.ndarray]], path: Path, size: int = LINEUP_SIZE) -> None:
    """Members (label, positions mm) standing side by side, front and side views at one
    scale, feet on one floor: what differs in build and height shows as it would in a crowd."""
    save_png(lineup_image(engine, members, size), path)


def lineup_image(engine, members: list[tuple[str, np.ndarray]], size: int = LINEUP_SIZE) -> Image.Image:
    """The lineup (render_lineup) as an image, rows of LINEUP_COLUMNS members."""
    tris = engine.base.skin_triangles
    floors = [positions[:engine.base.skin_vertex_count, 1].min() for _label, positions in members]
    tallest = max(p[:engine.base.skin_vertex_count, 1].max() - f for (_l, p), f in zip(members, floors))
    extent = 0.5 * tallest * (1 + 2 * AUTO_FRAME_MARGIN)
    tiles = []
    for (label, positions), floor in zip(members, floors):
        centre = np.array([0.0, floor + extent - AUTO_FRAME_MARGIN * tallest, 0.0])  # the feet near the bottom
        views = []
        for yaw, keep in LINEUP_CROP.items():
            image = render_view(positions, tris, yaw, size=size, centre=centre, extent=extent)
            margin = int(size * (1 - keep) / 2)
            views.append(image.crop((margin, 0, size - margin, size)))
        tiles.append((label, views))
    width = sum(v.width for v in tiles[0][1])
    columns = min(len(tiles), LINEUP_COLUMNS)
    rows = math.ceil(len(tiles) / columns)
    height = size + LINEUP_LABEL_H
    sheet = Image.new("RGB", (width * columns, height * rows), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for k, (label, views) in enumerate(tiles):
        x, y = (k % columns) * width, (k // columns) * height
        draw.multiline_text((x + 4, y + size + 2), label, fill=(20, 20, 20), spacing=2)
        for view in views:
            sheet.paste(view, (x, y))
            x += view.width
    return sheet


# The check picture of a prepared head: front, 30 degrees and profile, 640 px each (about 2 px
# per mm over a head, so neighbouring landmarks' labels can be told apart).
CHECK_VIEW_SIZE = 640
CHECK_YAWS = (0.0, 30.0, 90.0)
CHECK_FRAME = 0.7  # half the view's width, as a share of the landmarks' largest span
CHECK_COLOURS = {"found": (200, 30, 30), "unsure": (235, 130, 0), "hint": (30, 90, 220)}


def render_landmark_check(positions: np.ndarray, triangles: np.ndarray, landmarks: dict[str, np.ndarray],
                          kinds: dict[str, str], path: Path, size: int = CHECK_VIEW_SIZE) -> None:
    """A head (mm, Y up, Z forward) from the front, 30 degrees and the side with every
    landmark dotted and named, coloured by `kinds` (CHECK_COLOURS: found, unsure, hint)."""
    ids = list(landmarks)
    pts = np.array([landmarks[k] for k in ids])
    centre = (pts.min(0) + pts.max(0)) / 2
    extent = float((pts.max(0) - pts.min(0)).max()) * CHECK_FRAME
    colours = [CHECK_COLOURS[kinds.get(k, "found")] for k in ids]
    views = [render_view(positions, triangles, yaw, size=size, centre=centre, extent=extent,
                         markers=pts, labels=ids, colours=colours) for yaw in CHECK_YAWS]
    legend = "  ".join(f"{name}: {kind}" for kind, name in (("found", "red"), ("unsure", "orange"), ("hint", "blue")))
    sheet = contact_sheet([(f"{path.stem}: front, {CHECK_YAWS[1]:.0f} degrees, profile. {legend}", views)], columns=1)
    save_png(sheet, path)
