"""Wavefront OBJ writing: one file per member (millimetres, Y up) and one shared MTL.

Every member shares the base mesh's polygons and UVs, so only the `v` lines change: the
static `vt`/`f` lines come from the export topology, built once.
"""

from __future__ import annotations

import numpy as np

from crowdface.exchange.topology import Topology

MTL_NAME = "crowd.mtl"


def obj_text(topology: Topology, positions_mm: np.ndarray, name: str) -> str:
    """OBJ of one member: positions (V, 3) in mm over the whole base mesh."""
    p = positions_mm[topology.vertices]
    header = (f"# crowdface member {name}\n# units: millimetres; Y up, Z forward, +X the subject's left\n"
              f"mtllib {MTL_NAME}\no {name}\n")
    verts = "\n".join(f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in p.tolist())
    return header + verts + "\n" + topology.obj_static


def mtl_text(material: str, rgba: list[float]) -> str:
    r, g, b, _a = rgba
    return (f"# crowdface shared material: every member uses the base mesh's UV layout\n"
            f"newmtl {material}\nKd {r:.3f} {g:.3f} {b:.3f}\nKa 0 0 0\nKs 0.05 0.05 0.05\nNs 20\nd 1\nillum 2\n")

