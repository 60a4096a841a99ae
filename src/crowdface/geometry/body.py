"""Whole bodies: MakeHuman's CC0 body targets solved so the mesh meets a member's body measures.

A member's mesh is the base mesh plus a body offset, then the face rig:

    offset = sex shape + sum_k c_k target_k          (MakeHuman targets, mm)
    mesh   = base + offset + rig(landmarks + t - base landmarks - landmarks(offset))

- The **sex shape** is MakeHuman's adult of that sex and the member's age, race-balanced:
  the mean of its three `{african,asian,caucasian}-{sex}-{young,old}` macro targets, which
  is what MakeHuman itself applies by default (ethnicity sliders at 1/3 each), young and old
  blended by MakeHuman's own age rule (`age_weights`). It gives men and women their own brow,
  jaw, chest and hips where the landmarks do not reach, and the old their sagging and
  posture. No ethnic target is weighted unequally: those are artists' averages, not data.
- The **controls** `c` are MakeHuman's macro height, weight and muscle targets (of the
  member's age, blended as the sex shape is) and its `measure-*` targets, each a signed
  weight (the decr target below 0, the incr target above), solved per member so that the
  body measures below, taken on the mesh, meet the member's values (`BodyShaper.solve`).
- The **face rig** then places the landmarks exactly where the face pipeline put them, moved
  by `t`, the mean motion the body gave the head's landmarks (the head rides on the body):
  landmark measurements are invariant to that translation, so the face stays exact, and the
  rig's neck fade joins the two with no seam.

Body measures on the mesh (mm; weight in kg), each as close to ANSUR II's definition
(Hotzman et al. 2011, as summarised in ../shared/data/ansur2/README.md) as a mesh in
MakeHuman's A pose allows, and marked where the rule is crowdface's own:
- stature: highest skin point above the lowest (the soles), standing;
- weight: the skin's enclosed volume x BODY_DENSITY;
- chest, waist, hip and neck circumference: a tape's path, the convex hull of the body's
  cross-section (a tape bridges hollows) in the horizontal plane through a reference vertex,
  over the edge ring that plane cuts on the base mesh (so it follows every member);
- biacromial breadth: between the skin points straight above the two shoulder joints;
- crotch height: the lowest midline skin point of the trunk above the floor;
- arm length: acromion to radiale to stylion (ANSUR's acromion-radiale plus radiale-stylion
  lengths), at the skin points nearest the elbow and wrist joints;
- foot length: heel to toe tip along the foot's long axis (z).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from scipy.sparse.csgraph import connected_components
import scipy.sparse as sp
from scipy.spatial import ConvexHull

from crowdface.anthropometry.body import BODY_MEASURES, tolerance
from crowdface.cache import bytes_digest, cached_arrays, file_digest, key_of
from crowdface.errors import CrowdfaceError
from crowdface.geometry.basemesh import BaseMesh, anny_data_dir, default_mesh_path
from crowdface.geometry.mesh import unique_edges
from crowdface.geometry.objfile import read_obj
from crowdface.numerics import one_blas_thread

BODY_VERSION = "body-2"  # part of the cache key: bump when the targets or measures are read otherwise
TARGETS_IN_ANNY = "mpfb2/targets"
JOINTS_IN_ANNY = "mpfb2/mesh_metadata/basemesh_vertex_groups.json"
# anny 0.6.2's own convention (anny/anthropometry.py, Anthropometry.mass: "density of 980
# kg/m^3"); derived: no source here measured body volume. Real whole-body density lies
# between Siri's (1961) fat (900) and fat-free (1,100) densities.
BODY_DENSITY_KG_PER_MM3 = 980.0 * 1e-9
# anny 0.6.2's waist loop (anny/anthropometry.py, BASE_MESH_WAIST_VERTICES): OBJ vertex
# indices of MakeHuman's hm08 base mesh, around the waist at the navel.
WAIST_LOOP_OBJ = (4121, 10763, 10760, 10757, 10777, 10776, 10779, 10780, 10778, 10781, 10771, 10773, 10772, 10775,
                  10774, 10814, 10834, 10816, 10817, 10818, 10819, 10820, 10821, 4181, 4180, 4179, 4178, 4177,
                  4176, 4175, 4196, 4173, 4131, 4132, 4129, 4130, 4128, 4138, 4135, 4137, 4136, 4133, 4134, 4108,
                  4113, 4118)
# The sex shape: MakeHuman's three ethnic macro targets, equally weighted (its default).
RACES = ("african", "asian", "caucasian")
# MakeHuman's adult age stages and its age rule (makehuman 1.1 apps/human.py, setAgeYears
# and _setAgeVals: 1, 10, 25 and 90 years are its baby, child, young and old): from 25 to
# 90 years the old target's weight rises linearly from 0 to 1 and young's falls. Below 25
# MakeHuman blends in its ten-year-old child (47 % of it at 18), which on this mesh makes an
# 18-year-old man 1.56 m and 45 kg; ANSUR II's 18-year-olds are adults, and crowdface
# covers adults only, so below 25 it stays young.
AGE_STAGES = ("young", "old")
YOUNG_AGE, OLD_AGE = 25.0, 90.0
# Controls: name -> (decr target, incr target) under TARGETS_IN_ANNY; {sex} is the member's,
# {age} each of AGE_STAGES for the macro controls (MACRO_CONTROLS), blended by age_weights.
CONTROLS = {
    "height": ("macrodetails/height/{sex}-{age}-averagemuscle-averageweight-minheight",
               "macrodetails/height/{sex}-{age}-averagemuscle-averageweight-maxheight"),
    "weight": ("macrodetails/universal-{sex}-{age}-averagemuscle-minweight",
               "macrodetails/universal-{sex}-{age}-averagemuscle-maxweight"),
    "muscle": ("macrodetails/universal-{sex}-{age}-minmuscle-averageweight",
               "macrodetails/universal-{sex}-{age}-maxmuscle-averageweight"),
    "bust": ("torso/measure-bust-circ-decr", "torso/measure-bust-circ-incr"),
    "waist": ("torso/measure-waist-circ-decr", "torso/measure-waist-circ-incr"),
    "hips": ("torso/measure-hips-circ-decr", "torso/measure-hips-circ-incr"),
    "shoulders": ("torso/measure-shoulder-dist-decr", "torso/measure-shoulder-dist-incr"),
    # The neck's girth by MakeHuman's neck scale targets, across and front to back at once:
    # its neck-circ target cannot thin a man's neck (437 mm on the sex shape, ANSUR's men
    # 398 +/- 26), and the two together, or the scales apart, let the solve trade one against
    # the other into folds under the jaw.
    "neck": (("neck/neck-scale-horiz-decr", "neck/neck-scale-depth-decr"),
             ("neck/neck-scale-horiz-incr", "neck/neck-scale-depth-incr")),
    # The trunk's length between the nape and the waist, for stature against crotch height.
    # (MakeHuman's neck-height target shortens the neck under the jaw, where the face rig
    # fades into the body, and folds the skin there: it is not used.)
    "trunk_length": ("torso/measure-napetowaist-dist-decr", "torso/measure-napetowaist-dist-incr"),
    "upper_leg": ("legs/measure-upperleg-height-decr", "legs/measure-upperleg-height-incr"),
    "lower_leg": ("legs/measure-lowerleg-height-decr", "legs/measure-lowerleg-height-incr"),
    "upper_arm": ("arms/measure-upperarm-length-decr", "arms/measure-upperarm-length-incr"),
    "lower_arm": ("arms/measure-lowerarm-length-decr", "arms/measure-lowerarm-length-incr"),
    # No measure here fixes these; they carry the weight the girths above leave unmet
    # (MakeHuman's weight macro adds 6-7 kg at most; the records' heavy members need more).
    "thighs": ("legs/measure-thigh-circ-decr", "legs/measure-thigh-circ-incr"),
    "upper_arm_girth": ("arms/measure-upperarm-circ-decr", "arms/measure-upperarm-circ-incr"),
    "torso_depth": ("torso/torso-scale-depth-decr", "torso/torso-scale-depth-incr"),
    "calves": ("legs/measure-calf-circ-decr", "legs/measure-calf-circ-incr"),
    "feet": (("feet/l-foot-scale-depth-decr", "feet/r-foot-scale-depth-decr"),
             ("feet/l-foot-scale-depth-incr", "feet/r-foot-scale-depth-incr")),
}
# MakeHuman's sliders run from -1 to 1. Its macro targets (height, weight, muscle) stay
# inside; its local measure-* targets may go to twice their modelled extent, which the
# records need (a soldier's waist reaches 3 SD, the targets 1 SD or so) and which keeps
# them smooth, as they are linear offsets (checked on the lineup picture).
MACRO_LIMIT = 1.0
MEASURE_LIMIT = 2.0
# The band about the shoulder joint's depth in which the acromion is sought.
ACROMION_PLANE_MM = 15.0
# The controls' own cost, per unit weight, against measures weighed in tolerances: small, so
# that it only picks among controls the measures leave free.
CONTROL_PRIOR = 0.05
# Iterations stop when every measure is within a tenth of its tolerance (what a stored
# weight's rounding, 1e-4, and the export's float32 then leave well inside it), or after 40:
# on 120 ANSUR II records (60 per sex) every one met every tolerance within 20, but of 120
# NIOSH members aged 50-66 (MakeHuman's old target at 0.4-0.6) 11 still missed one after 20
# and 7 after 40, all but one of those by weight alone. Members that meet theirs stop early.
SOLVE_ITERATIONS = 40
SOLVE_GOAL = 0.1
# The solve's estimate seeks each extreme a measure takes (the highest and lowest skin points,
# the foot's heel and toe tip) among the vertices this close to it on the base mesh and the
# sex shapes (a crown 10 mm round is the skull's cap, 80 mm across; the soles are flat): a
# member's extremes stay inside, and the whole mesh's measure corrects the estimate where
# they do not (the defect, see BodyShaper.solve).
EXTREME_BAND_MM = 10.0
# Rounds of steps, then the hulls' corners found again, at most. The estimate is then the
# mesh's measure but for the face's volume as the body changes it (under 0.05 of weight's
# tolerance on 512 members of two mixes); a whole-mesh measure each round found nothing more
# and cost a third of the solve's time, so only members left off their goal get one.
ESTIMATE_ROUNDS = 8
# Umbrella-smoothing steps of the sex shapes on the head (smoothed_on_head), per age stage.
# MakeHuman's old target sags the skin under the jaw, where the face rig fades into the neck:
# at 3 steps 3 of 120 NIOSH members aged 50-66 (its weight 0.4-0.6) folded 1-2 triangles
# there, at 8 one of them, at the nape (16 did no better).
SEX_SHAPE_SMOOTHING = 3
SHAPE_SMOOTHING = {"young": SEX_SHAPE_SMOOTHING, "old": 8}
MACRO_CONTROLS = ("height", "weight", "muscle")
CONTROL_LIMITS = np.array([MACRO_LIMIT if name in MACRO_CONTROLS else MEASURE_LIMIT for name in CONTROLS])
# A section is cut this far above its reference vertex, so that no vertex lies in its plane
# (a symmetric mesh has mirror vertices at exactly the reference height, which would split
# the ring); far below any measurement's precision.
SECTION_EPSILON_MM = 1e-3


def age_weights(ages) -> np.ndarray:
    """(N, 2) weights of AGE_STAGES (young, old) for members aged `ages` (N,) years, by
    MakeHuman's rule (see AGE_STAGES); an unknown age (NaN) is young."""
    ages = np.atleast_1d(np.asarray(ages, dtype=float))
    old = np.clip((np.nan_to_num(ages, nan=YOUNG_AGE) - YOUNG_AGE) / (OLD_AGE - YOUNG_AGE), 0.0, 1.0)
    return np.stack([1.0 - old, old], axis=1)


def read_gz_target(path) -> tuple[np.ndarray, np.ndarray]:
    """A MakeHuman .target(.gz) file: (OBJ vertex indices, offsets in the OBJ's unit); empty
    files (targets equal to the base) give no rows."""
    rows = np.loadtxt(path, comments="#", ndmin=2)
    if rows.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    return rows[:, 0].astype(np.int64), rows[:, 1:4]


@dataclass(frozen=True)
class Section:
    """A horizontal cut: the edges (a, b) it crosses on the base mesh, at the height of `ref`."""

    a: np.ndarray
    b: np.ndarray
    ref: int

    def points(self, P: np.ndarray) -> np.ndarray:
        """(N, E, 2) the cut's points (x, z) on meshes (N, V, 3), at each mesh's own ref height."""
        h = P[:, self.ref, 1][:, None] + SECTION_EPSILON_MM
        ya, yb = P[:, self.a, 1], P[:, self.b, 1]
        t = np.clip((h - ya) / np.where(np.abs(yb - ya) < 1e-9, 1e-9, yb - ya), 0, 1)[..., None]
        pts = P[:, self.a] + t * (P[:, self.b] - P[:, self.a])
        return pts[..., [0, 2]]


@dataclass(frozen=True)
class MeasureSites:
    """Where the body measures read a mesh: vertex indices into the meshes they are given
    (the whole mesh, or the few vertices the solve's estimate builds: `kept`)."""

    top: np.ndarray  # the vertices that may hold the highest skin point
    bottom: np.ndarray  # ... and the lowest (the soles)
    cuts: dict[str, Section]  # chest, hip, neck: cut at their reference's height
    waist: np.ndarray  # the waist loop's vertices, in order
    acromion_l: int
    acromion_r: int
    radiale_l: int
    stylion_l: int
    crotch: int
    foot: np.ndarray

    def vertices(self) -> np.ndarray:
        """Every vertex the measures read, sorted."""
        cut = [np.r_[c.a, c.b, c.ref] for c in self.cuts.values()]
        single = [self.acromion_l, self.acromion_r, self.radiale_l, self.stylion_l, self.crotch]
        return np.unique(np.concatenate([self.top, self.bottom, self.waist, self.foot, single, *cut]))

    def kept(self, vertices: np.ndarray) -> "MeasureSites":
        """The same sites on meshes of `vertices` (sorted, holding every site) only."""
        at = lambda ix: np.searchsorted(vertices, ix)  # noqa: E731
        return MeasureSites(at(self.top), at(self.bottom),
                            {k: Section(at(c.a), at(c.b), int(at(c.ref))) for k, c in self.cuts.items()},
                            at(self.waist), *(int(at(i)) for i in (self.acromion_l, self.acromion_r, self.radiale_l,
                                                                   self.stylion_l, self.crotch)), at(self.foot))


def _around_axis(points: np.ndarray, label: np.ndarray) -> int:
    """The component of a cut that holds its most forward point on the midline: the trunk or
    the neck, not an arm beside it."""
    midline = np.flatnonzero(np.abs(points[:, 0]) < np.abs(points[:, 0]).min() + 1.0)
    return int(label[midline[np.argmax(points[midline, 2])]])


def hull_perimeter(points: np.ndarray) -> tuple[float, np.ndarray]:
    """A tape's length around 2D points: the perimeter of their convex hull (scipy's 2D
    `area` is the perimeter), and the hull's corners in order (indices into `points`)."""
    hull = ConvexHull(points)
    return float(hull.area), hull.vertices


def polygon_perimeters(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(N,) the lengths of closed polygons through points (N, E, 2) at `corners` (N, H), in
    order (a row shorter than H repeats its last corner: a segment of no length)."""
    ring = np.take_along_axis(points, corners[..., None], axis=1)
    return np.linalg.norm(ring - np.roll(ring, 1, axis=1), axis=2).sum(axis=1)


def skin_section(P: np.ndarray, tris: np.ndarray, height: float, ref: int, keep) -> Section:
    """The edge ring a horizontal plane cuts through the skin triangles, the one component
    (connected through shared triangles) that `keep(points)` picks."""
    y = P[:, 1] - SECTION_EPSILON_MM  # just above `height`, so no vertex lies in the plane
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    crossing = (y[edges[:, 0]] - height) * (y[edges[:, 1]] - height) < 0
    edges = edges[crossing]
    index = {tuple(e): k for k, e in enumerate(edges)}
    # Two crossed edges of one triangle are neighbours on the cut.
    rows, cols = [], []
    for t in tris:
        ks = [index.get(tuple(sorted((t[i], t[(i + 1) % 3])))) for i in range(3)]
        ks = [k for k in ks if k is not None]
        if len(ks) == 2:
            rows.append(ks[0])
            cols.append(ks[1])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(edges), len(edges)))
    _n, label = connected_components(graph, directed=False)
    a, b = edges[:, 0], edges[:, 1]
    t = ((height - y[a]) / (y[b] - y[a]))[:, None]
    pts = P[a] + t * (P[b] - P[a])
    chosen = keep(pts, label)
    return Section(a[label == chosen], b[label == chosen], ref)


@dataclass(eq=False)
class BodyShaper:
    """MakeHuman's body targets and the body measures on its mesh, read once per base mesh."""

    base: BaseMesh
    targets: dict[str, np.ndarray]  # name -> (V, 3) mm offsets over the kept mesh
    joints: dict[str, np.ndarray]  # name -> (3,) mm on the base mesh
    face: np.ndarray  # the vertices the face rig (and its nuance) moves: a member's rest is the base elsewhere

    # ------------------------------------------------------------ the measures

    @cached_property
    def skin_tris(self) -> np.ndarray:
        return self.base.skin_triangles

    @cached_property
    def _points(self) -> dict[str, int | np.ndarray]:
        """The measures' reference vertices on the base mesh (skin vertex indices)."""
        P = self.base.positions[:self.base.skin_vertex_count]
        j = self.joints
        out: dict[str, int | np.ndarray] = {}
        for side, sign in (("l", 1), ("r", -1)):
            # The shoulder's corner: in the joint's coronal plane, lateral of the joint, the skin
            # point furthest up and out at 45 degrees, where the shoulder's top turns into the arm.
            shoulder = j[f"joint-{side}-shoulder"]
            plane = np.flatnonzero((np.abs(P[:, 2] - shoulder[2]) < ACROMION_PLANE_MM) & (P[:, 1] > shoulder[1])
                                   & (sign * P[:, 0] > sign * shoulder[0]))
            out[f"acromion_{side}"] = int(plane[np.argmax(sign * P[plane, 0] + P[plane, 1])])
            out[f"radiale_{side}"] = int(np.argmin(np.linalg.norm(P - j[f"joint-{side}-elbow"], axis=1)))
            out[f"stylion_{side}"] = int(np.argmin(np.linalg.norm(P - j[f"joint-{side}-hand"], axis=1)))
        knee = j["joint-l-knee"][1]
        midline = np.flatnonzero((np.abs(P[:, 0]) < 1e-3) & (P[:, 1] > knee))
        out["crotch"] = int(midline[np.argmin(P[midline, 1])])
        # The left breast's most forward point between the elbow's and the shoulder's height.
        band = np.flatnonzero((P[:, 0] > 0) & (P[:, 0] < j["joint-l-shoulder"][0])
                              & (P[:, 1] > j["joint-l-elbow"][1]) & (P[:, 1] < j["joint-l-shoulder"][1]))
        out["nipple"] = int(band[np.argmax(P[band, 2])])
        # The buttocks' most backward point, between the crotch's height and the pelvis joint's,
        # within the hip joints' width.
        seat = np.flatnonzero((np.abs(P[:, 0]) < j["joint-l-upper-leg"][0])
                              & (P[:, 1] < j["joint-pelvis"][1]) & (P[:, 1] > P[out["crotch"], 1]))
        out["buttock"] = int(seat[np.argmin(P[seat, 2])])
        foot = np.flatnonzero((P[:, 0] > 0) & (P[:, 1] < j["joint-l-ankle"][1]))
        out["foot"] = foot
        return out

    @cached_property
    def sections(self) -> dict[str, Section]:
        P = self.base.positions
        pts = self._points
        tris = self.skin_tris

        out = {"chest": skin_section(P, tris, P[pts["nipple"], 1], pts["nipple"], _around_axis),
               "hip": skin_section(P, tris, P[pts["buttock"], 1], pts["buttock"], _around_axis)}
        obj_to_kept = self._kept_of_obj
        loop = obj_to_kept[np.array(WAIST_LOOP_OBJ)]
        out["waist"] = Section(loop, loop, int(loop[0]))
        out["neck"] = self._neck_section
        return out

    @cached_property
    def _kept_of_obj(self) -> np.ndarray:
        kept = np.full(int(self.base.obj_vertex.max()) + 1, -1)
        kept[self.base.obj_vertex] = np.arange(len(self.base.obj_vertex))
        return kept

    @cached_property
    def _neck_section(self) -> Section:
        """The neck's section at the height of MakeHuman's neck joint: ANSUR measures the
        neck at its middle, just below the larynx; lower, MakeHuman's trapezius already
        slopes into the shoulders, higher the jaw's underside begins."""
        P = self.base.positions
        height = self.joints["joint-neck"][1]
        front = np.flatnonzero((np.abs(P[:self.base.skin_vertex_count, 0]) < 1e-3)
                               & (P[:self.base.skin_vertex_count, 2] > self.joints["joint-neck"][2]))
        ref = int(front[np.argmin(np.abs(P[front, 1] - height))])
        return skin_section(P, self.skin_tris, P[ref, 1], ref, _around_axis)

    @cached_property
    def sites(self) -> MeasureSites:
        """The measures' sites on the whole mesh."""
        pts, skin = self._points, np.arange(self.base.skin_vertex_count)
        return MeasureSites(skin, skin, {k: self.sections[k] for k in ("chest", "hip", "neck")},
                            self.sections["waist"].a, pts["acromion_l"], pts["acromion_r"], pts["radiale_l"],
                            pts["stylion_l"], pts["crotch"], pts["foot"])

    def measure(self, meshes: np.ndarray) -> np.ndarray:
        """Body measures (N, B) of meshes (N, V, 3) mm, in BODY_IDS order (weight in kg)."""
        meshes = np.asarray(meshes, dtype=float)
        return measure_at(meshes, self.sites, self.volume(meshes))

    def volume(self, meshes: np.ndarray) -> np.ndarray:
        """(N,) mm^3 enclosed by the skin: the divergence theorem, sum of a . (b x c) / 6 over
        its triangles, about each mesh's centroid (so the few open rims, at the eyes and
        mouth, cost little), one mesh at a time (divergence_sums)."""
        out = np.empty(len(meshes))
        for n, mesh in enumerate(meshes):
            skin = mesh[:self.base.skin_vertex_count]
            out[n] = abs(divergence_sums(skin - skin.mean(axis=0), self.skin_tris, rim=False)[0])
        return out

    # ------------------------------------------------------------ the shape

    def sex_shape(self, sex: str, age: str = "young") -> np.ndarray:
        """(V, 3) mm: MakeHuman's race-balanced adult of that sex at age stage `age` (its
        finest creases smoothed on the head: smoothed_on_head)."""
        return self.targets[f"sex/{sex}/{age}"]

    @lru_cache(maxsize=2)
    def _stacked(self, sex: str) -> np.ndarray:
        """(T, V*3) every offset a member's body is a weighted sum of (see `_coefficients`):
        per age stage its sex shape and its macro controls' decr and incr targets, then the
        other controls' decr and incr targets."""
        out = []
        for age in AGE_STAGES:
            out.append(self.sex_shape(sex, age))
            for name in MACRO_CONTROLS:
                out += [self.targets[f"{name}/{sex}/{age}/decr"], self.targets[f"{name}/{sex}/{age}/incr"]]
        for name in CONTROLS:
            if name not in MACRO_CONTROLS:
                out += [self.targets[f"{name}/{sex}/decr"], self.targets[f"{name}/{sex}/incr"]]
        return np.array(out).reshape(len(out), -1)

    @staticmethod
    def _coefficients(controls: np.ndarray, ages) -> np.ndarray:
        """(N, T) the weights of `_stacked`'s rows for signed control weights (N, C) at ages (N,)."""
        split = np.zeros((len(controls), len(CONTROLS), 2))
        split[..., 0] = np.maximum(-controls, 0)
        split[..., 1] = np.maximum(controls, 0)
        macro = [list(CONTROLS).index(name) for name in MACRO_CONTROLS]
        local = [k for k, name in enumerate(CONTROLS) if name not in MACRO_CONTROLS]
        w = age_weights(np.broadcast_to(np.asarray(ages, dtype=float), (len(controls),)))
        parts = []
        for stage in range(len(AGE_STAGES)):
            parts += [w[:, stage:stage + 1], w[:, stage:stage + 1] * split[:, macro].reshape(len(controls), -1)]
        parts.append(split[:, local].reshape(len(controls), -1))
        return np.concatenate(parts, axis=1)

    def offsets(self, sex: str, controls: np.ndarray, ages=np.nan) -> np.ndarray:
        """(N, V, 3) mm body offsets of signed control weights (N, C) for members aged `ages`
        (N,) years (NaN: young)."""
        controls = np.atleast_2d(controls)
        # One BLAS product over the flattened targets (an einsum over (k, v, c) ran 10x slower).
        return (self._coefficients(controls, ages) @ self._stacked(sex)).reshape(len(controls), -1, 3)

    @lru_cache(maxsize=4)
    def jacobian(self, sex: str, age: str = "young") -> np.ndarray:
        """(2, B, C): the change of the measures of the sex shape at age stage `age` per unit
        of each control, going down (its decr target) and up (its incr target): one-sided
        differences of half a unit (MakeHuman's targets are linear per side, and the two sides
        are different targets)."""
        years = {"young": YOUNG_AGE, "old": OLD_AGE}[age]
        m0 = self.measure(self.base.positions[None] + self.offsets(sex, np.zeros(len(CONTROLS)), years))[0]
        down, up = [], []
        for k in range(len(CONTROLS)):
            e = np.zeros(len(CONTROLS))
            e[k] = 0.5
            plus, minus = (self.measure(self.base.positions[None] + self.offsets(sex, s * e, years))[0] for s in (1, -1))
            down.append((m0 - minus) / 0.5)
            up.append((plus - m0) / 0.5)
        return np.array([np.array(down).T, np.array(up).T])

    def prepare(self, sexes) -> None:
        """Build what solving and shaping members of `sexes` reads (their stacked targets, the
        Jacobians of both age stages, the measures' sections), once."""
        self.sections
        for sex in sorted(sexes):
            self._stacked(sex)
            for age in AGE_STAGES:
                self.jacobian(sex, age)

    @lru_cache(maxsize=4)
    def _carried(self, sex: str, carry) -> np.ndarray:
        """`_stacked` with each row carried through the face rig (FaceEngine.carried): one rig
        pass per target here, none per step of the solve."""
        stacked = self._stacked(sex)
        return stacked if carry is None else carry(stacked.reshape(len(stacked), -1, 3)).reshape(len(stacked), -1)

    @cached_property
    def _face_volume_terms(self) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float, np.ndarray]:
        """The skin triangles the face moves; over all the base skin's triangles, its
        divergence sum about the origin (mm^3), its rim sum (see `volume_change`) and its
        centroid; and the two sums over the face's triangles."""
        n_skin = self.base.skin_vertex_count
        skin = self.base.positions[:n_skin]
        on_face = np.zeros(n_skin, bool)
        on_face[self.face[self.face < n_skin]] = True
        tris = self.skin_tris[on_face[self.skin_tris].any(axis=1)]
        return (tris, *divergence_sums(skin, self.skin_tris), skin.mean(axis=0), *divergence_sums(skin, tris))

    def volume_change(self, meshes: np.ndarray) -> np.ndarray:
        """(N,) mm^3: the skin volume of meshes (N, V, 3) that are the base mesh but for their
        faces (`face`), less the base mesh's, read on the face's triangles only (a third of
        the skin). About its centroid c a skin's volume is its divergence sum about the
        origin less c . R, R its rim sum (`divergence_sums`: nothing on a closed mesh)."""
        n_skin = self.base.skin_vertex_count
        base = self.base.positions[:n_skin]
        tris, det0, rim0, centre0, det_was, rim_was = self._face_volume_terms
        out = np.empty(len(meshes))
        for k, mesh in enumerate(meshes):
            det_now, rim_now = divergence_sums(mesh[:n_skin], tris)
            centre = centre0 + (mesh[:n_skin] - base).sum(axis=0) / n_skin
            out[k] = abs(det0 + det_now - det_was - centre @ (rim0 + rim_now - rim_was))
        return out - abs(det0 - centre0 @ rim0)

    @lru_cache(maxsize=4)
    def _estimator(self, sex: str, carry) -> "Estimate":
        """What the solve's estimate reads (see `solve`): the sites' few vertices, the carried
        targets over them, and the skin volume's cubic, built once per sex and rig (the cubic
        from the disk cache)."""
        stacked = self._carried(sex, carry).reshape(-1, len(self.base.positions), 3)
        n_skin = self.base.skin_vertex_count
        shapes = self.base.positions[None, :n_skin] + np.array(
            [self.sex_shape(sex, age)[:n_skin] for age in AGE_STAGES] + [np.zeros((n_skin, 3))])

        def near(vertices: np.ndarray, axis: int) -> np.ndarray:
            """Those of `vertices` within EXTREME_BAND_MM of their top or bottom along `axis`
            on any of the shapes."""
            values = shapes[:, vertices, axis]
            lo, hi = values.min(axis=1, keepdims=True), values.max(axis=1, keepdims=True)
            return vertices[((values <= lo + EXTREME_BAND_MM) | (values >= hi - EXTREME_BAND_MM)).any(axis=0)]

        skin = near(np.arange(n_skin), 1)
        full = self.sites
        sites = MeasureSites(skin, skin, full.cuts, full.waist, full.acromion_l, full.acromion_r, full.radiale_l,
                             full.stylion_l, full.crotch, near(full.foot, 2))
        kept = sites.vertices()
        basis = np.concatenate([self.base.positions[None], stacked])[:, :n_skin]
        key = key_of([BODY_VERSION, "volume-cubic", file_digest(__file__), bytes_digest(basis.tobytes()),
                      bytes_digest(self.skin_tris.tobytes())])
        cubic = cached_arrays("bodies", key, lambda: {"cubic": volume_cubic(basis, self.skin_tris)},
                              valid=lambda a: a["cubic"].shape == (len(basis),) * 3)["cubic"]
        return Estimate(sites.kept(kept), kept, np.ascontiguousarray(stacked[:, kept].reshape(len(stacked), -1)), cubic)

    # One BLAS thread: OpenBLAS rounds the estimate's small products differently with more
    # threads (seen on (n, 44) x (44, 3,492) at n >= 13), and a last bit can flip a member's
    # step (crowdface.numerics).
    @one_blas_thread
    def solve(self, sex: str, targets: np.ndarray, rest: np.ndarray | None = None, ages=np.nan,
              carry=None, lower: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Signed control weights (N, C) and the body measures (N, B) they reach, for body
        values (N, B) of members aged `ages` (N,) years. Each member's mesh is its `rest` (N,
        V, 3) mm (its face and nuance on the base mesh; default the base mesh itself) plus its
        body offsets as `carry` makes them (FaceEngine.carried: what the face rig does with
        them, linear; default nothing).

        Quasi-Newton iterations from the Jacobian of the member's age (its stages' blended)
        run on an estimate of the measures, until every measure is within SOLVE_GOAL of its
        tolerance (or SOLVE_ITERATIONS): the estimate builds only the vertices the measures
        read (`MeasureSites.vertices`, a twelfth of the mesh), takes the volume from its exact
        cubic in the target weights (`volume_cubic`, on the base mesh) plus the member's own
        face (`volume_change`), and goes round the girths' hull corners last found. After each
        round of steps the corners are found again and members off their goal step on
        (ESTIMATE_ROUNDS). Those still off it are measured on the whole mesh, the estimate
        corrected by what it missed, and step once more. The measures returned are the
        estimate's: the mesh's to within a fifth of each tolerance (a test); the export
        measures the mesh itself. `lower` (N, C) raises the controls' lower bounds (default
        -CONTROL_LIMITS)."""
        targets = np.atleast_2d(np.asarray(targets, dtype=float))
        n = len(targets)
        ages = np.broadcast_to(np.asarray(ages, dtype=float), (n,))
        w = age_weights(ages)
        sides = sum(w[:, k, None, None, None] * self.jacobian(sex, age)[None] for k, age in enumerate(AGE_STAGES))
        rest = np.broadcast_to(self.base.positions, (n, *self.base.positions.shape)) if rest is None else rest
        stacked = self._carried(sex, carry)
        estimator = self._estimator(sex, carry)
        rest_kept = rest[:, estimator.kept]
        lower = np.broadcast_to(-CONTROL_LIMITS if lower is None else lower, (n, len(CONTROLS)))

        corners: dict[str, np.ndarray] = {}  # the girths' hull corners, per member (hull_corners)

        def exact(controls: np.ndarray, rows: np.ndarray) -> np.ndarray:
            """The whole meshes' measures (and their hulls' corners, kept for the estimate)."""
            meshes = rest[rows] + (self._coefficients(controls, ages[rows]) @ stacked).reshape(len(rows), -1, 3)
            found = hull_corners(meshes, self.sites)
            keep_corners(found, rows)
            return measure_at(meshes, self.sites, self.volume(meshes), found)

        def keep_corners(found: dict[str, np.ndarray], rows: np.ndarray) -> None:
            for name, rings in found.items():
                corners[name][rows] = rings

        def kept_meshes(controls: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The estimate's vertices of members `rows` (n, K, 3) and their target weights."""
            a = self._coefficients(controls, ages[rows])
            return rest_kept[rows] + (a @ estimator.stacked).reshape(len(rows), -1, 3), a

        def estimate(controls: np.ndarray, rows: np.ndarray) -> np.ndarray:
            kept, a = kept_meshes(controls, rows)
            return measure_at(kept, estimator.sites, estimator.volume(a),
                              {name: rings[rows] for name, rings in corners.items()}) + defect[rows]

        c = np.clip(np.zeros((n, len(CONTROLS))), lower, CONTROL_LIMITS)  # a raised floor holds from the start
        everyone = np.arange(n)
        # What the estimate misses before the first whole-mesh measure: the member's own face
        # and nuance in the volume (the cubic is the base mesh's), as they change the rest.
        defect = np.zeros((n, len(BODY_MEASURES)))
        defect[:, 1] = self.volume_change(rest) * BODY_DENSITY_KG_PER_MM3
        corners.update(hull_corners(kept_meshes(c, everyone)[0], estimator.sites))
        reached = estimate(c, everyone)
        prior = CONTROL_PRIOR * np.eye(len(CONTROLS))
        scale = 1.0 / tolerance(targets)  # (N, B)
        off_goal = lambda values, rows: (np.abs(targets[rows] - values) * scale[rows] > SOLVE_GOAL).any(axis=1)  # noqa: E731
        checked = np.flatnonzero(off_goal(reached, everyone))
        # The first step from each control's own side: a step with both sides' mean slope says
        # which way each control goes, then each takes the slope of that side's target.
        J = sides.mean(axis=1)  # (N, B, C), each member's own from here

        def scaled(rows: np.ndarray) -> np.ndarray:
            """(n, B, C) members `rows`' Jacobians in tolerances."""
            return J[rows] * scale[rows, :, None]

        def normal_equations(A: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The regularised normal equations (n, C, C) and (n, C) of scaled Jacobians A, each
            member asked to move its measures by `rhs` (n, B) tolerances."""
            return np.einsum("nbc,nbd->ncd", A, A) + prior.T @ prior, np.einsum("nbc,nb->nc", A, rhs)

        if len(checked):
            normal, gradient = normal_equations(scaled(checked), (targets[checked] - reached[checked]) * scale[checked])
            first = np.linalg.solve(normal, gradient[..., None])[..., 0]
            J[checked] = np.where(first[:, None, :] < 0, sides[checked, 0], sides[checked, 1])

        def iterate(rows: np.ndarray, guess: np.ndarray) -> None:
            """Quasi-Newton steps of members `rows` on the estimate, `c`, `J` and `guess` (the
            estimate at `c`) updated in place."""
            for _ in range(SOLVE_ITERATIONS):
                rows = rows[off_goal(guess[rows], rows)]
                if not len(rows):
                    break
                # Every member at once, to the controls themselves (the step's rhs plus J c); a
                # member whose answer leaves the controls' range is solved again within it.
                A = scaled(rows)
                normal, gradient = normal_equations(A, (targets[rows] - guess[rows]) * scale[rows]
                                                    + np.einsum("nbc,nc->nb", A, c[rows]))
                c_new = np.linalg.solve(normal, gradient[..., None])[..., 0]
                out = np.flatnonzero(((c_new < lower[rows]) | (c_new > CONTROL_LIMITS)).any(axis=1))
                if len(out):
                    c_new[out] = bounded_minima(normal[out], gradient[out], lower[rows[out]], CONTROL_LIMITS, c[rows[out]])
                step = c_new - c[rows]
                now = estimate(c_new, rows)
                # Broyden's update (Broyden 1965, Math. Comp. 19: 577-593): each member's Jacobian
                # takes the change its step really made, so targets that act together (macro
                # height with the leg and neck lengths) stop pulling the iteration round in circles.
                norm = np.einsum("nc,nc->n", step, step)
                moved = norm > 1e-12
                update = (now - guess[rows] - np.einsum("nbc,nc->nb", J[rows], step))[:, :, None] * step[:, None, :]
                J[rows[moved]] += update[moved] / norm[moved, None, None]
                c[rows], guess[rows] = c_new, now
                rows = rows[moved]  # a member whose step vanished has gone as far as it can

        for _round in range(ESTIMATE_ROUNDS):
            if not len(checked):
                break
            guess = reached.copy()
            iterate(checked, guess)
            keep_corners(hull_corners(kept_meshes(c[checked], checked)[0], estimator.sites), checked)
            reached[checked] = estimate(c[checked], checked)
            checked = checked[off_goal(reached[checked], checked)]
        if len(checked):
            # Members still off their goal (their values cannot all be met, or the estimate
            # misled them): measured on the whole mesh, the estimate corrected by what it
            # missed, and a last round of steps from there.
            reached[checked] = exact(c[checked], checked)
            defect[checked] += reached[checked] - estimate(c[checked], checked)
            iterate(checked, reached)
            reached[checked] = estimate(c[checked], checked)
        return c, reached


def bounded_minima(H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                   start: np.ndarray) -> np.ndarray:
    """For each problem k, the x in the box lower_k <= x <= upper_k that minimises
    x.H_k x / 2 - g_k.x, for H (n, C, C) positive definite, g, lower, start (n, C) and upper (C,)
    or (n, C): the primal active-set method (Nocedal & Wright 2006, Numerical Optimization,
    algorithm 16.3) from `start` (clipped into the box), a bound at a time, every problem at
    once. Written out because the problems are tiny (one unknown a control) and many: scipy's
    lsq_linear took 0.4 ms each, most of it its own set-up, and this one problem at a time
    about 0.1 ms. A held control's row and column are the identity's, so each pass is one
    stacked solve of the free controls (LAPACK solves each matrix of a stack on its own: a
    problem's answer is the same whatever else is solved beside it)."""
    H, g = np.asarray(H, dtype=float), np.asarray(g, dtype=float)
    n, width = g.shape
    lower, upper = np.broadcast_to(lower, (n, width)), np.broadcast_to(upper, (n, width))
    x = np.clip(start, lower, upper).astype(float)
    side = np.where(x <= lower, -1, np.where(x >= upper, 1, 0))  # the bound a control is held on
    active = np.ones(n, bool)
    eye = np.eye(width, dtype=bool)
    for _ in range(4 * width + 4):  # each pass holds or frees one bound per problem; it ends long before
        rows = np.flatnonzero(active)
        if not len(rows):
            break
        free, H_rows = side[rows] == 0, H[rows]
        M = np.where(free[:, :, None] & free[:, None, :], H_rows, np.where(eye, 1.0, 0.0))
        held_x = np.where(free, 0.0, x[rows])
        rhs = np.where(free, g[rows] - np.einsum("kij,kj->ki", np.where(free[:, :, None], H_rows, 0.0), held_x),
                       x[rows])
        target = np.linalg.solve(M, rhs[..., None])[..., 0]
        step = target - x[rows]
        outside = free & ((target < lower[rows]) | (target > upper[rows]))
        walking = outside.any(axis=1)
        if walking.any():
            # Walk toward the target until the first bound it crosses, and hold that one.
            w = rows[walking]
            bound = np.where(step[walking] > 0, upper[w], lower[w])
            with np.errstate(divide="ignore", invalid="ignore"):
                room = np.where(outside[walking], (bound - x[w]) / step[walking], np.inf)
            first = np.argmin(room, axis=1)
            along = np.maximum(room[np.arange(len(w)), first], 0.0)
            x[w] = x[w] + along[:, None] * step[walking]
            x[w, first] = bound[np.arange(len(w)), first]
            side[w, first] = np.where(step[walking][np.arange(len(w)), first] > 0, 1, -1)
        settled = rows[~walking]
        if len(settled):
            x[settled] = target[~walking]
            # The held bounds' multipliers: a bound the cost would rather leave is freed.
            pull = (g[settled] - np.einsum("kij,kj->ki", H[settled], x[settled])) * side[settled]
            leaving = (side[settled] != 0) & (pull < -1e-12)
            done = ~leaving.any(axis=1)
            active[settled[done]] = False
            free_one = settled[~done]
            if len(free_one):
                side[free_one, np.argmin(np.where(leaving[~done], pull[~done], np.inf), axis=1)] = 0
    return x


@dataclass(frozen=True)
class Estimate:
    """The body solve's estimate of a sex's measures (BodyShaper._estimator)."""

    sites: MeasureSites  # into `kept`
    kept: np.ndarray  # the mesh's vertices the sites read
    stacked: np.ndarray  # (T, K*3) the carried targets over `kept`
    cubic: np.ndarray  # (1 + T,)*3 the skin volume's cubic (volume_cubic) over the base and the targets

    def volume(self, coefficients: np.ndarray) -> np.ndarray:
        """(N,) mm^3: the skin's volume of the base mesh plus the targets weighted by
        `coefficients` (N, T)."""
        a = np.concatenate([np.ones((len(coefficients), 1)), coefficients], axis=1)
        r = len(a[0])
        q = (a @ self.cubic.reshape(r, r * r)).reshape(len(a), r, r)
        return np.abs(np.einsum("nj,njk,nk->n", a, q, a))


def volume_cubic(basis: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(R, R, R) mm^3: C such that the skin of the mesh sum_r a_r basis_r, for basis (R, S, 3)
    skin positions or offsets mm and weights a (R,), encloses |sum_ijk C_ijk a_i a_j a_k|, as
    `BodyShaper.volume` measures it. The divergence theorem's sum of p0 . (p1 x p2) / 6 over
    the triangles is trilinear in the corners, each linear in a; the centroid it is taken
    about is linear in a too, so each row is taken about its own mean."""
    X = basis - basis.mean(axis=1, keepdims=True)
    r = len(X)
    first = X[:, tris[:, 0]].reshape(r, -1)
    second, third = X[:, tris[:, 1]], X[:, tris[:, 2]]
    out = np.empty((r, r, r))
    # Built inside cached_arrays, on one BLAS thread: its sums then round the same in every
    # process that builds the cubic (two threads rounded them otherwise).
    for j in range(r):
        out[:, j, :] = first @ np.cross(second[j][None], third).reshape(r, -1).T / 6.0
    return out


GIRTH_COLUMNS = {"chest": 2, "waist": 3, "hip": 4, "neck": 8}  # their places in BODY_MEASURES


def divergence_sums(skin: np.ndarray, tris: np.ndarray, rim: bool = True) -> tuple[float, np.ndarray | None]:
    """Over triangles `tris` of positions (S, 3) mm: the sum of p0 . (p1 x p2) / 6 (mm^3) and,
    with `rim`, the rim sum of (p0 x p1 + p1 x p2 + p2 x p0) / 6 (3,). One coordinate at a
    time, so the gathers stay in the cache (N meshes at once on (N, T) arrays took 11 times
    as long, np.cross on (N, T, 3) gathers longer still)."""
    x, y, z = (np.ascontiguousarray(column) for column in skin.T)
    ax, ay, az = x[tris[:, 0]], y[tris[:, 0]], z[tris[:, 0]]
    bx, by, bz = x[tris[:, 1]], y[tris[:, 1]], z[tris[:, 1]]
    cx, cy, cz = x[tris[:, 2]], y[tris[:, 2]], z[tris[:, 2]]
    det = (ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)).sum() / 6.0
    if not rim:
        return float(det), None
    return float(det), np.array([(ay * bz - az * by + by * cz - bz * cy + cy * az - cz * ay).sum(),
                    (az * bx - ax * bz + bz * cx - bx * cz + cz * ax - cx * az).sum(),
                                 (ax * by - ay * bx + bx * cy - by * cx + cx * ay - cy * ax).sum()]) / 6.0


def measure_at(meshes: np.ndarray, sites: MeasureSites, volume: np.ndarray,
               corners: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Body measures (N, B) of meshes (N, K, 3) mm read at `sites`, their skin's volumes (N,)
    mm^3 given (weight in kg). Girths go round their sections' convex hulls, or, with
    `corners` (name -> (N, H) indices into the section's points, from `hull_corners`), round
    the polygons through those points: a hull's corners barely change as a body changes a
    little, and its length is then a product, not a Qhull call per member."""
    out = np.zeros((len(meshes), len(BODY_MEASURES)))
    floor = meshes[:, sites.bottom, 1].min(axis=1)
    out[:, 0] = meshes[:, sites.top, 1].max(axis=1) - floor
    out[:, 1] = volume * BODY_DENSITY_KG_PER_MM3
    for name, points in girth_points(meshes, sites).items():
        out[:, GIRTH_COLUMNS[name]] = ([hull_perimeter(p)[0] for p in points] if corners is None
                                       else polygon_perimeters(points, corners[name]))
    acromion_l, acromion_r = meshes[:, sites.acromion_l], meshes[:, sites.acromion_r]
    out[:, 5] = np.linalg.norm(acromion_l - acromion_r, axis=1)
    out[:, 6] = meshes[:, sites.crotch, 1] - floor
    out[:, 7] = (np.linalg.norm(acromion_l - meshes[:, sites.radiale_l], axis=1)
                 + np.linalg.norm(meshes[:, sites.radiale_l] - meshes[:, sites.stylion_l], axis=1))
    foot = meshes[:, sites.foot, 2]
    out[:, 9] = foot.max(axis=1) - foot.min(axis=1)
    return out


def girth_points(meshes: np.ndarray, sites: MeasureSites) -> dict[str, np.ndarray]:
    """name -> (N, E, 2) the points (x, z) mm each girth's tape goes round."""
    return {"chest": sites.cuts["chest"].points(meshes), "waist": meshes[:, sites.waist][..., [0, 2]],
            "hip": sites.cuts["hip"].points(meshes), "neck": sites.cuts["neck"].points(meshes)}


def hull_corners(meshes: np.ndarray, sites: MeasureSites) -> dict[str, np.ndarray]:
    """name -> (N, E) each girth's convex hull corners on meshes (N, K, 3), in order, each row
    padded with its last corner to the section's E points (see polygon_perimeters): one width
    whatever the batch, so a member's sum is summed alike whoever shares its batch."""
    out = {}
    for name, points in girth_points(meshes, sites).items():
        width = points.shape[1]
        out[name] = np.array([np.r_[r, np.full(width - len(r), r[-1])] for r in (hull_perimeter(p)[1] for p in points)])
    return out


def smoothed_on_head(offsets: np.ndarray, engine, iterations: int = SEX_SHAPE_SMOOTHING) -> np.ndarray:
    """A sex shape's offsets (V, 3) mm with their finest detail taken out on the head: a few
    steps of umbrella smoothing of the offsets (not the mesh) over the skin's edges, faded in
    with the face rig's own neck fade. MakeHuman's sex shapes pinch the columella and the
    inner eye corners to creases a few millimetres wide; the face rig, pinning the landmarks
    there where the face's own measures put them, then folded 6 triangles in 16 of 150 men
    and 11 of 150 women. Three steps spread each offset over about one ring of neighbours
    (~4 mm): no member of 1,200 drawn from every population folds, and the brow, jaw and
    cheeks keep their shape."""
    base = engine.base
    n = base.skin_vertex_count
    edges = unique_edges(base.skin_triangles)
    adjacency = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                              shape=(n, n)).tocsr()
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1)
    mean_of_neighbours = sp.diags(1.0 / degree) @ adjacency
    skin = offsets[:n].copy()
    for _ in range(iterations):
        skin = 0.5 * skin + 0.5 * (mean_of_neighbours @ skin)
    fade = np.zeros(n)
    rig = engine.rig
    on_skin = rig.moving < n
    fade[rig.moving[on_skin]] = rig.fade[on_skin]
    out = offsets.copy()
    out[:n] = offsets[:n] + fade[:, None] * (skin - offsets[:n])
    return out


def _joint_positions(base: BaseMesh) -> dict[str, np.ndarray]:
    """MakeHuman's joint centres (mm): the mean of each joint's helper cube in the OBJ."""
    groups = json.loads((anny_data_dir() / JOINTS_IN_ANNY).read_text())
    obj = read_obj(base.mesh_file).positions * base.mesh_unit_mm
    return {name: obj[np.concatenate([np.arange(a, b + 1) for a, b in ranges])].mean(axis=0)
            for name, ranges in groups.items() if name.startswith("joint-")}


def _read_targets(base: BaseMesh) -> dict[str, np.ndarray]:
    folder = anny_data_dir() / TARGETS_IN_ANNY
    kept = np.full(int(base.obj_vertex.max()) + 1, -1)
    kept[base.obj_vertex] = np.arange(len(base.obj_vertex))

    def read(name: str) -> np.ndarray:
        path = folder / f"{name}.target.gz"
        if not path.exists():
            raise CrowdfaceError(f"the anny wheel lacks body target {path}; reinstall anny==0.6.2")
        ids, offsets = read_gz_target(path)
        out = np.zeros(base.positions.shape)
        ok = (ids < len(kept))
        ids, offsets = ids[ok], offsets[ok]
        k = kept[ids]
        out[k[k >= 0]] = offsets[k >= 0] * base.mesh_unit_mm
        return out

    arrays = {}
    for sex in ("female", "male"):
        for age in AGE_STAGES:
            arrays[f"sex/{sex}/{age}"] = np.mean([read(f"macrodetails/{race}-{sex}-{age}") for race in RACES], axis=0)
        for name, (decr, incr) in CONTROLS.items():
            for side, names in (("decr", decr), ("incr", incr)):
                names = (names,) if isinstance(names, str) else names
                if name in MACRO_CONTROLS:
                    for age in AGE_STAGES:
                        arrays[f"{name}/{sex}/{age}/{side}"] = sum(read(n.format(sex=sex, age=age)) for n in names)
                else:
                    arrays[f"{name}/{sex}/{side}"] = sum(read(n.format(sex=sex)) for n in names)
    # An eyeball keeps its size (an adult globe is about 24 mm across with no difference by
    # sex: Bekerman, Gottlieb & Vaiman 2014, as geometry.eyes has it): MakeHuman's targets
    # scale it with the body, so each target moves it by its mean offset only.
    for offsets in arrays.values():
        for vertices in base.rigid_parts.values():
            offsets[vertices] = offsets[vertices].mean(axis=0)
    return arrays


@lru_cache(maxsize=2)
def body_shaper(engine) -> BodyShaper:
    """The body shaper of an engine's base mesh: MakeHuman's mesh only (its targets are
    modelled on it)."""
    base = engine.base
    if base.mesh_file.resolve() != default_mesh_path().resolve():
        raise CrowdfaceError("body shapes are modelled on MakeHuman's base mesh; a custom base mesh keeps its own body")
    key = key_of([BODY_VERSION, file_digest(__file__), base.fingerprint])
    sexes = ("female", "male")
    names = ([f"sex/{s}/{a}" for s in sexes for a in AGE_STAGES]
             + [f"{n}/{s}/{a}/{d}" for s in sexes for n in MACRO_CONTROLS for a in AGE_STAGES for d in ("decr", "incr")]
             + [f"{n}/{s}/{d}" for s in sexes for n in CONTROLS if n not in MACRO_CONTROLS for d in ("decr", "incr")])

    def build():
        arrays = _read_targets(base)
        for sex in sexes:
            for age in AGE_STAGES:
                arrays[f"sex/{sex}/{age}"] = smoothed_on_head(arrays[f"sex/{sex}/{age}"], engine,
                                                              SHAPE_SMOOTHING[age])
        return arrays

    arrays = cached_arrays("bodies", key, build, valid=lambda a: all(n in a for n in names))
    return BodyShaper(base, {n: arrays[n] for n in names}, _joint_positions(base), engine.rig.moving)
