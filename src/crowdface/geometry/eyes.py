"""Eyeballs and lids: the globe keeps its size and the lids slide over it.

Each eyeball is a rigid part of the base mesh that the rig translates with its pupil. The
rig's linear map knows nothing of the globe, so where a member's lids narrow or its eye
sits deeper than on the base mesh, lid skin would pass into the ball. `slide_lids` puts
every lid vertex that would be inside back onto the globe's surface (radially, plus a
hair of clearance): the lid rests on the globe as a real lid does, and nothing else moves.

The lids are the skin within LID_BAND_MM outside the globe's sphere, in front of its centre,
on the base mesh: on MakeHuman's mesh that band holds both lid margins and nothing of the
brow or cheek. MakeHuman's lid-margin vertices (en, ex, ps, pi) sit slightly *inside* the
sphere (12-14.5 mm from the centre of a 15 mm globe, where the modelled ball tucks under
the lids), so they are not in the band and their landmarks are never moved by this step.

The globe's size stays the base mesh's whatever the face: MakeHuman's is 29.9 mm across,
larger than an adult eye (24.2 mm transverse x 23.7 mm sagittal x 22.0-24.8 mm axial on CT
of 250 adults, with no significant difference by sex or age: Bekerman, Gottlieb & Vaiman
2014, J Ophthalmol, doi:10.1155/2014/503645); its lids were modelled around that ball, so
shrinking it would open a gap behind them (a base mesh with a true-size globe keeps it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# See the module's docstring.
LID_BAND_MM = 2.5
# Where a lid is put back, it rests this far outside the sphere: enough that the check
# below never reads a float rounding as contact, far below any visible gap.
LID_CLEARANCE_MM = 0.01
# Lid contact eases in over this distance from the globe (see slide_lids): about the lid
# band's vertex spacing on MakeHuman's mesh, so a pushed vertex carries its neighbours.
LID_EASE_MM = 1.0


@dataclass(frozen=True)
class Eyeball:
    part: str
    vertices: np.ndarray  # the rigid part's vertices
    radius_mm: float  # mean distance of its vertices from their centroid on the base mesh
    lid: np.ndarray  # the skin vertices that rest on it (see LID_BAND_MM)


def eyeballs(base, keep_still: np.ndarray | None = None) -> list[Eyeball]:
    """The eyeballs of a base mesh (its rigid parts), each with its lid band; vertices in
    `keep_still` (the landmarks' own) are left out of the band so landmarks stay exact."""
    P0 = base.positions
    skin = np.arange(base.skin_vertex_count)
    if keep_still is not None:
        skin = np.setdiff1d(skin, keep_still)
    out = []
    for part, verts in base.rigid_parts.items():
        centre = P0[verts].mean(0)
        radius = float(np.linalg.norm(P0[verts] - centre, axis=1).mean())
        d = np.linalg.norm(P0[skin] - centre, axis=1)
        lid = skin[(d >= radius) & (d < radius + LID_BAND_MM) & (P0[skin, 2] > centre[2])]
        out.append(Eyeball(part, np.asarray(verts), radius, lid))
    return out


def slide_lids(positions: np.ndarray, balls: list[Eyeball]) -> np.ndarray:
    """Meshes (N, V, 3) mm with every lid vertex outside its (moved) eyeball; changed in place.

    Where any lid vertex of a member's eye would be inside, that eye's whole lid band is
    remapped along the rays from the globe's centre: a vertex at distance d < r + w goes to
    r + w exp((d - r) / w - 1), with r the radius plus LID_CLEARANCE_MM and w = LID_EASE_MM.
    The map is monotone and meets the identity smoothly at r + w, so contact eases in over
    a millimetre instead of creasing the lid where a hard projection would fold it."""
    reach = np.array([b.radius_mm for b in balls]) + LID_CLEARANCE_MM
    for ball, r in zip(balls, reach):
        # Axis-first (3, N, B) arrays: the arithmetic then runs along the lid's vertices, not
        # along an axis of 3 (which numpy's loops handle several times slower).
        centre = positions[:, ball.vertices].mean(axis=1).T[:, :, None]
        lid = np.ascontiguousarray(np.moveaxis(positions[:, ball.lid], -1, 0))
        v = lid - centre
        dist = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if not (dist < r).any():
            continue
        eased = r + LID_EASE_MM * np.exp((dist - r) / LID_EASE_MM - 1)
        # Only vertices inside the ease move (p + v (s - 1)), and only in members where one
        # is inside the globe: the rest keep their bits.
        inside = (dist < r + LID_EASE_MM) & (dist < r).any(axis=1, keepdims=True)
        stretch = np.where(inside, eased / np.maximum(dist, 1e-9) - 1, 0.0).astype(positions.dtype)
        positions[:, ball.lid] = np.moveaxis(lid + v * stretch, 0, -1)
    return positions


def penetration_mm(positions: np.ndarray, balls: list[Eyeball]) -> np.ndarray:
    """Per mesh (N,), how deep (mm) any lid vertex lies inside its eyeball (0 when none does)."""
    depth = np.zeros(len(positions))
    for ball in balls:
        centre = positions[:, ball.vertices].mean(axis=1, keepdims=True)
        d = np.linalg.norm(positions[:, ball.lid] - centre, axis=-1)
        depth = np.maximum(depth, (ball.radius_mm - d).max(axis=1))
    return np.maximum(depth, 0.0)
