"""OpenUSD (usd-core): one binary layer per member and one crowd layer that references them.

A member's layer, `<id>.usdc`, holds the same character as its GLB, in USD's own terms:

- units and axes: metresPerUnit 1, upAxis Y, the base mesh's floor on y = 0 (the GLB's frame);
- /<id> is a SkelRoot (the default prim) holding the Skeleton (MakeHuman's rig refitted to
  the member: bind transforms the joints' world frames, rest transforms their local ones)
  and one Mesh of the base's own polygons (quads stay quads), with faceVarying UVs (`st`),
  vertex normals, per-part GeomSubsets bound to UsdPreviewSurface materials (the eye's iris
  texture is the PNG the OBJ export writes beside it), joint influences (4 per vertex) and
  the morph targets as UsdSkelBlendShapes (sparse offsets, metres) named as in the GLB;
- a SkelAnimation at rest with every blend shape at weight 0, bound to the skeleton, so a
  tool that plays animations finds the blend shapes' channels and the rest pose.

`crowd.usda` places every member on the gallery's grid by referencing its layer: members are
referenced, never copied, so editing one member's file changes it in the crowd.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from crowdface.appearance import Look, srgb_to_linear
from crowdface.atomic import atomic_file
from crowdface.exchange.materials import part_colour
from crowdface.exchange.topology import Topology
from crowdface.geometry.faceshapes import Shape
from crowdface.geometry.mesh import bounds
from crowdface.geometry.skeleton import Skeleton

USD_SPACING_M = 1.0  # the crowd layer's grid: a metre apart, the arms' span of the base mesh


def _pxr():
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt  # only USD exports need usd-core
    return Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt


def joint_paths(skeleton: Skeleton) -> list[str]:
    """UsdSkel joint tokens: each bone's path from its root ("pelvis/spine_01/..."), each name
    made a valid path element (MakeHuman's "clavicle.R" becomes "clavicle_R"; `jointNames`
    keeps the rig's own names)."""
    paths: list[str] = []
    for bone, parent in zip(skeleton.bones, skeleton.parents):
        element = _prim_name(bone)
        paths.append(element if parent < 0 else f"{paths[parent]}/{element}")
    return paths


def write_member_usd(path: Path, topology: Topology, positions_mm: np.ndarray, name: str, ground_mm: float,
                     skeleton: Skeleton | None, shapes: list[Shape], look: Look, eye_texture: str) -> None:
    """One member's layer at `path` (.usdc), written whole to a temporary name, then moved."""
    with atomic_file(path) as tmp:
        _member_stage(tmp, topology, positions_mm, name, ground_mm, skeleton, shapes, look, eye_texture)


def _member_stage(tmp: Path, topology: Topology, positions_mm: np.ndarray, name: str, ground_mm: float,
                  skeleton: Skeleton | None, shapes: list[Shape], look: Look, eye_texture: str) -> None:
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    stage = Usd.Stage.CreateNew(str(tmp))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    prim_name = _prim_name(name)
    root = UsdSkel.Root.Define(stage, f"/{prim_name}")
    stage.SetDefaultPrim(root.GetPrim())
    root.GetPrim().SetCustomDataByKey("crowdface", {"units": "metres", "up": "Y",
                                                    "ground": "y = 0 is the base mesh's floor"})
    kept = positions_mm[topology.vertices]
    points = (kept - np.array([0.0, ground_mm, 0.0])) / 1000.0
    mesh = UsdGeom.Mesh.Define(stage, f"/{prim_name}/Body")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in topology.faces]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(np.concatenate(topology.faces).astype(int).tolist()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(topology.vertex_normals(kept).astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*corner) for corner in bounds(points)]))
    # faceVarying st needs a UV on every corner: a mesh with polygons lacking UVs gets none.
    if all(len(t) == len(f) for f, t in zip(topology.faces, topology.face_uvs)):
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                      UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(topology.uvs.astype(np.float32)))
        st.SetIndices(Vt.IntArray(np.concatenate(topology.face_uvs).astype(int).tolist()))
    _bind_parts(stage, mesh, topology, look, eye_texture, prim_name)
    if skeleton is not None:
        _add_skeleton(stage, mesh, topology, positions_mm, ground_mm, skeleton, shapes, prim_name)
    elif shapes:
        _add_blend_shapes(stage, mesh, topology, shapes, prim_name, None)
    stage.GetRootLayer().Save()


def _prim_name(name: str) -> str:
    """A valid prim name for a member id (letters, digits and _; not starting with a digit)."""
    clean = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return clean if clean and not clean[0].isdigit() else f"m_{clean}"


def _bind_parts(stage, mesh, topology: Topology, look: Look, eye_texture: str, prim_name: str) -> None:
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    for part, start, stop in topology.part_faces:
        subset = UsdGeom.Subset.Define(stage, mesh.GetPath().AppendChild(part))
        subset.CreateElementTypeAttr(UsdGeom.Tokens.face)
        subset.CreateFamilyNameAttr(UsdShade.Tokens.materialBind)
        subset.CreateIndicesAttr(Vt.IntArray(list(range(start, stop))))
        material = _material(stage, f"/{prim_name}/Looks/crowdface_{part}", part, look, eye_texture)
        UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(material)
    UsdGeom.Subset.SetFamilyType(mesh, UsdShade.Tokens.materialBind, UsdGeom.Tokens.partition)


def _material(stage, path: str, part: str, look: Look, eye_texture: str):
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    hex_colour, roughness = part_colour(part, look)
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(roughness)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    diffuse = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if part == "eye":
        reader = UsdShade.Shader.Define(stage, f"{path}/st")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        texture = UsdShade.Shader.Define(stage, f"{path}/Iris")
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(eye_texture))
        texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        diffuse.ConnectToSource(texture.ConnectableAPI(), "rgb")
        material.GetPrim().SetCustomDataByKey("iris_srgb", look.iris)
    else:
        diffuse.Set(Gf.Vec3f(*srgb_to_linear(hex_colour)))
        material.GetPrim().SetCustomDataByKey("srgb", hex_colour)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def _add_skeleton(stage, mesh, topology: Topology, positions_mm: np.ndarray, ground_mm: float,
                  skeleton: Skeleton, shapes: list[Shape], prim_name: str) -> None:
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    frames = skeleton.rest_frames(positions_mm)
    frames[:, :3, 3] = (frames[:, :3, 3] - np.array([0.0, ground_mm, 0.0])) / 1000.0
    local = np.array([frames[j] if p < 0 else np.linalg.inv(frames[p]) @ frames[j]
                      for j, p in enumerate(skeleton.parents)])
    # Gf matrices act on row vectors: the transpose of the column-vector frames.
    as_usd = lambda m: Vt.Matrix4dArray([Gf.Matrix4d(*map(float, f.T.ravel())) for f in m])  # noqa: E731
    skel = UsdSkel.Skeleton.Define(stage, f"/{prim_name}/Skeleton")
    skel.CreateJointsAttr(Vt.TokenArray(joint_paths(skeleton)))
    skel.CreateJointNamesAttr(Vt.TokenArray(list(skeleton.bones)))
    skel.CreateBindTransformsAttr(as_usd(frames))
    skel.CreateRestTransformsAttr(as_usd(local))
    skel.GetPrim().SetCustomDataByKey("rig", f"MakeHuman's CC0 '{skeleton.name}' rig (MPFB2), refitted")
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    source = topology.vertices
    binding.CreateJointIndicesPrimvar(False, skeleton.joints.shape[1]).Set(
        Vt.IntArray(skeleton.joints[source].astype(int).ravel().tolist()))
    binding.CreateJointWeightsPrimvar(False, skeleton.weights.shape[1]).Set(
        Vt.FloatArray(skeleton.weights[source].astype(float).ravel().tolist()))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    animation = UsdSkel.Animation.Define(stage, f"/{prim_name}/Skeleton/Rest")
    animation.CreateJointsAttr(Vt.TokenArray(joint_paths(skeleton)))
    translations, rotations = local[:, :3, 3], local[:, :3, :3]
    animation.CreateTranslationsAttr(Vt.Vec3fArray.FromNumpy(translations.astype(np.float32)))
    animation.CreateRotationsAttr(Vt.QuatfArray([_quat(Gf, r) for r in rotations]))
    animation.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(local)))
    names = _add_blend_shapes(stage, mesh, topology, shapes, prim_name, binding)
    if names:
        animation.CreateBlendShapesAttr(Vt.TokenArray(names))
        animation.CreateBlendShapeWeightsAttr(Vt.FloatArray([0.0] * len(names)))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([animation.GetPath()])


def _quat(Gf, rotation: np.ndarray):
    q = Gf.Matrix3d(*map(float, rotation.T.ravel())).ExtractRotation().GetQuat()
    return Gf.Quatf(q.GetReal(), Gf.Vec3f(q.GetImaginary()))


def _add_blend_shapes(stage, mesh, topology: Topology, shapes: list[Shape], prim_name: str, binding) -> list[str]:
    """UsdSkelBlendShapes under the mesh, offsets in metres over the mesh's own vertices."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    if not shapes:
        return []
    binding = binding or UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    local = np.full(int(max(topology.vertices.max(), max(s.vertices.max(initial=0) for s in shapes))) + 1, -1)
    local[topology.vertices] = np.arange(len(topology.vertices))
    names, targets = [], []
    for shape in shapes:
        ids = local[shape.vertices]
        keep = ids >= 0
        token = _prim_name(shape.name)
        blend = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild(token))
        blend.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy((shape.offsets[keep] / 1000.0).astype(np.float32)))
        blend.CreatePointIndicesAttr(Vt.IntArray(ids[keep].astype(int).tolist()))
        if shape.extras:
            blend.GetPrim().SetCustomDataByKey("crowdface", {k: v for k, v in shape.extras.items()})
        names.append(token)
        targets.append(blend.GetPath())
    binding.CreateBlendShapesAttr(Vt.TokenArray(names))
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    return names


def write_crowd_usd(path: Path, members: list[tuple[str, str]]) -> None:
    """`crowd.usda`: every member's layer (relative path) referenced on a grid, metres, Y up."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    with atomic_file(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        _crowd_stage(stage, members)
        stage.GetRootLayer().Save()


def _crowd_stage(stage, members: list[tuple[str, str]]) -> None:
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    crowd = UsdGeom.Xform.Define(stage, "/Crowd")
    stage.SetDefaultPrim(crowd.GetPrim())
    columns = max(1, math.ceil(math.sqrt(len(members))))
    for k, (name, layer) in enumerate(members):
        row, col = divmod(k, columns)
        # Typeless here, so the referenced layer's SkelRoot stays the member's type.
        prim = stage.DefinePrim(f"/Crowd/{_prim_name(name)}")
        prim.GetReferences().AddReference(layer)
        UsdGeom.Xformable(prim).AddTranslateOp().Set(Gf.Vec3d(col * USD_SPACING_M, 0.0, -row * USD_SPACING_M))
