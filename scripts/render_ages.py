"""The same members at 20 and at 60, side by side: docs/ages.png.

    .venv/bin/python scripts/render_ages.py [OUT.png] [MEMBERS]

Draws MEMBERS (default 3) members of one request twice, once with `--ages 20-20` and once
with `--ages 60-60`. A member's draws come from its own streams, which its age does not
enter (anthropometry.ages), so each pair is one person at two ages: its norms moved along
the records' lines (NIOSH 2003 White: its face, stature, weight and neck; the other body
measures by ANSUR II White's lines, derived), its shape blended toward MakeHuman's old
target (0.54 at 60). Each member stands front and side at one scale, then its head.
"""

from __future__ import annotations

import sys
from pathlib import Path

from crowdface.crowd import CrowdSpec
from crowdface.exchange.render import contact_sheet, head_ride, lineup_image, render_view, save_png
from crowdface.pipeline import sample_crowd

ROOT = Path(__file__).resolve().parents[1]
AGES = (20, 60)
HEAD_SIZE = 300


def main(argv: list[str]) -> None:
    out = Path(argv[0]) if argv else ROOT / "docs" / "ages.png"
    count = int(argv[1]) if len(argv) > 1 else 3
    crowds = [sample_crowd(CrowdSpec(name="ages", size=count, female_percent=50, seed=7,
                                     mix={"niosh2003-white": 100}, ages=(age, age))) for age in AGES]
    engine = crowds[0].engine
    bodies, heads = [], []
    tris, centre, extent = engine.head_frame
    for i in range(count):
        for crowd in crowds:
            mesh = crowd.meshes(i, i + 1)[0]
            stature, weight = crowd.body_requested[i, :2]
            label = f"{crowd.ids[i]} {crowd.sexes[i][0].upper()} at {crowd.ages[i]:.0f}"
            bodies.append((f"{label}\n{stature:.0f} mm, {weight:.1f} kg", mesh))
            head = mesh - head_ride(engine, mesh)
            heads.append((label, [render_view(head, tris, yaw, size=HEAD_SIZE, centre=centre, extent=extent)
                                  for yaw in (0.0, 90.0)]))
    lineup = lineup_image(engine, bodies)
    faces = contact_sheet(heads, columns=len(heads))
    from PIL import Image

    sheet = Image.new("RGB", (max(lineup.width, faces.width), lineup.height + faces.height), (255, 255, 255))
    sheet.paste(lineup, (0, 0))
    sheet.paste(faces, (0, lineup.height))
    save_png(sheet, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
