"""Fit the default head to a user's head mesh of any topology, and carry its landmarks across.

`prepare_landmarks` is what `crowdface base-mesh prepare` runs. In four steps:

1. Units and axes. The target's unit (mm, cm, dm or m) is given or found from its extent: a
   head (vertex to gnathion about 220-240 mm, a bust with some neck up to HEAD_MAX_MM) or a
   whole body (BODY_MM). A body is cut to its top HEAD_CROP_MM. Axes are given (`up`,
   `front`) or found: every proper rotation between the target's and the default head's
   principal axes is tried, and the one whose fit is closest wins (the face side is the one
   the default head's nose, lips and brows fit).
2. A similarity (rotation, one scale, translation): from the given landmark hints if there are
   at least three (Umeyama), else closest-point ICP from the principal-axes start.
3. A non-rigid registration of the default head's skin and eyeballs onto the target:
   closest point ICP, each step a sparse least-squares displacement field regularised by the
   head's graph Laplacian, its stiffness lowered over STIFFNESS_SCHEDULE.
4. Every landmark is moved with the registered head and put on the target's surface: the
   nearest point of the target's triangles, written as that triangle's three OBJ vertices and
   barycentric weights. Hinted landmarks go where the hints put them. Landmarks with a
   definition the target can be checked against are refined by it: lid and lip margins snap
   to a vertex on their side of the fissure (_MarginSnap), profile and other extremes of the
   skin move to the target's own extreme (EXTREMES). A landmark that needed to move far
   (RESIDUAL_UNSURE_MM), or whose neighbourhood found no trustworthy match (SUPPORT_UNSURE),
   is reported as unsure.
5. The face is checked for what the rig cannot deform (check_face_region): zero-area or
   non-manifold triangles, or triangles too large to keep measured landmarks apart.

Everything inside works in millimetres in the default head's frame (Y up, Z forward, +X the
subject's left); the landmark file keeps the target's own vertex numbering and unit.
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from crowdface.errors import CrowdfaceError
from crowdface.geometry.basemesh import LANDMARK_FORMAT, MIDLINE_TOLERANCE_MM, SKIN_PART, load_base_mesh
from crowdface.geometry.mesh import fan_triangulate, triangle_normals, vertex_normal_sum
from crowdface.geometry.mesh import unit as unit_vectors  # "unit" here is a length unit
from crowdface.geometry.objfile import ObjMesh, read_obj

# ---- units ----
UNITS_MM = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0}  # dm: MakeHuman's own OBJs
# A head alone measures 220-240 mm from vertex to gnathion; with a neck and the top of the
# shoulders (a bust) its largest extent stays under HEAD_MAX_MM. HEAD_MIN_MM allows a small
# adult head cut just under the chin.
HEAD_MIN_MM, HEAD_MAX_MM = 170.0, 700.0
# A whole standing adult, stature with arms or an A-pose's span: 1.0-2.3 m.
BODY_MM = (1000.0, 2300.0)
# A body's bounding box is flat (its depth about a fifth of its height: anny's bodies 0.16-0.26),
# a head's or a bust's is not (the default head 0.65, with shoulders about 0.5).
BODY_SHAPE_RATIO = 0.35
# A body is cut to its top this far down from the crown: the head and neck, not the shoulders
# (the default head's template reaches NECK_BELOW_GN_MM under gnathion, 262 mm under the vertex).
HEAD_CROP_MM = 300.0
# Registration keeps the head fitted to the target within this range of scales; outside it the
# unit (or the mesh) is wrong: adult head heights span about +/- 15 % around the default's.
SCALE_RANGE = (0.7, 1.4)

# ---- the default head's template ----
# The template is the default skin down to this far under gnathion: the whole head and the top
# of the neck, clear of the shoulders (which start about 55 mm under gnathion on hm08).
NECK_BELOW_GN_MM = 30.0
RIGID_SAMPLES = 1500  # template points per rigid ICP step: plenty for 7 parameters, and fast
RIGID_SEED = 0  # the subsample is fixed, so a prepare is reproducible

# ---- rigid ICP ----
# The axes are searched by scoring SEARCH_ROTATIONS rotations of SEARCH_SAMPLES template
# points (random but fixed: about 10 degrees between neighbours, inside ICP's basin of about
# 20 degrees on a head); SEARCH_KEEP best go on to ICP. Distances are capped at SEARCH_CAP_MM,
# so the neck or hair of a target does not outweigh its face.
SEARCH_ROTATIONS = 4000
SEARCH_SAMPLES = 300
SEARCH_KEEP = 6
SEARCH_CAP_MM = 10.0
SEARCH_TILT_DEG = 30.0  # with --up/--front, how far the head may still lean in the file
FLAGS_SLACK_DEG = 15.0  # ICP may turn a start this much further; past that the flags were wrong
RIGID_SEARCH_STEPS = 10  # ICP steps per kept start at its fixed scale
RIGID_REFINE_STEPS = 40  # then with the scale free
RIGID_MIN_CUTOFF_MM = 1.0  # the outlier cutoff never drops under this (a perfect fit's median is ~0)
# A correspondence farther than this multiple of the current median distance is an outlier
# (the target's hair, a neck cut elsewhere, shoulders): a common robust-ICP rule.
OUTLIER_MEDIAN_FACTOR = 3.0
# Pairs whose normals differ by more than this are not the same surface (inside of the lips
# against the outer lip, the back of the ear against the skull).
NORMAL_COS_MIN = np.cos(np.radians(60.0))

# No face was found when, after the similarity, under this share of the default head's
# vertices match the target, or the matched ones lie farther than FACE_MAX_RMS_MM (RMS): a head
# of another shape still fits within a few mm, a sphere or a box does not.
FACE_MIN_MATCHED = 0.5
FACE_MAX_RMS_MM = 6.0

# ---- non-rigid ICP ----
# Laplacian stiffness per round (dimensionless: the smoothness term's weight against one
# vertex's data term on the degree-normalised graph Laplacian), from nearly rigid to supple;
# the last value lets the template follow a face that differs by several millimetres.
STIFFNESS_SCHEDULE = (100.0, 30.0, 10.0, 3.0, 1.0)
NONRIGID_STEPS = 4  # closest-point steps per stiffness
# Pairs farther than this (mm) are not trusted in the non-rigid rounds: the rigid fit has left
# the head within a few mm everywhere a face is.
NONRIGID_MAX_MM = 15.0
# The non-rigid rounds' outlier cut never drops under this: a head of another shape (anny's
# SOMA wrap, its crown 7 mm off the default's) is then pulled there; with the median's multiple
# alone (a fraction of a mm once most of the head fits) 28 of its landmarks were left unfitted
# or unsure, 12 with this floor.
NONRIGID_MIN_CUTOFF_MM = 10.0

# ---- landmark transfer ----
# Landmarks defined as an extreme of the skin alone (the default's landmark file says so in each
# one's "how"), checked on the target in the default head's frame: (direction, on the midline).
# "op" is the midline point farthest from glabella. Extremes within a named region (al: of the
# ala, zy: of the zygomatic arch, pra and pa: of the helix) are not: within the search radius
# the cheek or the ear lies further out, and on the remeshed default head they moved 3-8 mm
# off their true places.
EXTREMES = {"v": ((0, 1, 0), True), "prn": ((0, 0, 1), True), "pg": ((0, 0, 1), True), "g": ((0, 0, 1), True),
            "op": ("from g", True), "eu_l": ((1, 0, 0), False), "eu_r": ((-1, 0, 0), False),
            "sa_l": ((0, 1, 0), False), "sa_r": ((0, 1, 0), False), "sba_l": ((0, -1, 0), False),
            "sba_r": ((0, -1, 0), False)}
EXTREME_RADIUS_MM = 8.0  # searched around the registered point (default head mm)
EXTREME_MIDLINE_MM = 1.5  # a midline landmark's candidates lie this close to its registered sagittal plane
# The registered point is kept unless a vertex lies this much further along the definition's
# direction: on a flat crown or a round chin the extreme is ill-defined sideways, and a fit
# within a fraction of a millimetre of it should not jump centimetres along the plateau.
EXTREME_MIN_GAIN_MM = 0.5
CANDIDATE_TRIANGLES = 24  # nearest triangle centroids searched for a closest point
# A landmark whose registered position is farther than this from the target's surface was not
# brought onto it by the fit: the target differs there (an open mouth, no eyeball, a hole).
RESIDUAL_UNSURE_MM = 2.0
# A landmark is also unsure where fewer than this share of its template neighbours (within
# SUPPORT_RADIUS_MM) found a match in the last step: the fit there is the smoothness's guess.
SUPPORT_UNSURE = 0.5
SUPPORT_RADIUS_MM = 6.0
# Landmarks on a lid or lip margin (Farkas: the fissure's corners and mid-lid points, the lips'
# midline points), by code. The default puts each on a vertex of its margin; carried across as a
# surface point, one can land inside a triangle that bridges the fissure (upper to lower lid at a
# canthus of a coarse mesh), and the rig, pulling that point, pulls both lids apart. So each is
# snapped to a target vertex on its own side of the fissure.
MARGIN_CODES = ("en", "ex", "ps", "pi", "ch", "sto", "ls", "li")
SNAP_CANDIDATES = 8  # nearest target vertices tried, nearest first
# A candidate is on the landmark's side of the fissure when the template vertex it lies on is
# within this far (default head mm, along the template's edges) of the landmark's own vertex:
# about two edges of a mesh at half the default's density; across a fissure the path runs round
# the canthus or through the socket, far longer.
SNAP_MAX_MM = 3.0
# ...and only a vertex this near the registered point (default head mm: a few times the fit's
# own landmark error, 0.05-0.25 mm on a remeshed copy): a vertex farther off would move the
# landmark itself (sto off the midline); then the mesh has no vertex at the margin point and the
# landmark stays a surface point, reported as unsure.
SNAP_NEAR_MM = 0.5
# A triangle spans a fissure when two of its corners, this close in space, are more than
# FISSURE_DETOUR times (plus FISSURE_SLACK_MM, for the template's own edge zigzag) as far apart
# along the default head's surface: its edge bridges a gap the default's skin goes around.
FISSURE_DETOUR = 3.0
FISSURE_SLACK_MM = 1.0
# A triangle with under this share of the largest's area is degenerate (its corners on a line
# or doubled): it has no normal, so no flip or lid slide can be judged on it.
DEGENERATE_AREA_FRACTION = 1e-12
# The face region the mesh checks look at: triangles within this of a measured landmark.
FACE_REGION_MM = 10.0
# Two measured landmarks farther apart than this that fall on triangles sharing an edge cannot
# be moved apart by the rig without stretching that edge's triangles across both: the mesh is
# too coarse there. (Closer pairs, n and se 2.8 mm apart, share edges on MakeHuman's own
# head; on the half-simplified test head the farthest pair sharing one is 3.7 mm apart, on
# anny's 10 %-collapsed body al and sbal are, 7.1 mm.)
COARSE_PAIR_MM = 5.0
# A hint pulls its template landmark in the non-rigid fit with this weight against each
# template vertex's closest-point pull of 1: strong enough to hold the fit's neighbourhood
# there (the stiffness spreads it a few centimetres), not a hard constraint, since a hint
# clicked a millimetre off should not tear the skin around it.
HINT_WEIGHT = 50.0

AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0), "+z": (2, 1.0), "-z": (2, -1.0)}


@dataclass
class Prepared:
    doc: dict  # the landmark file
    unsure: list[tuple[str, str]]  # (landmark id, why)
    unit: str
    unit_how: str
    rotation: np.ndarray  # (3, 3): target file axes -> Y up, Z forward
    scale: float  # similarity scale, target mm -> default head mm
    rms_mm: float  # final RMS distance of the matched template vertices to the target
    residual_mm: dict[str, float]
    seconds: float
    notes: list[str] = field(default_factory=list)
    hinted: tuple[str, ...] = ()  # landmarks placed where the hints file put them


# A hint is a point clicked on the skin: one farther than this from the mesh's surface is a typo
# or another unit. Three or more hints whose spread is under HINT_MIN_SPREAD_MM (RMS about their
# centre), or that lie on one line, cannot give a rotation.
HINT_MAX_OFF_MM = 5.0
HINT_MIN_SPREAD_MM = 10.0


def check_hints(hints: dict[str, np.ndarray], surface: "Surface", path: Path | None) -> None:
    if not hints:
        return
    ids = list(hints)
    points = np.array([hints[k] for k in ids])
    lo, hi = surface.positions.min(0), surface.positions.max(0)
    # Far outside the mesh's box the distance is the box's (a point at 1e300 overflows the search).
    outside = np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0) / 1e3, axis=1) * 1e3
    far = outside > HINT_MAX_OFF_MM
    d = np.where(far, outside, 0.0)
    if (~far).any():
        d[~far] = surface.closest(points[~far], k=CANDIDATE_TRIANGLES)[3]
    for k, dist in zip(ids, d):
        if not dist <= HINT_MAX_OFF_MM:
            raise CrowdfaceError(f"--hints {path}: landmarks.{k} lies {dist:.1f} mm from the mesh's surface (over "
                                 f"{HINT_MAX_OFF_MM:.0f} mm): hints are points on the skin, in the OBJ's units and axes")
    if len(ids) >= 3:
        centred = points - points.mean(0)
        spread = np.sqrt((centred ** 2).sum(1).mean())
        rank = np.linalg.matrix_rank(centred, tol=HINT_MIN_SPREAD_MM / 10)
        if spread < HINT_MIN_SPREAD_MM or rank < 2:
            raise CrowdfaceError(f"--hints {path}: the {len(ids)} hints lie {'on one line' if rank < 2 else 'too close together'} "
                                 f"(spread {spread:.1f} mm): they cannot give the head's rotation; hint landmarks "
                                 "round the face (both inner canthi, pronasale, gnathion)")


def read_hints(path: Path, n_vertices: int, known: set[str]) -> dict[str, np.ndarray | int]:
    """A hints file: {"landmarks": {ID: [x, y, z] in the OBJ's own units and axes, or
    {"vertex": K} a 0-based index into its vertex list}}. Returns id -> point or vertex."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise CrowdfaceError(f"--hints {path}: cannot read it ({exc})") from None
    except json.JSONDecodeError as exc:
        raise CrowdfaceError(f"--hints {path}: not JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("landmarks"), dict) or not doc["landmarks"]:
        raise CrowdfaceError(f"--hints {path}: needs an object 'landmarks' naming at least one landmark, "
                             'e.g. {"landmarks": {"prn": [0, 12.5, 11.0], "en_l": {"vertex": 4211}}}')
    out: dict[str, np.ndarray | int] = {}
    for lid, value in doc["landmarks"].items():
        where = f"--hints {path}: landmarks.{lid}"
        if lid not in known:
            raise CrowdfaceError(f"{where}: no such landmark (known: {', '.join(sorted(known))})")
        if isinstance(value, dict) and set(value) == {"vertex"}:
            v = value["vertex"]
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n_vertices:
                raise CrowdfaceError(f"{where}.vertex: must be a vertex index 0..{n_vertices - 1}, got {v!r}")
            out[lid] = v
        elif (isinstance(value, list) and len(value) == 3
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
              and np.isfinite(value).all()):
            out[lid] = np.array(value, dtype=float)
        else:
            raise CrowdfaceError(f"{where}: must be [x, y, z] (the OBJ's units and axes) or {{\"vertex\": K}}, "
                                 f"got {value!r}")
    return out


# --------------------------------------------------------------------------- geometry helpers

def closest_points_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point of each triangle (a, b, c) to each point (all (N, 3)); returns the points
    and barycentric weights (N, 3). Ericson, Real-Time Collision Detection, 5.1.5."""
    ab, ac, ap = b - a, c - a, points - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = points - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = points - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    n = len(points)
    w = np.zeros((n, 3))
    done = np.zeros(n, bool)

    def put(mask, weights):
        nonlocal done
        m = mask & ~done
        w[m] = weights[m] if weights.ndim == 2 else weights
        done |= m

    eps = 1e-30
    put((d1 <= 0) & (d2 <= 0), np.array([1.0, 0, 0]))
    put((d3 >= 0) & (d4 <= d3), np.array([0, 1.0, 0]))
    put((d6 >= 0) & (d5 <= d6), np.array([0, 0, 1.0]))
    t = d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, eps)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t, t, 0 * t], 1))
    t = d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, eps)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t, 0 * t, t], 1))
    den = (d4 - d3) + (d5 - d6)
    t = (d4 - d3) / np.where(np.abs(den) > eps, den, eps)
    put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), np.stack([0 * t, 1 - t, t], 1))
    s = va + vb + vc
    s = np.where(np.abs(s) > eps, s, eps)
    put(np.ones(n, bool), np.stack([va / s, vb / s, vc / s], 1))
    w = np.clip(w, 0.0, 1.0)
    w /= w.sum(1, keepdims=True)
    return w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c, w


class Surface:
    """A triangle soup with a closest-point query (k nearest centroids, then exact)."""

    def __init__(self, positions: np.ndarray, triangles: np.ndarray):
        self.positions, self.triangles = positions, triangles
        self.centroids = positions[triangles].mean(1)
        self.normals = unit_vectors(triangle_normals(positions, triangles))
        self.tree = cKDTree(self.centroids)

    def closest(self, points: np.ndarray, k: int = 8):
        k = min(k, len(self.triangles))
        _, cand = self.tree.query(points, k=k)
        cand = cand.reshape(len(points), k)
        tris = self.triangles[cand.ravel()]
        p = np.repeat(points, k, axis=0)
        q, w = closest_points_on_triangles(p, self.positions[tris[:, 0]], self.positions[tris[:, 1]],
                                           self.positions[tris[:, 2]])
        d = np.linalg.norm(q - p, axis=1).reshape(len(points), k)
        best = d.argmin(1)
        rows = np.arange(len(points)) * k + best
        face = cand[np.arange(len(points)), best]
        return q[rows], w[rows], face, d[np.arange(len(points)), best]


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """Similarity (s, R, t) minimising sum w |s R src + t - dst|^2 (Umeyama 1991)."""
    w = np.ones(len(src)) if weights is None else weights
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1
    rot = u @ np.diag(d) @ vt
    var = w @ (xs ** 2).sum(1)
    s = float((sig * d).sum() / var)
    return s, rot, mu_d - s * rot @ mu_s


# --------------------------------------------------------------------------- the default head

@dataclass
class Template:
    positions: np.ndarray  # (n, 3) mm, default head frame
    triangles: np.ndarray  # (T, 3) into positions
    laplacian: sp.csr_matrix  # degree-normalised graph Laplacian (n, n)
    landmarks: dict[str, tuple[np.ndarray, np.ndarray]]  # id -> (template vertex ids, weights)
    landmark_part: dict[str, str]  # id -> "skin" or "eye"
    how: dict[str, str]
    skin: np.ndarray  # (n,) True for the skin's vertices (the rest are the eyeballs')


def default_template() -> Template:
    base = load_base_mesh()
    P, n_skin = base.positions, base.skin_vertex_count
    lm = base.landmark_positions()
    floor = lm["gn"][1] - NECK_BELOW_GN_MM
    tris = base.triangles
    skin_tris = tris[(tris < n_skin).all(1) & (P[tris][:, :, 1] > floor).all(1)]
    eye_verts = np.concatenate(list(base.rigid_parts.values()))
    eye_tris = tris[np.isin(tris, eye_verts).all(1)]
    used_tris = np.concatenate([skin_tris, eye_tris])
    keep = np.unique(used_tris)
    new = np.full(len(P), -1)
    new[keep] = np.arange(len(keep))
    T = new[used_tris]
    n = len(keep)
    edges = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(float)
    deg = np.asarray(adj.sum(1)).ravel()
    lap = sp.identity(n, format="csr") - sp.diags(1.0 / np.maximum(deg, 1)) @ adj
    landmarks, part = {}, {}
    doc = json.loads(base.landmark_file.read_text(encoding="utf-8"))
    how = {k: v.get("how", "") for k, v in doc["landmarks"].items()}
    eye_set = set(eye_verts.tolist())
    for lid, l in base.landmarks.items():
        if (new[l.vertices] < 0).any():
            raise CrowdfaceError(f"internal: landmark {lid} lies outside the default head's template")
        landmarks[lid] = (new[l.vertices], l.weights)
        part[lid] = "eye" if set(l.vertices.tolist()) <= eye_set else SKIN_PART
    skin = np.zeros(n, bool)
    skin[np.unique(new[skin_tris])] = True
    return Template(P[keep], T, lap.tocsr(), landmarks, part, how, skin)


# --------------------------------------------------------------------------- the target

@dataclass
class Target:
    obj: ObjMesh
    triangles: np.ndarray  # (T, 3) OBJ vertex indices (fan triangulation), zero-area ones left out
    triangle_group: np.ndarray  # (T,) OBJ group index
    degenerate: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))  # the zero-area ones


def head_sized_pieces(target: Target, mm: float) -> list[tuple[np.ndarray, list[str], float]]:
    """The target's connected pieces (through shared vertices) big enough to be a head (HEAD_MIN_MM):
    (triangle indices, their groups, extent mm) each, largest first."""
    T = target.triangles
    n = len(target.obj.positions)
    edges = np.concatenate([T[:, [0, 1]], T[:, [1, 2]]])
    _k, label = connected_components(sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)),
                                     directed=False)
    piece = label[T[:, 0]]
    out = []
    for c in np.unique(piece):
        tris = np.flatnonzero(piece == c)
        verts = np.unique(T[tris])
        extent = float((target.obj.positions[verts].max(0) - target.obj.positions[verts].min(0)).max()) * mm
        if extent >= HEAD_MIN_MM:
            groups = sorted({target.obj.group_names[g] for g in np.unique(target.triangle_group[tris])})
            out.append((tris, groups, extent))
    return sorted(out, key=lambda x: -len(x[0]))


def read_target(path: Path) -> Target:
    obj = read_obj(path)
    tris = fan_triangulate(obj.faces)
    groups = np.repeat(obj.face_groups, [len(f) - 2 for f in obj.faces])
    P = obj.positions
    area = np.linalg.norm(np.cross(P[tris[:, 1]] - P[tris[:, 0]], P[tris[:, 2]] - P[tris[:, 0]]), axis=1)
    extent = float((P.max(0) - P.min(0)).max())
    if extent <= 0 or area.max() == 0:
        raise CrowdfaceError(f"{path}: the mesh is degenerate (all its triangles have zero area); "
                             "nothing to fit a head to")
    good = area > DEGENERATE_AREA_FRACTION * max(area.max(), 1e-300)
    return Target(obj, tris[good], groups[good], tris[~good])


def detect_unit(sides: np.ndarray) -> tuple[str, str]:
    """The unit that makes the bounding box's sides (file units) a head, or a body when its shape
    is a body's (BODY_SHAPE_RATIO): the size ranges alone overlap across units (a 1.8 m body in
    m reads as a 180 mm head in dm)."""
    extent = float(max(sides))
    body = min(sides) / max(extent, 1e-300) < BODY_SHAPE_RATIO
    kinds = (("whole body", BODY_MM), ("head", (HEAD_MIN_MM, HEAD_MAX_MM))) if body else \
        (("head", (HEAD_MIN_MM, HEAD_MAX_MM)), ("whole body", BODY_MM))
    for kind, (lo, hi) in kinds:
        for unit in ("mm", "cm", "m", "dm"):
            size = extent * UNITS_MM[unit]
            if lo <= size <= hi:
                return unit, f"detected: its largest extent, {extent:g} units, is a {kind} ({size:.0f} mm) in {unit}"
    raise CrowdfaceError(f"cannot tell the mesh's unit: its largest extent is {extent:g} units, which is neither "
                         f"a head ({HEAD_MIN_MM:.0f}-{HEAD_MAX_MM:.0f} mm) nor a body "
                         f"({BODY_MM[0]:.0f}-{BODY_MM[1]:.0f} mm) in mm, cm, dm or m; give --unit")


def frame_from_flags(up: str | None, front: str | None) -> np.ndarray | None:
    """Rotation from the target's file axes to Y up, Z forward, from --up/--front, or None."""
    if up is None and front is None:
        return None
    if up is None or front is None:
        raise CrowdfaceError("--up and --front go together (for example --up y --front +z)")
    key = lambda s: s if s[:1] in ("+", "-") else "+" + s  # noqa: E731
    try:
        (ua, us), (fa, fs) = AXES[key(up.lower())], AXES[key(front.lower())]
    except KeyError:
        raise CrowdfaceError(f"--up/--front take +x, -x, +y, -y, +z or -z, got {up!r} and {front!r}") from None
    if ua == fa:
        raise CrowdfaceError(f"--up {up} and --front {front} are the same axis")
    u, f = np.zeros(3), np.zeros(3)
    u[ua], f[fa] = us, fs
    x = np.cross(u, f)  # the subject's left = up x front in a right-handed frame
    return np.stack([x, u, f])  # rows: where each file axis goes


# --------------------------------------------------------------------------- fitting

def _rotation_search(src: np.ndarray, centre: np.ndarray, points: np.ndarray, scale: float,
                     rotations: np.ndarray) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Score every rotation of the template (about its centroid, put on the target's) by the
    capped mean squared distance of its points to the target's vertices; best first."""
    tree = cKDTree(points)
    mu_q = points.mean(0)
    c = scale * (src - centre)
    out = []
    for chunk in np.array_split(np.arange(len(rotations)), max(1, len(rotations) // 500)):
        moved = np.einsum("rij,nj->rni", rotations[chunk], c) + mu_q
        d, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=SEARCH_CAP_MM)
        score = (np.minimum(d, SEARCH_CAP_MM) ** 2).reshape(len(chunk), -1).mean(1)
        out += [(float(sc), rotations[r], mu_q - scale * rotations[r] @ centre) for sc, r in zip(score, chunk)]
    return sorted(out, key=lambda x: x[0])


def _skew_exp(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _rigid_icp(src: np.ndarray, surface: Surface, s: float, R: np.ndarray, t: np.ndarray, steps: int,
               free_scale: bool = True):
    """Point-to-plane similarity ICP of template points onto the target surface (mm, target
    frame); pairs farther than OUTLIER_MEDIAN_FACTOR x the median distance are left out.
    Returns (s, R, t, RMS of the kept pairs, share of points kept)."""
    kept = np.ones(len(src), bool)
    for _ in range(steps):
        y = s * src @ R.T + t
        q, _w, face, d = surface.closest(y, k=4)
        n = surface.normals[face]
        kept = d <= max(OUTLIER_MEDIAN_FACTOR * np.median(d), RIGID_MIN_CUTOFF_MM)
        c = y[kept].mean(0)
        yc = y[kept] - c
        nk = n[kept]
        cols = [np.cross(yc, nk), nk] + ([np.einsum("ij,ij->i", yc, nk)[:, None]] if free_scale else [])
        A = np.hstack(cols)
        b = np.einsum("ij,ij->i", q[kept] - y[kept], nk)
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        dR = _skew_exp(x[:3])
        ds = float(np.exp(x[6])) if free_scale else 1.0
        R = dR @ R
        t = ds * dR @ (t - c) + c + x[3:6]
        s *= ds
        if np.linalg.norm(x[:3]) < 1e-6 and np.linalg.norm(x[3:6]) < 1e-4:
            break
    y = s * src @ R.T + t
    _q, _w, _f, d = surface.closest(y, k=4)
    kept = d <= max(OUTLIER_MEDIAN_FACTOR * np.median(d), RIGID_MIN_CUTOFF_MM)
    return s, R, t, float(np.sqrt(np.mean(d[kept] ** 2))), float(kept.mean())


def _nonrigid(tpl: Template, surface: Surface, X: np.ndarray, hints: dict | None = None):
    """Laplacian-regularised closest-point registration of template positions X (mm, target
    frame); each hint (id -> mm point) pulls its landmark's template point there."""
    n = len(X)
    L = tpl.laplacian
    LtL = (L.T @ L).tocsc()
    ids = list(hints or {})
    H = sp.csr_matrix((np.concatenate([tpl.landmarks[k][1] for k in ids]) if ids else [],
                       (np.repeat(np.arange(len(ids)), [len(tpl.landmarks[k][0]) for k in ids]),
                        np.concatenate([tpl.landmarks[k][0] for k in ids]) if ids else [])),
                      shape=(len(ids), n))
    HtH = (HINT_WEIGHT * H.T @ H).tocsc()
    pull = HINT_WEIGHT * H.T @ (np.array([hints[k] for k in ids]).reshape(-1, 3) - H @ X)
    corner_sum = vertex_normal_sum(tpl.triangles, n)
    ok = np.zeros(n, bool)
    D = np.zeros_like(X)
    for alpha in STIFFNESS_SCHEDULE:
        for _ in range(NONRIGID_STEPS):
            Y = X + D
            q, _w, face, d = surface.closest(Y, k=8)
            nrm = unit_vectors(corner_sum @ triangle_normals(Y, tpl.triangles))
            cos = np.abs(np.einsum("ij,ij->i", nrm, surface.normals[face]))
            ok = ((d < NONRIGID_MAX_MM) & (d < max(OUTLIER_MEDIAN_FACTOR * np.median(d), NONRIGID_MIN_CUTOFF_MM))
                  & (cos > NORMAL_COS_MIN))
            A = (sp.diags(ok.astype(float)) + alpha * LtL + HtH).tocsc()
            rhs = (q - X) * ok[:, None] + pull
            solve = spla.factorized(A)
            D = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
    Y = X + D
    _q, _w, _face, d = surface.closest(Y, k=8)
    rms = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
    return Y, ok, rms


def _group_vertex_tree(cache: dict, target: Target, points: np.ndarray, group: int) -> tuple[cKDTree, np.ndarray]:
    """A KD-tree of `points` at the vertices of OBJ group `group`'s triangles, and those vertices
    (built once per group into `cache`)."""
    if group not in cache:
        verts = np.unique(target.triangles[target.triangle_group == group])
        cache[group] = (cKDTree(points[verts]), verts)
    return cache[group]


class _Extremes:
    """Landmarks defined as extremes (EXTREMES) put on the target's own extreme vertex near their
    registered point, when the fit left them clearly short of it (EXTREME_MIN_GAIN_MM)."""

    def __init__(self, P: np.ndarray, target: Target, s: float, R: np.ndarray, t: np.ndarray, g: np.ndarray):
        self.Pd = (P - t) @ R / s  # the target in the default head's frame and mm
        self.g = (g - t) @ R / s
        self.target, self.s, self.R, self.t = target, s, R, t
        self.groups: dict[int, tuple[cKDTree, np.ndarray]] = {}

    def refine(self, lid: str, point: np.ndarray, group: int) -> tuple[int, float, float] | None:
        tree, verts = _group_vertex_tree(self.groups, self.target, self.Pd, group)
        here = (point - self.t) @ self.R / self.s
        direction, midline = EXTREMES[lid]
        cand = verts[tree.query_ball_point(here, EXTREME_RADIUS_MM)]
        if midline:
            cand = cand[np.abs(self.Pd[cand, 0] - here[0]) < EXTREME_MIDLINE_MM]
        if not len(cand):
            return None
        if direction == "from g":
            score, at = np.linalg.norm(self.Pd[cand] - self.g, axis=1), np.linalg.norm(here - self.g)
        else:
            score, at = self.Pd[cand] @ np.array(direction, float), here @ np.array(direction, float)
        best = int(np.argmax(score))
        gain = float(score[best] - at)
        if gain < EXTREME_MIN_GAIN_MM:
            return None
        return int(cand[best]), gain, float(np.linalg.norm(self.Pd[cand[best]] - here))


class _MarginSnap:
    """Margin landmarks onto a target vertex on their side of the fissure (MARGIN_CODES).

    Target vertices are matched to the registered template's nearest skin vertex; sides are told
    apart by distance along the template's edges (the default's skin goes round a fissure)."""

    def __init__(self, tpl: Template, Y: np.ndarray, P: np.ndarray, target: Target, s: float):
        self.tpl, self.P, self.s = tpl, P, s
        skin_ids = np.flatnonzero(tpl.skin)
        self.skin_ids = skin_ids
        self.skin_tree = cKDTree(Y[skin_ids])
        T = tpl.triangles
        e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
        length = np.linalg.norm(Y[e[:, 0]] - Y[e[:, 1]], axis=1) / s  # default head mm
        n = len(Y)
        self.graph = sp.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        self.graph = self.graph.maximum(self.graph.T)
        self.target = target
        self.vertex_tree: dict[int, tuple[cKDTree, np.ndarray]] = {}

    def template_vertex(self, points: np.ndarray) -> np.ndarray:
        return self.skin_ids[self.skin_tree.query(points)[1]]

    def snap(self, lid: str, point: np.ndarray, group: int) -> int | None:
        """The nearest target vertex (of `group`, the carrying triangle's) on the landmark's side."""
        tree, verts = _group_vertex_tree(self.vertex_tree, self.target, self.P, group)
        k = min(SNAP_CANDIDATES, len(verts))
        _d, cand = tree.query(point, k=k)
        cand = verts[np.atleast_1d(cand)]
        own = self.tpl.landmarks[lid][0]
        along = dijkstra(self.graph, indices=own, limit=SNAP_MAX_MM).min(0)
        for v in cand:
            if np.linalg.norm(self.P[v] - point) > SNAP_NEAR_MM * self.s:
                break
            if along[self.template_vertex(self.P[v][None])[0]] <= SNAP_MAX_MM:
                return int(v)
        return None

    def spans_fissure(self, tri: np.ndarray) -> bool:
        m = self.template_vertex(self.P[tri])
        along = dijkstra(self.graph, indices=m)[:, m]
        apart = np.linalg.norm(self.P[tri][:, None] - self.P[tri][None], axis=2) / self.s
        return bool((along > FISSURE_DETOUR * apart + FISSURE_SLACK_MM).any())


def prepare_landmarks(mesh_path: Path, unit: str | None = None, up: str | None = None, front: str | None = None,
                      hints_path: Path | None = None, skin_group: str | None = None,
                      named_parts: dict[str, list[str]] | None = None) -> Prepared:
    """Register the default head to `mesh_path` and build its landmark file (see the module doc).

    `hints_path` (read_hints) places some landmarks by hand: three or more give the similarity
    alignment (Umeyama) instead of the rotation search; every hint pulls its landmark in the
    non-rigid fit (HINT_WEIGHT) and is written where it was given. `skin_group` names the OBJ
    group to fit when the file holds several head-sized pieces. `named_parts` (kind -> OBJ groups,
    kinds NAMED_PART_KINDS) says what a group is where the fit and its name cannot: a named
    eyeball follows the pupil nearer to it."""
    t0 = time.perf_counter()
    mesh_path = Path(mesh_path)
    target = read_target(mesh_path)
    P_file = target.obj.positions
    faced = P_file[np.unique(target.triangles)]  # a vertex no face uses says nothing of the size
    sides = faced.max(0) - faced.min(0)
    extent = float(sides.max())
    if unit is None:
        unit, unit_how = detect_unit(sides)
    else:
        if unit not in UNITS_MM:
            raise CrowdfaceError(f"--unit takes {', '.join(UNITS_MM)}, got {unit!r}")
        size = extent * UNITS_MM[unit]
        if not (HEAD_MIN_MM <= size <= HEAD_MAX_MM or BODY_MM[0] <= size <= BODY_MM[1]):
            raise CrowdfaceError(f"--unit {unit}: the mesh would then be {size:.0f} mm across, neither a head "
                                 f"({HEAD_MIN_MM:.0f}-{HEAD_MAX_MM:.0f} mm) nor a body ({BODY_MM[0]:.0f}-"
                                 f"{BODY_MM[1]:.0f} mm)")
        unit_how = "given with --unit"
    mm = UNITS_MM[unit]
    P = P_file * mm
    notes: list[str] = []

    tpl = default_template()
    given = read_hints(hints_path, len(P), set(tpl.landmarks)) if hints_path is not None else {}
    hints = {k: (P[v] if isinstance(v, int) else v * mm) for k, v in given.items()}  # mm, file frame
    full = Surface(P, target.triangles)
    check_hints(hints, full, hints_path)
    rng = np.random.default_rng(RIGID_SEED)
    sample = rng.choice(len(tpl.positions), size=min(RIGID_SAMPLES, len(tpl.positions)), replace=False)
    src = tpl.positions[sample]

    flags_frame = frame_from_flags(up, front)
    if skin_group is not None:
        if skin_group not in target.obj.group_names:
            raise CrowdfaceError(f"--skin-group {skin_group!r}: {mesh_path} has no such group (it has "
                                 f"{', '.join(target.obj.group_names)})")
        chosen = target.triangle_group == target.obj.group_names.index(skin_group)
        tris = target.triangles[chosen]
    else:
        pieces = head_sized_pieces(target, mm)
        if len(pieces) > 1:
            listed = "; ".join(f"{len(t)} triangles, {e:.0f} mm, group(s) {', '.join(g)}" for t, g, e in pieces)
            raise CrowdfaceError(f"{mesh_path}: {len(pieces)} separate head-sized pieces of mesh ({listed}): "
                                 "name the head's group with --skin-group, or keep one head in the file")
        tris = target.triangles
    candidates = []  # (surface triangles, start rotations)
    if extent * mm > HEAD_MAX_MM and (skin_group is None or np.ptp(P[np.unique(tris)], 0).max() > HEAD_MAX_MM):
        if flags_frame is not None:
            ups = [flags_frame[1]]
        else:  # a body's longest principal axis is its height; the head is at one end or the other
            c = P - P.mean(0)
            axis = np.linalg.eigh(c.T @ c)[1][:, -1]
            ups = [axis, -axis]
        for u in ups:
            h = P @ u
            keep = (h[tris] > h[tris].max() - HEAD_CROP_MM).all(1)
            if keep.sum() >= 4:
                candidates.append(tris[keep])
        notes.append(f"the mesh is a whole body ({extent * mm:.0f} mm): fitted to its top {HEAD_CROP_MM:.0f} mm")
    else:
        candidates.append(tris)

    best = None
    for ctris in candidates:
        Q = P[np.unique(ctris)]
        surface = Surface(P, ctris)
        centre = tpl.positions.mean(0)
        if len(hints) >= 3:
            ids = list(hints)
            a = np.array([(tpl.positions[tpl.landmarks[k][0]] * tpl.landmarks[k][1][:, None]).sum(0) for k in ids])
            starts = [umeyama(a, np.array([hints[k] for k in ids]))]
        else:
            size_t = np.sqrt(((tpl.positions - centre) ** 2).sum(1).mean())
            size_q = np.sqrt(((Q - Q.mean(0)) ** 2).sum(1).mean())
            s0 = size_q / size_t
            if flags_frame is not None:  # the given frame, tilted by up to about SEARCH_TILT_DEG
                rots = Rotation.from_rotvec(np.radians(SEARCH_TILT_DEG) * rng.uniform(-1, 1, (SEARCH_ROTATIONS // 8, 3)))
                rots = np.concatenate([flags_frame.T[None], rots.as_matrix() @ flags_frame.T])
            else:
                rots = Rotation.random(SEARCH_ROTATIONS, random_state=RIGID_SEED).as_matrix()
            search = _rotation_search(src[:SEARCH_SAMPLES], centre, Q, s0, rots)
            starts = [(s0, R, t) for _sc, R, t in search[:SEARCH_KEEP]]
        for s, R, t in starts:
            fit = _rigid_icp(src, surface, s, R, t, RIGID_SEARCH_STEPS, free_scale=False)
            fit = _rigid_icp(src, surface, *fit[:3], RIGID_REFINE_STEPS)
            # A start that ends at an implausible scale fitted the wrong thing (the head into
            # the neck); it cannot win. Otherwise the closest fit of the most points wins.
            score = fit[3] / max(fit[4], 1e-9) if SCALE_RANGE[0] <= fit[0] <= SCALE_RANGE[1] else np.inf
            if best is None or score < best[0]:
                best = (score, fit, surface, ctris)
    if best is None:
        raise CrowdfaceError(f"{mesh_path}: no face found: nothing of the mesh is left to fit a head to")
    _score, (s, R, t, rms_rigid, share), surface, ctris = best
    if flags_frame is not None and rotation_angle_deg(R.T @ flags_frame.T) > SEARCH_TILT_DEG + FLAGS_SLACK_DEG:
        raise CrowdfaceError(f"--up {up} --front {front}: the best fit of the head is "
                             f"{rotation_angle_deg(R.T @ flags_frame.T):.0f} degrees from those axes; are they the file's? "
                             "(leave both out to have them found)")
    # s maps default-head mm to target mm; the head's size relative to the default is s.
    if not SCALE_RANGE[0] <= s <= SCALE_RANGE[1]:
        raise CrowdfaceError(
            f"{mesh_path}: no face found: the default head fits this mesh only at {s:.2f} times its size "
            f"(in {unit}); is it a head, and in {unit}? (--unit)")

    X = s * tpl.positions @ R.T + t  # template in the target's mm frame
    Y, ok, rms = _nonrigid(tpl, surface, X, hints)
    if ok.mean() < FACE_MIN_MATCHED or rms_rigid > FACE_MAX_RMS_MM:
        raise CrowdfaceError(
            f"{mesh_path}: no face found: after the best fit only {ok.mean():.0%} of the default head lies on the "
            f"mesh (RMS {rms_rigid:.1f} mm); is it a head, and in {unit}? (--unit, --up, --front)")

    # ---- transfer ----
    ids = list(tpl.landmarks)
    reg = np.array([(Y[tpl.landmarks[k][0]] * tpl.landmarks[k][1][:, None]).sum(0) for k in ids])
    q, w, face, d = full.closest(reg, k=CANDIDATE_TRIANGLES)
    # The skin is the group most skin landmarks land on; a skin landmark goes on the skin even
    # where an eyeball lies nearer (the lid corners sit over the globe, a fraction of a mm away).
    tri_group = target.triangle_group
    skin_ids = [i for i, k in enumerate(ids) if tpl.landmark_part[k] == SKIN_PART]
    skin_index = (target.obj.group_names.index(skin_group) if skin_group is not None
                  else int(np.bincount(tri_group[face[skin_ids]], minlength=len(target.obj.group_names)).argmax()))
    on_skin = np.flatnonzero(tri_group == skin_index)
    skin_surface = Surface(P, target.triangles[on_skin])
    _q, w[skin_ids], f_skin, d[skin_ids] = skin_surface.closest(reg[skin_ids], k=CANDIDATE_TRIANGLES)
    face[skin_ids] = on_skin[f_skin]
    support_tree = cKDTree(Y)
    margin = _MarginSnap(tpl, Y, P, target, s)
    extremes = _Extremes(P, target, s, R, t, reg[ids.index("g")])
    group_names = target.obj.group_names
    landmarks, unsure, residual = {}, [], {}
    for i, lid in enumerate(ids):
        tri = target.triangles[face[i]]
        weights = [round(float(x), 6) for x in w[i]]
        weights[0] = round(1.0 - weights[1] - weights[2], 6)
        residual[lid] = float(d[i])
        near = support_tree.query_ball_point(reg[i], SUPPORT_RADIUS_MM)
        support = float(ok[near].mean()) if near else 0.0
        why = []
        if d[i] > RESIDUAL_UNSURE_MM * s:
            why.append(f"{d[i] / s:.1f} mm from the mesh after the fit (over {RESIDUAL_UNSURE_MM} mm)")
        if support < SUPPORT_UNSURE:
            why.append(f"only {support:.0%} of the default head within {SUPPORT_RADIUS_MM:.0f} mm found the mesh")
        entry = {"vertices": [int(v) for v in tri], "weights": weights,
                 "how": f"registered from the default head ({tpl.how.get(lid, '')}); "
                        f"{d[i]:.2f} mm to the surface"}
        if lid in given:
            entry = hinted_entry(given[lid], hints[lid], skin_surface if tpl.landmark_part[lid] == SKIN_PART else full)
            why = []
        elif lid in EXTREMES and (v := extremes.refine(lid, reg[i], int(target.triangle_group[face[i]]))):
            v, gain, moved = v
            entry = {"vertex": v, "how": f"registered from the default head ({tpl.how.get(lid, '')}), then moved "
                                         f"{moved:.1f} mm to the target's own extreme ({gain:.1f} mm further out)"}
        elif lid.split("_")[0] in MARGIN_CODES and tpl.landmark_part[lid] == SKIN_PART:
            v = margin.snap(lid, reg[i], int(target.triangle_group[face[i]]))
            if v is not None:
                entry = {"vertex": v, "how": f"registered from the default head ({tpl.how.get(lid, '')}); "
                                             f"snapped to the margin's vertex {np.linalg.norm(P[v] - reg[i]):.2f} mm "
                                             "from the registered point"}
            else:
                why.append(f"the mesh has no vertex at this margin point (none within {SNAP_NEAR_MM} mm on its "
                           "side of the fissure): a surface point there moves with the triangle's corners")
                if margin.spans_fissure(tri):
                    why.append("its triangle bridges the fissure (corners on both lids or lips): the rig would "
                               "pull them apart")
        landmarks[lid] = entry
        if why:
            unsure.append((lid, "; ".join(why)))

    check_face_region(target, P, landmarks, reg, ids, tpl, mesh_path)

    # ---- groups and parts ----
    rigid, follow, eye_groups = [], {}, []
    for i, lid in enumerate(ids):
        if tpl.landmark_part[lid] != "eye":
            continue
        g = int(tri_group[face[i]])
        if g == skin_index:
            unsure.append((lid, f"lands on the skin group '{group_names[g]}': the mesh has no separate eyeball "
                                "group, so the eye will not move rigidly"))
        elif group_names[g] not in rigid:
            rigid.append(group_names[g])
            follow[group_names[g]] = [lid]
            eye_groups.append(group_names[g])
        elif follow[group_names[g]][0][-2:] != lid[-2:]:
            raise CrowdfaceError(
                f"{mesh_path}: both eyes' landmarks ({follow[group_names[g]][0]} and {lid}) lie on the group "
                f"'{group_names[g]}': its two eyeballs would move as one, and the distance between the pupils could "
                "not change; put each eyeball in an OBJ group of its own")
    present = sorted(set(tri_group.tolist()))
    keep = [group_names[g] for g in present if g != skin_index]
    parts: dict[str, list[str]] = {}
    if eye_groups:
        parts["eye"] = eye_groups
    for g in keep:
        low = g.lower()
        for part, words in (("lashes", ("lash",)), ("teeth", ("teeth", "tooth")), ("tongue", ("tongue",))):
            if g not in eye_groups and any(wd in low for wd in words):
                parts.setdefault(part, []).append(g)
    if named_parts:
        pupils = {k: reg[ids.index(k)] for k in ids if tpl.landmark_part[k] == "eye"}
        _name_parts(named_parts, target, P, skin_index, pupils, parts, rigid, follow, keep, mesh_path)

    # One entry per landmark, its reasons joined (a pupil can be both far from the mesh and on the skin).
    reasons: dict[str, list[str]] = {}
    for lid, why in unsure:
        reasons.setdefault(lid, []).append(why)
    unsure = [(lid, "; ".join(whys)) for lid, whys in reasons.items()]
    seconds = time.perf_counter() - t0
    rotation = R.T  # file axes -> default frame (R maps default -> file)
    doc = {
        "format": LANDMARK_FORMAT,
        "name": f"{mesh_path.stem} (prepared by crowdface base-mesh prepare)",
        "mesh": mesh_path.name,
        "mesh_unit_mm": mm,
        "axes": "Y up, Z forward (out of the face), +X toward the subject's left",
        "vertex_numbering": "0-based indices into the OBJ file's vertex list",
        "skin_group": group_names[skin_index],
        "keep_groups": keep,
        "rigid_groups": rigid,
        "rigid_follow": follow,
        "parts": parts,
        "generated_by": "crowdface base-mesh prepare",
        "registration": {
            "unit": unit, "unit_how": unit_how,
            "rotation_to_y_up_z_forward": np.round(rotation, 6).tolist(),
            "head_scale_vs_default": round(float(s), 4),
            "rms_mm": round(rms, 3),
            "unsure": dict(unsure),
        },
        "landmarks": landmarks,
    }
    return Prepared(doc, unsure, unit, unit_how, rotation, float(s), rms, residual, seconds, notes, tuple(given))


NAMED_PART_KINDS = ("eye", "teeth", "tongue", "lashes")


def _name_parts(named: dict[str, list[str]], target: Target, P: np.ndarray, skin_index: int, pupils: dict,
                parts: dict, rigid: list, follow: dict, keep: list, mesh_path: Path) -> None:
    """Groups the user named with --part, in place of what was found for them."""
    names = target.obj.group_names
    for kind, groups in named.items():
        if kind not in NAMED_PART_KINDS:
            raise CrowdfaceError(f"--part {kind}=...: the kinds are {', '.join(NAMED_PART_KINDS)}")
        for g in groups:
            if g not in names or not (target.triangle_group == names.index(g)).any():
                raise CrowdfaceError(f"--part {kind}={g}: {mesh_path} has no group {g!r} with faces (it has "
                                     f"{', '.join(names)})")
            if names.index(g) == skin_index:
                raise CrowdfaceError(f"--part {kind}={g}: {g!r} is the skin the landmarks lie on")
    for kind, groups in named.items():
        for g in groups:
            for found in parts.values():
                if g in found:
                    found.remove(g)
            if g in rigid:
                rigid.remove(g)
                follow.pop(g)
            if g not in keep:
                keep.append(g)
            if kind == "eye":
                centre = P[np.unique(target.triangles[target.triangle_group == names.index(g)])].mean(0)
                lid = min(pupils, key=lambda k: np.linalg.norm(pupils[k] - centre))
                if any(lid in leaders for leaders in follow.values()):
                    raise CrowdfaceError(f"--part eye={g}: the eyeball nearest {lid} is already "
                                         f"{next(h for h, ls in follow.items() if lid in ls)!r}; name one per eye")
                rigid.append(g)
                follow[g] = [lid]
            parts.setdefault(kind, []).append(g)
    for kind in [k for k, v in parts.items() if not v]:
        del parts[kind]


def _support(entry: dict) -> set[int]:
    return {entry["vertex"]} if "vertex" in entry else set(entry["vertices"])


def check_face_region(target: Target, P: np.ndarray, landmarks: dict, points: np.ndarray, ids: list[str],
                      tpl: "Template", mesh_path: Path) -> None:
    """Refuse a face the rig cannot deform well: degenerate or non-manifold triangles within
    FACE_REGION_MM of a measured landmark, or a mesh too coarse to keep measured landmarks apart
    (COARSE_PAIR_MM)."""
    from crowdface.anthropometry.measurements import load_measurement_set

    used = [k for k in ids if k in set(load_measurement_set().used_landmarks) and tpl.landmark_part[k] == SKIN_PART]
    where = cKDTree(points[[ids.index(k) for k in used]])
    bad = target.degenerate[where.query(P[target.degenerate].mean(1))[0] < FACE_REGION_MM] \
        if len(target.degenerate) else target.degenerate
    if len(bad):
        raise CrowdfaceError(f"{mesh_path}: {len(bad)} zero-area triangle(s) in the face (the first has OBJ vertices "
                             f"{', '.join(str(v + 1) for v in bad[0])}): merge doubled vertices and remove them")
    T = target.triangles
    edges = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    fins = unique[count > 2]
    if len(fins):
        mid = P[fins].mean(1)
        in_face = where.query(mid)[0] < FACE_REGION_MM
        if in_face.any():
            a, b = fins[in_face][0]
            raise CrowdfaceError(f"{mesh_path}: {int(in_face.sum())} non-manifold edge(s) in the face, shared by more "
                                 f"than two triangles (the first between OBJ vertices {a + 1} and {b + 1}): the rig "
                                 "needs a surface there; remove the extra faces")
    support = {k: _support(landmarks[k]) for k in used}
    pos = dict(zip(ids, points))
    coarse = []
    for i, a in enumerate(used):
        for b in used[i + 1:]:
            d = float(np.linalg.norm(pos[a] - pos[b]))
            if d > COARSE_PAIR_MM and len(support[a] & support[b]) >= 2:
                coarse.append((d, a, b))
    if coarse:
        # The tightest pair sets the edge length the face needs: two points on triangles that
        # share an edge lie at most about two edge lengths apart.
        d, a, b = min(coarse)
        verts = sorted(support[a] | support[b])
        local = max(float(np.linalg.norm(P[u] - P[v])) for u, v in itertools.combinations(verts, 2))
        pairs = ", ".join(f"{x}-{y} ({dd:.0f} mm)" for dd, x, y in sorted(coarse)[:6])
        raise CrowdfaceError(
            f"{mesh_path}: too coarse to carry the landmarks: {len(coarse)} pair(s) of measured landmarks more than "
            f"{COARSE_PAIR_MM:.0f} mm apart lie on triangles sharing an edge, so the rig cannot move them apart "
            f"({pairs}{', ...' if len(coarse) > 6 else ''}). The face needs edges under {d / 2:.1f} mm (half of "
            f"{a}-{b}, {d:.1f} mm; its edges there reach {local:.1f} mm): subdivide it and prepare it again")


def hinted_entry(given: np.ndarray | int, point_mm: np.ndarray, surface: "Surface") -> dict:
    """A hinted landmark as the file writes it: the given vertex, or the given point put on
    the nearest triangle."""
    if isinstance(given, int):
        return {"vertex": given, "how": "given as a hint (vertex)"}
    _q, w, face, d = surface.closest(point_mm[None], k=CANDIDATE_TRIANGLES)
    weights = [round(float(x), 6) for x in w[0]]
    weights[0] = round(1.0 - weights[1] - weights[2], 6)
    return {"vertices": [int(v) for v in surface.triangles[face[0]]], "weights": weights,
            "how": f"given as a hint (a point {d[0]:.2f} mm from the surface)"}


# A file whose axes are within this of Y up, Z forward needs no turned copy: the measurements'
# axes (heights along Y, depths along Z) then err by under 1 - cos(2 deg) = 0.06 %.
ALIGNED_TOLERANCE_DEG = 2.0


def rotation_angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def turned_obj_text(mesh_path: Path, rotation: np.ndarray, shift: np.ndarray = np.zeros(3)) -> str:
    """The OBJ's text with every `v` turned by `rotation` (about the origin) then moved by
    `shift` (file units), every `vn` turned, and every other line as it was, so vertex
    numbering, UVs, groups and materials stay."""
    lines = Path(mesh_path).read_text(encoding="utf-8", errors="replace").splitlines()
    out = []
    for line in lines:
        parts = line.split()
        if parts and parts[0] in ("v", "vn") and len(parts) >= 4:
            x = rotation @ np.array([float(v) for v in parts[1:4]]) + (shift if parts[0] == "v" else 0.0)
            out.append(" ".join([parts[0], *(f"{c:.7g}" for c in x), *parts[4:]]))
        else:
            out.append(line)
    return "\n".join(out) + "\n"


def check_picture_path(out: Path) -> Path:
    return Path(out).with_suffix(".png")


def turned_landmarks(prepared: Prepared, target: Target) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The target's positions turned into Y up, Z forward (mm) and its landmarks on them."""
    P = target.obj.positions * prepared.doc["mesh_unit_mm"] @ prepared.rotation.T
    points = {}
    for lid, spec in prepared.doc["landmarks"].items():
        if "vertex" in spec:
            points[lid] = P[spec["vertex"]]
        else:
            points[lid] = np.asarray(spec["weights"]) @ P[spec["vertices"]]
    return P, points


def midline_offset_mm(prepared: Prepared, target: Target) -> float:
    """Where the prepared head's midline landmarks lie across (x, mm, turned): crowdface wants
    0 (MIDLINE_TOLERANCE_MM)."""
    _P, points = turned_landmarks(prepared, target)
    return float(np.median([p[0] for lid, p in points.items() if not lid.endswith(("_l", "_r"))]))


def write_check_picture(prepared: Prepared, target: Target, path: Path) -> None:
    """The prepared head turned into Y up, Z forward (mm), its landmarks dotted and named."""
    from crowdface.exchange.render import render_landmark_check

    P, points = turned_landmarks(prepared, target)
    unsure = {k for k, _ in prepared.unsure}
    kinds = {k: ("hint" if k in prepared.hinted else "unsure" if k in unsure else "found") for k in points}
    render_landmark_check(P, target.triangles, points, kinds, path)


def check_output_paths(mesh_path: Path, out: Path, aligned_obj: Path | None, hints_path: Path | None) -> None:
    """Refuse outputs that would overwrite the input, the hints or each other (before any work)."""
    if Path(out).suffix.lower() == ".png":
        raise CrowdfaceError(f"--out {out}: the landmark file is JSON; its check picture is written beside it as .png")
    named = {"the mesh": mesh_path, "--out": out, "the check picture": check_picture_path(out)}
    if aligned_obj is not None:
        named["--aligned-obj"] = aligned_obj
    if hints_path is not None:
        named["--hints"] = hints_path
    seen: dict[Path, str] = {}
    for what, path in named.items():
        resolved = Path(path).resolve()
        if resolved in seen:
            raise CrowdfaceError(f"{what} and {seen[resolved]} are the same file ({path}): nothing written")
        seen[resolved] = what
    for what in ("--out", "--aligned-obj"):
        if what in named and Path(named[what]).is_dir():
            raise CrowdfaceError(f"{what} {named[what]} is a folder: name the file to write")


def write_prepared(prepared: Prepared, mesh_path: Path, out: Path, aligned_obj: Path | None = None) -> list[str]:
    """Write the landmark file, its check picture beside it (check_picture_path) and the turned
    OBJ: all of them or none (each is staged beside its place, then all are moved in); returns
    notes for the user.

    The landmark file says Y up, Z forward, as every landmark file does. If the target's own axes
    are not those, the landmarks still index its vertices, but crowdface measures along Y and Z:
    so the turned copy is what `generate --base-mesh` needs (the file then names it)."""
    import os

    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.atomic import atomic_write_text
    from crowdface.geometry.basemesh import measure_base_mesh

    check_output_paths(mesh_path, out, aligned_obj, None)
    out, picture = Path(out), check_picture_path(out)
    finals = [out, picture] + ([Path(aligned_obj)] if aligned_obj is not None else [])
    staged = {final: final.with_name(f".{final.name}.staged") for final in finals}
    notes = []
    doc = dict(prepared.doc)
    angle = rotation_angle_deg(prepared.rotation)
    target = read_target(Path(mesh_path))
    offset = midline_offset_mm(prepared, target)
    try:
        mesh_for_file = Path(mesh_path)
        if aligned_obj is not None:
            # Moved across too, so its midline is x = 0, where crowdface mirrors left onto right.
            shift = np.array([-offset / prepared.doc["mesh_unit_mm"], 0.0, 0.0])
            atomic_write_text(staged[Path(aligned_obj)], turned_obj_text(mesh_path, prepared.rotation, shift))
            mesh_for_file = staged[Path(aligned_obj)]
            doc["mesh"] = Path(aligned_obj).name
            notes.append(f"wrote {aligned_obj}: the mesh turned {angle:.1f} degrees into Y up, Z forward and moved "
                         f"{-offset:.1f} mm across to put its midline at x = 0 (same vertices, order and faces); "
                         "use it with --base-mesh")
        elif angle > ALIGNED_TOLERANCE_DEG:
            notes.append(f"the mesh's axes are {angle:.1f} degrees from Y up, Z forward: measurements on it would "
                         "be taken along the wrong axes; write a turned copy with --aligned-obj and use that with "
                         "--base-mesh")
        elif abs(offset) > MIDLINE_TOLERANCE_MM:
            notes.append(f"the mesh's midline lies at x = {offset:.1f} mm: crowdface mirrors left onto right "
                         "across x = 0, so generate refuses it; write a copy placed so with --aligned-obj and use "
                         "that with --base-mesh")
        atomic_write_text(staged[out], json.dumps(doc, indent=1) + "\n")
        write_check_picture(prepared, target, staged[picture])
        notes.append(f"wrote {picture}: look at it before you trust the landmarks")
        if aligned_obj is not None or (angle <= ALIGNED_TOLERANCE_DEG and abs(offset) <= MIDLINE_TOLERANCE_MM):
            # The base mesh's own values, as the default's file records them.
            try:
                values = measure_base_mesh(load_base_mesh(mesh_for_file, staged[out]), load_measurement_set())
            except CrowdfaceError as exc:
                notes.append(f"could not measure the prepared mesh: {exc}")
            else:
                doc["base_measurements_mm"] = {k: round(v, 3) for k, v in values.items()}
                atomic_write_text(staged[out], json.dumps(doc, indent=1) + "\n")
        for final in finals:
            os.replace(staged[final], final)
    finally:
        for stage in staged.values():
            stage.unlink(missing_ok=True)
    return notes
