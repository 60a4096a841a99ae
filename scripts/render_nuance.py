"""The same measurements with and without nuance, side by side: docs/nuance.png.

    .venv/bin/python scripts/render_nuance.py [OUT.png] [MEMBERS]

Draws MEMBERS (default 4) members of the demo's request and renders each face twice, front
and profile: its body and landmarks as drawn, once with nuance 0 and once with the crowd's
nuance (geometry.nuance). Both faces measure the same to 0.01 mm; the row under each pair
prints the largest difference of any measurement and the RMS surface change (mm).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from crowdface.crowd import CrowdSpec
from crowdface.exchange.render import contact_sheet, head_ride, render_view, save_png
from crowdface.pipeline import sample_crowd

ROOT = Path(__file__).resolve().parents[1]
SIZE = 300


def main(argv: list[str]) -> None:
    out = Path(argv[0]) if argv else ROOT / "docs" / "nuance.png"
    count = int(argv[1]) if len(argv) > 1 else 4
    spec = CrowdSpec(name="nuance", size=count, female_percent=50, seed=7,
                     mix={"3dfn-eur": 40, "ansur2-black": 30, "niosh2003-hispanic": 30})
    crowd = sample_crowd(spec)
    plain = replace(crowd, nuance=np.zeros_like(crowd.nuance))
    engine = crowd.engine
    tris, centre, extent = engine.head_frame
    face = engine.head_vertices[engine.head_vertices < engine.base.skin_vertex_count]
    tiles = []
    for i in range(count):
        with_nuance, without = crowd.meshes(i, i + 1)[0], plain.meshes(i, i + 1)[0]
        measured = [crowd.measure(engine.landmarks_on(m[None]), [i])[0] for m in (with_nuance, without)]
        heads = [m - head_ride(engine, m) for m in (without, with_nuance)]
        rms = float(np.sqrt((np.linalg.norm(heads[1] - heads[0], axis=1)[face] ** 2).mean()))
        for label, head in zip(("no nuance", f"nuance {spec.nuance:g}"), heads):
            views = [render_view(head, tris, yaw, size=SIZE, centre=centre, extent=extent) for yaw in (0.0, 90.0)]
            tiles.append((f"{crowd.ids[i]} {crowd.sexes[i][0].upper()} {label}: measures differ "
                          f"{np.abs(measured[0] - measured[1]).max():.4f} mm, surface {rms:.2f} mm RMS", views))
    save_png(contact_sheet(tiles, columns=2), out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
