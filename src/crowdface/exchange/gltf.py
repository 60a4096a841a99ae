"""glTF 2.0 binary (GLB): one file per member, and one gallery of every member's bust.

Units: metres, Y up, as the glTF 2.0 specification requires. Every member shares the base
mesh's topology and UV layout (exchange.topology), so UVs and indices are built once.
"""

from __future__ import annotations

import json
import math
import shutil
import struct
import tempfile
from collections.abc import Sequence

import numpy as np

from scipy.spatial.transform import Rotation

from crowdface.exchange.clusters import Clusters
from crowdface.appearance import Look
from crowdface.atomic import atomic_file
from crowdface.exchange.materials import eye_texture_png, material_for
from crowdface.exchange.topology import Topology
from crowdface.geometry.faceshapes import Shape
from crowdface.geometry.mesh import bounds
from crowdface.geometry.skeleton import Skeleton


class _GlbBuilder:
    """A GLB's buffer views and accessors; the binary chunk in memory, or (with `spill`, a
    binary file) moved there whenever it passes SPILL_BYTES, so a gallery of any size holds
    at most that much of it in memory."""

    def __init__(self, spill=None):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []
        self.spill = spill
        self.spilled = 0  # bytes already moved to `spill`

    @property
    def size(self) -> int:
        return self.spilled + len(self.blob)

    def _append(self, data: bytes) -> int:
        """Append 4-byte aligned data; returns its offset in the binary chunk."""
        while len(self.blob) % 4:
            self.blob.append(0)
        offset = self.size
        self.blob.extend(data)
        if self.spill is not None and len(self.blob) >= SPILL_BYTES:
            self.spill.write(self.blob)
            self.spilled += len(self.blob)
            self.blob = bytearray()
        return offset

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None,
            minmax: bool = False, normalized: bool = False) -> int:
        """One accessor over its own buffer view. A VEC3 of 1- or 2-byte components is padded
        to 4 or 8 bytes per vertex, as glTF requires vertex attributes to be 4-byte aligned."""
        width = WIDTH[kind]
        stored = np.ascontiguousarray(array)
        stride = None
        if width == 3 and stored.dtype.itemsize < 4:
            stored = np.ascontiguousarray(np.pad(stored, ((0, 0), (0, 1))))
            stride = 4 * stored.dtype.itemsize
        data = stored.tobytes()
        view = {"buffer": 0, "byteOffset": self._append(data), "byteLength": len(data)}
        if stride:
            view["byteStride"] = stride
        if target:
            view["target"] = target
        self.views.append(view)
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": int(array.shape[0]), "type": kind}
        if normalized:
            acc["normalized"] = True
        if minmax:
            cast = int if np.issubdtype(array.dtype, np.integer) else float
            lo, hi = bounds(array)
            acc["min"], acc["max"] = [cast(v) for v in lo], [cast(v) for v in hi]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def view(self, data: bytes) -> int:
        """A buffer view of raw bytes (an image, a sparse accessor's part), 4-byte aligned."""
        self.views.append({"buffer": 0, "byteOffset": self._append(data), "byteLength": len(data)})
        return len(self.views) - 1

    def _header(self, gltf: dict) -> bytes:
        """The GLB up to its binary chunk's data (which is `size` bytes, 4-byte aligned)."""
        while len(self.blob) % 4:
            self.blob.append(0)
        gltf["buffers"] = [{"byteLength": self.size}]
        gltf["bufferViews"] = self.views
        gltf["accessors"] = self.accessors
        text = json.dumps(gltf, separators=(",", ":")).encode()
        text += b" " * ((4 - len(text) % 4) % 4)
        total = 12 + 8 + len(text) + 8 + self.size
        return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(text), 0x4E4F534A) + text
                + struct.pack("<II", self.size, 0x004E4942))

    def glb(self, gltf: dict) -> bytes:
        assert self.spill is None, "a spilling builder writes with write_to"
        return self._header(gltf) + bytes(self.blob)

    def write_to(self, gltf: dict, out) -> None:
        """The whole GLB into the binary file `out`, the spilled part copied across in chunks."""
        out.write(self._header(gltf))
        self.spill.flush()
        self.spill.seek(0)
        shutil.copyfileobj(self.spill, out, SPILL_BYTES)
        out.write(self.blob)


FLOAT, UINT32, UINT16, SHORT, BYTE = 5126, 5125, 5123, 5122, 5120
# A spilling builder (the gallery) moves its binary chunk to disk each time it passes 64 MB:
# the memory a gallery holds, whatever the crowd's size.
SPILL_BYTES = 64 * 2**20
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
# A member exported without a look of its own (tests, previews): the 5th of the Monk scale's
# 10 skin tones and the 8th of the 9 iris categories ("brown"); colours, not statistics.
DEFAULT_LOOK = Look(skin="#d7bd96", iris="#5a3a22")



def _member_attributes(builder: _GlbBuilder, topology: Topology, positions_mm: np.ndarray,
                       ground_mm: float) -> dict:
    """POSITION and NORMAL accessors; `positions_mm` covers the whole base mesh, or only the
    topology's kept vertices (as the gallery keeps them)."""
    kept = positions_mm if len(positions_mm) == len(topology.vertices) else positions_mm[topology.vertices]
    normals = topology.vertex_normals(kept)[topology.gl_source].astype(np.float32)
    pos = ((kept[topology.gl_source] - np.array([0.0, ground_mm, 0.0])) / 1000.0).astype(np.float32)
    return {"POSITION": builder.add(pos, FLOAT, "VEC3", ARRAY_BUFFER, minmax=True),
            "NORMAL": builder.add(normals, FLOAT, "VEC3", ARRAY_BUFFER)}


def member_glb(topology: Topology, positions_mm: np.ndarray, name: str, ground_mm: float,
               skeleton: Skeleton | None = None, shapes: Sequence[Shape] = (), look: Look = DEFAULT_LOOK, *,
               globe_radius_mm: float) -> bytes:
    """One member; the base mesh's floor (its lowest point, `ground_mm`) lands on y = 0.

    Each part (skin, eyes, lashes, teeth, tongue) is a primitive with its own material, the
    parts sharing one vertex buffer. With a skeleton, the mesh is skinned to it: the rig
    refitted to this member's mesh (`positions_mm` over the whole base mesh), its rest pose
    the mesh itself. `shapes` become morph targets (sparse, positions only, metres), named in
    mesh.extras.targetNames, each target's facts in its accessor's extras."""
    b = _GlbBuilder()
    attrs = _member_attributes(b, topology, positions_mm, ground_mm)
    attrs["TEXCOORD_0"] = b.add(topology.gl_uv, FLOAT, "VEC2", ARRAY_BUFFER)
    gltf = {"asset": {"version": "2.0", "generator": "crowdface"},
            "extras": {"units": "metres", "up": "Y", "ground": "y = 0 is the base mesh's floor",
                       "look": {"skin_srgb": look.skin, "iris_srgb": look.iris}},
            "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"name": name, "mesh": 0}]}
    if skeleton is not None:
        _add_skin(b, gltf, attrs, topology, positions_mm, ground_mm, skeleton)
    targets = _add_targets(b, topology, shapes)
    gltf["materials"], textures = _part_materials(b, gltf, topology, [look], globe_radius_mm)
    mesh = {"name": name, "primitives": []}
    for part, indices in topology.gl_parts:
        prim = {"attributes": attrs, "indices": _add_indices(b, topology, indices),
                "material": textures[(part, look)]}
        if targets:
            prim["targets"] = targets
        mesh["primitives"].append(prim)
    if shapes:
        mesh["weights"] = [0.0] * len(shapes)
        mesh["extras"] = {"targetNames": [s.name for s in shapes]}
    gltf["meshes"] = [mesh]
    return b.glb(gltf)


def _part_materials(b: _GlbBuilder, gltf: dict, topology: Topology, looks: Sequence[Look],
                    globe_radius_mm: float) -> tuple[list[dict], dict]:
    """The materials the looks need (the gallery shares them between members): one skin per
    skin tone, one eye per iris colour (its generated texture embedded once), one each for
    the other parts; returns (materials, (part, look) -> material index)."""
    materials, by_colour, index = [], {}, {}
    several = len(set(looks)) > 1
    for look in dict.fromkeys(looks):
        for part, _indices in topology.gl_parts:
            colour = look.skin if part == "skin" else look.iris if part == "eye" else None
            if (part, colour) not in by_colour:
                texture = None
                if part == "eye":
                    texture = _add_texture(b, gltf, eye_texture_png(look.iris, globe_radius_mm))
                material = material_for(part, look, texture)
                if several and colour:
                    material["name"] += f"_{colour[1:]}"
                by_colour[(part, colour)] = len(materials)
                materials.append(material)
            index[(part, look)] = by_colour[(part, colour)]
    return materials, index


def _add_texture(b: _GlbBuilder, gltf: dict, png: bytes) -> int:
    gltf.setdefault("images", []).append({"bufferView": b.view(png), "mimeType": "image/png"})
    # Linear filtering with mipmaps, clamped: the texture's border is the back of the globe.
    gltf.setdefault("samplers", [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}])
    gltf.setdefault("textures", []).append({"source": len(gltf["images"]) - 1, "sampler": 0})
    return len(gltf["textures"]) - 1


def _add_targets(b: _GlbBuilder, topology: Topology, shapes: Sequence[Shape]) -> list[dict]:
    """Sparse POSITION morph targets (metres) over the glTF vertices: only the moved ones stored."""
    base_of_gl = topology.vertices[topology.gl_source]
    n_base = int(topology.vertices.max()) + 1
    count = len(base_of_gl)
    index_type = UINT16 if count <= np.iinfo(np.uint16).max else UINT32
    out = []
    for shape in shapes:
        dense = np.zeros((max(n_base, int(shape.vertices.max(initial=0)) + 1), 3), np.float32)
        dense[shape.vertices] = shape.offsets
        offsets = dense[base_of_gl] / 1000.0
        rows = np.where(np.any(offsets != 0, axis=1))[0]
        if len(rows) == 0:  # a sparse accessor needs one entry; a zero changes nothing
            rows = np.array([0])
        values = offsets[rows].astype(np.float32)
        lo, hi = bounds(values)
        if len(rows) < count:  # the vertices left out are at zero
            lo, hi = np.minimum(lo, 0), np.maximum(hi, 0)
        accessor = {"componentType": FLOAT, "count": count, "type": "VEC3",
                    "min": [float(v) for v in lo], "max": [float(v) for v in hi],
                    "sparse": {"count": int(len(rows)),
                               "indices": {"bufferView": b.view(rows.astype(np.uint16 if index_type == UINT16
                                                                           else np.uint32).tobytes()),
                                           "componentType": index_type},
                               "values": {"bufferView": b.view(values.tobytes())}},
                    "name": shape.name}
        if shape.extras:
            accessor["extras"] = shape.extras
        b.accessors.append(accessor)
        out.append({"POSITION": len(b.accessors) - 1})
    return out


def _add_indices(b: _GlbBuilder, topology: Topology, indices: np.ndarray) -> int:
    """Triangle indices, 16-bit where every vertex fits (MakeHuman's whole body has 15,300 glTF
    vertices): half the index bytes, and the widest-supported type."""
    if len(topology.gl_source) <= np.iinfo(np.uint16).max:
        return b.add(indices.astype(np.uint16), UINT16, "SCALAR", ELEMENT_ARRAY_BUFFER)
    return b.add(indices.astype(np.uint32), UINT32, "SCALAR", ELEMENT_ARRAY_BUFFER)


def _add_skin(b: _GlbBuilder, gltf: dict, attrs: dict, topology: Topology, positions_mm: np.ndarray,
              ground_mm: float, skeleton: Skeleton) -> None:
    """Joint nodes (parent-relative translation and rotation, metres), JOINTS_0/WEIGHTS_0 and
    inverse bind matrices: the skinned rest pose is the static mesh."""
    frames = skeleton.rest_frames(positions_mm)
    frames[:, :3, 3] = (frames[:, :3, 3] - np.array([0.0, ground_mm, 0.0])) / 1000.0
    first = len(gltf["nodes"])
    roots = []
    for j, (bone, parent) in enumerate(zip(skeleton.bones, skeleton.parents)):
        local = frames[j] if parent < 0 else np.linalg.inv(frames[parent]) @ frames[j]
        node = {"name": bone, "translation": [float(v) for v in local[:3, 3]],
                "rotation": [float(v) for v in Rotation.from_matrix(local[:3, :3]).as_quat()]}
        children = [first + int(k) for k in np.where(skeleton.parents == j)[0]]
        if children:
            node["children"] = children
        gltf["nodes"].append(node)
        if parent < 0:
            roots.append(first + j)
    source = topology.vertices[topology.gl_source]
    attrs["JOINTS_0"] = b.add(skeleton.joints[source], UINT16, "VEC4", ARRAY_BUFFER)
    attrs["WEIGHTS_0"] = b.add(skeleton.weights[source], FLOAT, "VEC4", ARRAY_BUFFER)
    # glTF matrices are column-major: the transpose's rows are the columns.
    ibm = np.linalg.inv(frames).transpose(0, 2, 1).reshape(len(frames), 16)
    ibm[:, [3, 7, 11]] = 0.0  # exactly affine, as the validator requires
    ibm[:, 15] = 1.0
    gltf["skins"] = [{"name": skeleton.name, "joints": list(range(first, first + len(frames))),
                      "inverseBindMatrices": b.add(ibm.astype(np.float32), FLOAT, "MAT4"),
                      "skeleton": roots[0]}]
    gltf["nodes"][0]["skin"] = 0
    gltf["scenes"][0]["nodes"] += roots
    gltf["extras"]["rig"] = (f"MakeHuman's CC0 '{skeleton.name}' rig (MPFB2, anny wheel), refitted to this member; "
                             "bone frames as Blender builds them, Y up")


def _quantized_attributes(builder: _GlbBuilder, topology: Topology, positions_mm: np.ndarray,
                          ground_mm: float) -> tuple[dict, list[float], float]:
    """KHR_mesh_quantization: positions as normalised int16 around the bust's centre (the
    node's translation and uniform scale undo it; 5 um steps), normals as normalised int8.
    A third of the float32 size, which matters for a gallery of thousands."""
    kept = positions_mm if len(positions_mm) == len(topology.vertices) else positions_mm[topology.vertices]
    normals = topology.vertex_normals(kept)[topology.gl_source]
    pos = (kept[topology.gl_source] - np.array([0.0, ground_mm, 0.0])) / 1000.0
    lo, hi = bounds(pos)
    centre = (lo + hi) / 2
    scale = float((hi - lo).max() / 2) or 1.0
    q = np.round((pos - centre) / scale * 32767).astype(np.int16)
    n = np.round(normals * 127).astype(np.int8)
    attrs = {"POSITION": builder.add(q, SHORT, "VEC3", ARRAY_BUFFER, minmax=True, normalized=True),
             "NORMAL": builder.add(n, BYTE, "VEC3", ARRAY_BUFFER, normalized=True)}
    return attrs, [float(c) for c in centre], scale


GALLERY_ENCODINGS = ("plain", "quantized")
# Plain by default: float32 positions and normals open everywhere (Godot's importer refused
# KHR_mesh_quantization until recently, trimesh misreads it); quantised is a third of the
# size, for galleries of thousands in engines that read it (three.js, Blender, Unity's glTFast).
DEFAULT_GALLERY_ENCODING = "plain"


def bust_centre_m(positions_mm: np.ndarray, ground_mm: float) -> np.ndarray:
    """(3,) m: the mean of a bust's vertices (mm, over its topology's kept vertices, as every
    level of detail keeps them), above the floor: where a clustered gallery puts the centre of
    the bust it shows in the member's place. Export workers take it for the members whose
    busts the gallery does not store, so only the stored busts travel to the gallery's writer."""
    return (positions_mm.mean(axis=0) - np.array([0.0, ground_mm, 0.0])) / 1000.0


class GalleryWriter:
    """The gallery GLB, one member at a time (`add`), then `finish`: its busts' vertex data
    goes to a temporary file as it comes, so memory stays bounded whatever the crowd's size.

    Every member on a grid (rows of busts at their standing height) sharing one index buffer
    per part and one UV buffer; each member's parts take its look's materials (`looks`: every
    look the crowd has, so the materials are known before the first bust). With `clusters`
    (exchange.clusters), only each cluster's representative is stored, as one mesh instanced
    (EXT_mesh_gpu_instancing) at the grid places of all its members, each bust's centre where
    the member's own would be."""

    def __init__(self, topology: Topology, count: int, ground_mm: float, *, looks: Sequence[Look],
                 globe_radius_mm: float, encoding: str = DEFAULT_GALLERY_ENCODING, spacing_m: float = 0.35,
                 spill_dir=None, clusters: Clusters | None = None):
        if encoding not in GALLERY_ENCODINGS:
            raise ValueError(f"gallery encoding must be one of {GALLERY_ENCODINGS}, got {encoding!r}")
        self.topology, self.ground_mm, self.encoding, self.spacing_m = topology, ground_mm, encoding, spacing_m
        self.columns = max(1, math.ceil(math.sqrt(count)))
        self.builder = _GlbBuilder(tempfile.TemporaryFile(dir=spill_dir) if spill_dir is not None else None)
        self.gltf = {"asset": {"version": "2.0", "generator": "crowdface"},
                     "extras": {"units": "metres", "up": "Y", "encoding": encoding}, "scene": 0}
        b = self.builder
        self.uv = b.add(topology.gl_uv, FLOAT, "VEC2", ARRAY_BUFFER)
        self.part_indices = [(part, _add_indices(b, topology, indices)) for part, indices in topology.gl_parts]
        self.gltf["materials"], self.material = _part_materials(b, self.gltf, topology, list(dict.fromkeys(looks)),
                                                                globe_radius_mm)
        self.nodes: list[dict] = []
        self.meshes: list[dict] = []
        self.clusters = clusters
        self.names: list[str] = []
        self.centres = np.zeros((count, 3))  # m: each bust's centre above the floor (clustered)
        self.shared: dict[int, tuple[int, list[float], float]] = {}  # cluster -> (mesh, its centre, scale)

    def stores(self, k: int) -> bool:
        """Whether member k's own bust goes into the file (with clusters: its representatives'
        only); the others need only their bust's centre (`add`)."""
        return self.clusters is None or int(self.clusters.representatives[self.clusters.of_member[k]]) == k

    def add(self, name: str, positions_mm: np.ndarray | None, look: Look, centre_m: np.ndarray | None = None) -> None:
        """The next member's bust (mm, the gallery topology's vertices), or with clusters, for a
        member whose bust the file does not store (`stores`), its centre (`bust_centre_m`) alone."""
        if self.clusters is not None:
            self._add_clustered(name, positions_mm, look, centre_m)
            return
        k = len(self.meshes)
        centre, scale = self._add_mesh(name, positions_mm, look)
        row, col = divmod(k, self.columns)
        node = {"name": name, "mesh": k,
                "translation": [col * self.spacing_m + centre[0], centre[1], -row * self.spacing_m + centre[2]],
                "extras": {"member": name}}
        if self.encoding == "quantized":
            node["scale"] = [scale, scale, scale]
        self.nodes.append(node)

    def _add_mesh(self, name: str, positions_mm: np.ndarray, look: Look) -> tuple[list[float], float]:
        """One bust's mesh; its quantisation's centre (m) and scale (plain: none)."""
        b = self.builder
        if self.encoding == "quantized":
            attrs, centre, scale = _quantized_attributes(b, self.topology, positions_mm, self.ground_mm)
        else:
            attrs, centre, scale = _member_attributes(b, self.topology, positions_mm, self.ground_mm), [0.0] * 3, 1.0
        attrs["TEXCOORD_0"] = self.uv
        self.meshes.append({"name": name, "primitives": [{"attributes": attrs, "indices": indices,
                                                           "material": self.material[(part, look)]}
                                                          for part, indices in self.part_indices]})
        return centre, scale

    def _add_clustered(self, name: str, positions_mm: np.ndarray | None, look: Look, centre_m: np.ndarray | None) -> None:
        k = len(self.names)
        if positions_mm is None and (centre_m is None or self.stores(k)):
            raise ValueError(f"gallery member {k} ({name}): its bust is stored, so its positions are needed")
        self.names.append(name)
        if positions_mm is not None and len(positions_mm) != len(self.topology.vertices):
            positions_mm = positions_mm[self.topology.vertices]  # the whole base mesh's, as _add_mesh takes too
        self.centres[k] = bust_centre_m(positions_mm, self.ground_mm) if centre_m is None else centre_m
        cluster = int(self.clusters.of_member[k])
        if self.stores(k):
            centre, scale = self._add_mesh(f"cluster_{cluster:04d} ({name})", positions_mm, look)
            self.shared[cluster] = (len(self.meshes) - 1, centre, scale)

    def _instanced_nodes(self) -> list[dict]:
        """One node per cluster: its representative's mesh at every member's grid place (in the
        node's frame: the quantised mesh's centre and scale are the node's)."""
        members = np.arange(len(self.names))
        rows, cols = np.divmod(members, self.columns)
        cells = np.stack([cols * self.spacing_m, np.zeros(len(members)), -rows * self.spacing_m], axis=1)
        nodes = []
        of_member = self.clusters.of_member[:len(self.names)]
        order = np.argsort(of_member, kind="stable")  # members by cluster, in member order within each
        bounds = np.searchsorted(of_member[order], np.arange(len(self.clusters) + 1))
        for cluster, representative in enumerate(self.clusters.representatives):
            mesh, centre, scale = self.shared[cluster]
            mine = order[bounds[cluster]:bounds[cluster + 1]]
            places = (cells[mine] + self.centres[mine] - self.centres[representative]) / scale
            node = {"name": f"cluster_{cluster:04d}", "mesh": mesh,
                    "extensions": {"EXT_mesh_gpu_instancing": {"attributes": {
                        "TRANSLATION": self.builder.add(places.astype(np.float32), FLOAT, "VEC3")}}},
                    "extras": {"members": [self.names[i] for i in mine], "representative": self.names[representative]}}
            if self.encoding == "quantized":
                node["translation"], node["scale"] = list(centre), [scale, scale, scale]
            nodes.append(node)
        return nodes

    def _document(self) -> dict:
        gltf = dict(self.gltf)
        extensions = ["KHR_mesh_quantization"] if self.encoding == "quantized" else []
        nodes = self.nodes
        if self.clusters is not None:
            extensions.append("EXT_mesh_gpu_instancing")  # required: without it a loader shows one bust per cluster
            nodes = self._instanced_nodes()
            gltf["extras"] = {**gltf["extras"], "clustered": {
                "members": len(self.names), "clusters": len(self.clusters),
                "rule": "members grouped by sex and skin tone, then k-means on their landmarks' leading principal "
                        "components; each cluster shows its representative (the member nearest its centre) at "
                        "every member's place (node extras: members, in instance order)"}}
        if extensions:
            gltf["extensionsUsed"] = gltf["extensionsRequired"] = extensions
        gltf.update({"scenes": [{"nodes": list(range(len(nodes)))}], "nodes": nodes, "meshes": self.meshes})
        return gltf

    def finish(self, path) -> None:
        """Write the GLB to `path` atomically (a spilling writer: one made with `spill_dir`)."""
        with atomic_file(path) as tmp, open(tmp, "wb") as out:
            self.builder.write_to(self._document(), out)
        self.builder.spill.close()

    def glb(self) -> bytes:
        """The GLB in memory (a writer made without `spill_dir`)."""
        return self.builder.glb(self._document())


def gallery_glb(topology: Topology, members: Sequence[tuple[str, np.ndarray]], ground_mm: float, *,
                looks: Sequence[Look] | None = None, globe_radius_mm: float, encoding: str = DEFAULT_GALLERY_ENCODING,
                spacing_m: float = 0.35) -> bytes:
    """The gallery of `members` ((id, bust positions mm) each) in memory: see GalleryWriter."""
    looks = list(looks) if looks is not None else [DEFAULT_LOOK] * len(members)
    writer = GalleryWriter(topology, len(members), ground_mm, looks=looks, globe_radius_mm=globe_radius_mm,
                           encoding=encoding, spacing_m=spacing_m)
    for (name, positions_mm), look in zip(members, looks):
        writer.add(name, positions_mm, look)
    return writer.glb()


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(glTF JSON, binary chunk) of a GLB; for tests and re-measuring exports."""
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67 or version != 2 or total != len(data):
        raise ValueError("not a glTF 2.0 binary")
    jlen, _ = struct.unpack_from("<II", data, 12)
    gltf = json.loads(data[20:20 + jlen])
    blen, _ = struct.unpack_from("<II", data, 20 + jlen)
    return gltf, data[28 + jlen:28 + jlen + blen]


def glb_accessor(gltf: dict, blob: bytes, index: int) -> np.ndarray:
    """An accessor's values; normalised integers come back as floats in [-1, 1]."""
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = {FLOAT: np.float32, UINT32: np.uint32, UINT16: np.uint16, SHORT: np.int16,
             BYTE: np.int8}[acc["componentType"]]
    width = WIDTH[acc["type"]]
    per_vertex = view.get("byteStride", width * np.dtype(dtype).itemsize) // np.dtype(dtype).itemsize
    arr = np.frombuffer(blob, dtype=dtype, count=acc["count"] * per_vertex, offset=view["byteOffset"])
    arr = arr.reshape(acc["count"], per_vertex)[:, :width]
    if acc.get("normalized"):
        arr = np.maximum(arr / float(np.iinfo(dtype).max), -1.0)
    return arr if width > 1 else arr[:, 0]
