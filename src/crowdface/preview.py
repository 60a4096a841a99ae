"""Contact sheets: members rendered front and profile on the CPU, labelled with their ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crowdface.render import contact_sheet, render_view, save_png


def head_frame(engine) -> tuple[np.ndarray, np.ndarray, float]:
    """Triangles of the head above the chin-neck line and a fixed camera frame (mm)."""
    positions = engine.base.positions
    lm = engine.base.landmark_positions()
    tris = engine.base.triangles
    floor = lm["gn"][1] - 25.0
    head_tris = tris[(positions[tris][:, :, 1] > floor).all(axis=1)]
    centre = np.array([0.0, (lm["v"][1] + floor) / 2, lm["t_l"][2]])
    extent = 0.62 * (lm["v"][1] - floor)
    return head_tris, centre, extent


def render_contact_sheet(engine, members: list[tuple[str, np.ndarray]], path: Path, size: int = 220) -> None:
    tris, centre, extent = head_frame(engine)
    tiles = []
    for name, positions in members:
        views = [render_view(positions, tris, yaw, size=size, centre=centre, extent=extent) for yaw in (0.0, 90.0)]
        tiles.append((name, views))
    save_png(contact_sheet(tiles, columns=4), path)
