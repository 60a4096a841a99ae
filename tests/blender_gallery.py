"""Run by Blender's Python (the bpy wheel, in its own venv): import a gallery GLB as an artist
would and print what Blender made of it as one JSON line: its mesh objects and mesh data
blocks (a cluster's instances share one), each top-level node's members (its custom
properties, from the glTF extras) and mesh objects, every bust's bounding-box centre in glTF's
frame (metres, Y up), and the import's time. Called by tests/test_scale.py; not a test module.

    .venv-blender/bin/python tests/blender_gallery.py GALLERY.glb
"""

import json
import sys
import time

import bpy
from mathutils import Vector

bpy.ops.wm.read_factory_settings(use_empty=True)
started = time.perf_counter()
bpy.ops.import_scene.gltf(filepath=sys.argv[-1])
import_s = time.perf_counter() - started

meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
nodes = []
for top in (o for o in bpy.context.scene.objects if o.parent is None):
    own = [top] if top.type == "MESH" else []
    members = list(top["members"]) if "members" in top else [top.get("member", top.name)]
    nodes.append({"name": top.name, "members": members,
                  "mesh_objects": len(own) + sum(1 for c in top.children_recursive if c.type == "MESH")})


def centre(obj) -> list[float]:
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    lo = [min(c[k] for c in corners) for k in range(3)]
    hi = [max(c[k] for c in corners) for k in range(3)]
    x, y, z = ((a + b) / 2 for a, b in zip(lo, hi))
    return [x, z, -y]  # Blender's Z up back to glTF's Y up


print(json.dumps({"import_s": import_s, "mesh_objects": len(meshes), "mesh_data": len({o.data.name for o in meshes}),
                  "nodes": nodes, "centres": [centre(o) for o in meshes]}))
