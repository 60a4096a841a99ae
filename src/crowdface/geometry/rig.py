"""The deformation rig: landmark displacements (mm) -> vertex displacements (mm), one linear map.

The thesis blends three Maya deformers (joints for eyes and mouth, a local and a global
harmonic cage). crowdface replaces them with one linear operator computed once per base
mesh and cached on disk, so it runs anywhere numpy runs:

1. Global part, in place of the thesis's global cage: the least-squares affine map of the
   landmark displacements, applied to the whole head, so head-size measures move the whole
   head. A cage could also bend the head; an affine map cannot, and what it leaves is the
   local part's job. It fades to zero down the neck with a smoothstep, and the body below
   stays unchanged.
2. Local part, in place of the thesis's local cage and joints: the rest of each landmark's
   displacement, spread over the skin by biharmonic interpolation on the mesh (the intrinsic
   Delaunay cotangent Laplacian and its lumped mass, Sharp & Crane 2020, so slivers in a
   user's head do not bend the field; Jacobson et al. 2010/2011 "bounded biharmonic
   weights" without the bounds). It minimises the surface's bending, so the skin stays smooth
   around each landmark; it follows the surface, not space, so the upper and lower lids
   and lips (close in space, far apart on the surface) move independently; and it is
   exact: each landmark's own vertices (or barycentric point) land where the solver put
   them, so landmarks stay on the surface by construction.
3. Rigid and attached parts: each eyeball translates with the landmarks the landmark file
   names for it (`rigid_follow`; MakeHuman's: its pupil, which the population model keeps
   in the fissure), so the globe keeps its size and p-p is met on the mesh. Eyelashes,
   teeth and tongue follow their nearest skin vertex. The lids then slide over the globe
   (geometry.eyes), the one step after this linear map.

Why biharmonic on the mesh rather than harmonic coordinates on a cage or an RBF: there is
no cage to build and maintain per base mesh; RBFs in space couple lips and lids across
the gap; biharmonic weights are smooth at the handles (harmonic weights have cusps
there) and are one sparse factorisation per mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from crowdface.cache import cached_arrays, file_digest, key_of
from crowdface.errors import CrowdfaceError
from crowdface.geometry.basemesh import BaseMesh
from crowdface.geometry.mesh import intrinsic_laplacian

RIG_VERSION = "rig-4"  # part of the cache key: bump when build_rig computes something else
# Neck levels as fractions of the vertex-gnathion height (v-gn), so they scale with any
# base mesh: nothing moves below NECK_FIXED_FRACTION under gnathion (on MakeHuman's mesh:
# the neck just above the shoulders, where a collar would hide the seam), and the band
# NECK_HELD_FRACTION above that is held in value and slope, so the neck joins the still
# body with a continuous tangent.
NECK_FIXED_FRACTION = 0.18
NECK_HELD_FRACTION = 0.02


@dataclass
class Rig:
    landmark_ids: list[str]
    base_landmarks: np.ndarray  # (L, 3) mm
    moving: np.ndarray  # (K,) vertex indices the rig may move; all others never move
    weights: np.ndarray  # (K, L) local part: vertex displacement = weights @ residual landmark displacement
    fade: np.ndarray  # (K,) how much of the global affine part each moving vertex takes (0..1)
    anchor: np.ndarray  # (K, 3) mm: where each moving vertex evaluates the affine part (itself,
    #                      its socket's landmark centre for an eyeball, its skin vertex for an attached part)
    affine_fit: np.ndarray  # (4, L): affine coefficients B (4, 3) = affine_fit @ landmark displacements
    base_positions: np.ndarray  # (V, 3) mm, the whole kept mesh

    def deform(self, landmarks: np.ndarray) -> np.ndarray:
        """New vertex positions (V, 3) mm for new landmark positions (L, 3) mm."""
        return self.deform_batch(landmarks[None])[0]

    def deform_batch(self, landmarks: np.ndarray) -> np.ndarray:
        """(N, L, 3) landmark positions -> (N, V, 3) vertex positions, mm."""
        out = np.repeat(self.base_positions[None], len(landmarks), axis=0)
        out[:, self.moving] = self.moved_batch(landmarks)
        return out

    def moved_batch(self, landmarks: np.ndarray, dtype=np.float64) -> np.ndarray:
        """(N, L, 3) landmark positions -> (N, K, 3) positions (mm) of the vertices the rig moves
        (`moving`; all others keep the base mesh's): one matrix product per batch. float32
        (what a GPU takes) keeps 0.1 um on a 1.8 m body and halves the work."""
        n, L = landmarks.shape[:2]
        # One (K, L + 3) x (L + 3, N*3) product for the whole batch, read back as (N, K, 3)
        # without a copy. The base positions ride in the product as three extra columns, one
        # per axis, against indicator rows: a broadcast add of a (K, 1, 3) base afterwards
        # took twice as long as the product itself (an inner axis of 3 defeats SIMD).
        operator = self._augmented if dtype == np.float64 else self._augmented_single
        flat = np.empty((L + 3, n, 3), dtype=dtype)
        flat[:L] = (landmarks - self.base_landmarks).transpose(1, 0, 2)
        flat[L:] = np.eye(3, dtype=dtype)[:, None, :]
        moved = (operator @ flat.reshape(L + 3, n * 3)).reshape(len(self.moving), n, 3)
        return moved.transpose(1, 0, 2)

    @cached_property
    def _augmented(self) -> np.ndarray:
        """(K, L + 3): the operator, then the moving vertices' base positions (mm) per axis."""
        return np.c_[self.operator, self.base_positions[self.moving]]

    @cached_property
    def _augmented_single(self) -> np.ndarray:
        return self._augmented.astype(np.float32)

    @cached_property
    def operator(self) -> np.ndarray:
        """(K, L): vertex displacement = operator @ landmark displacement, the affine part and
        the local part multiplied out once (both are linear in the landmark displacements)."""
        L = len(self.base_landmarks)
        aug = np.c_[self.base_landmarks, np.ones(L)]
        moved = np.c_[self.anchor, np.ones(len(self.anchor))]
        return self.weights @ (np.eye(L) - aug @ self.affine_fit) + self.fade[:, None] * (moved @ self.affine_fit)


def neck_levels(base: BaseMesh, landmark_positions: dict[str, np.ndarray]) -> tuple[float, float]:
    """Below `fixed` nothing moves; between `fixed` and `full` the head's motion fades in.

    Rule (any base mesh): full = gnathion's height; fixed = NECK_FIXED_FRACTION of the
    vertex-gnathion height below it.
    """
    gn, v = landmark_positions["gn"][1], landmark_positions["v"][1]
    return gn - NECK_FIXED_FRACTION * (v - gn), gn


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def build_rig(base: BaseMesh, landmark_ids: list[str], handles: set[str] | None = None) -> Rig:
    """The rig for `landmark_ids`; only landmarks in `handles` (default: all) pin the skin.

    A landmark no measurement uses (cdl, pg) would pin the skin where the solver's prior
    happens to leave it, a few mm from landmarks that do move (cdl sits by tragion), and fold
    the skin between them; it is carried along with the skin instead."""
    positions = base.positions
    lm = base.landmark_positions()
    base.require_landmarks(landmark_ids)
    fixed_y, full_y = neck_levels(base, lm)
    n_skin = base.skin_vertex_count
    skin_y = positions[:n_skin, 1]
    domain = np.where(skin_y > fixed_y)[0]
    local_of = np.full(n_skin, -1)
    local_of[domain] = np.arange(len(domain))
    tris = base.skin_triangles
    tris = tris[(local_of[tris] >= 0).all(axis=1)]
    tris_local = local_of[tris]
    n = len(domain)
    lap, mass = intrinsic_laplacian(positions[domain], tris_local)
    mass = np.maximum(mass, mass[mass > 0].min() if (mass > 0).any() else 1.0)
    Q = (lap.T @ sp.diags(1.0 / mass) @ lap).tocsc()

    # The bottom of the domain and one ring above it are held still (value and slope).
    band = np.where(skin_y[domain] < fixed_y + NECK_HELD_FRACTION * (lm["v"][1] - lm["gn"][1]))[0]
    held = np.zeros(n, bool)
    held[band] = True
    held[np.unique(lap[band].indices)] = True

    rigid_set = {int(v) for verts in base.rigid_parts.values() for v in verts}
    on_rigid = {k for k, lid in enumerate(landmark_ids) if set(base.landmarks[lid].vertices.tolist()) & rigid_set}
    handles = set(landmark_ids) if handles is None else set(handles)
    skin_landmarks = [k for k, lid in enumerate(landmark_ids) if k not in on_rigid and lid in handles]
    C = np.zeros((len(skin_landmarks), n))
    for row, k in enumerate(skin_landmarks):
        spec = base.landmarks[landmark_ids[k]]
        loc = local_of[spec.vertices]
        if (loc < 0).any():
            raise CrowdfaceError(f"landmark {landmark_ids[k]} lies below the neck level the rig keeps still")
        if held[loc].any():
            raise CrowdfaceError(f"landmark {landmark_ids[k]} lies in the rig's fixed neck band")
        np.add.at(C[row], loc, spec.weights)
    free = np.where(~held)[0]
    Cf = sp.csr_matrix(C[:, free])
    kkt = sp.bmat([[Q[free][:, free], Cf.T], [Cf, None]]).tocsc()
    rhs = np.zeros((len(free) + len(skin_landmarks), len(skin_landmarks)))
    rhs[len(free):] = np.eye(len(skin_landmarks))
    solution = splu(kkt).solve(rhs)
    local_w = np.zeros((n, len(landmark_ids)))
    local_w[free[:, None], np.array(skin_landmarks)[None, :]] = solution[:len(free)]

    # Moving vertices: the skin domain, then rigid and attached parts.
    moving = [domain]
    weights = [local_w]
    fade = [smoothstep((skin_y[domain] - fixed_y) / max(full_y - fixed_y, 1e-9))]
    anchor = [positions[domain]]
    for part, verts in base.rigid_parts.items():
        leaders = base.rigid_follow.get(part)
        if not leaders or any(lid not in landmark_ids for lid in leaders):
            raise CrowdfaceError(f"rigid part {part} needs the skin landmarks it follows in 'rigid_follow' of "
                                 f"{base.landmark_file}")
        # Every vertex of the eyeball moves by the mean motion of its leaders: a translation.
        w = np.zeros((len(verts), len(landmark_ids)))
        for lid in leaders:
            w[:, landmark_ids.index(lid)] = 1.0 / len(leaders)
        moving.append(verts)
        weights.append(w)
        fade.append(np.ones(len(verts)))
        centre = np.mean([lm[lid] for lid in leaders], axis=0)
        anchor.append(np.repeat(centre[None], len(verts), axis=0))
    attached = np.array([v for v in range(n_skin, len(positions)) if v not in rigid_set], dtype=int)
    if len(attached):
        tree = cKDTree(positions[domain])
        _d, nearest = tree.query(positions[attached])
        moving.append(attached)
        weights.append(local_w[nearest])
        fade.append(fade[0][nearest])
        anchor.append(positions[domain][nearest])
    moving = np.concatenate(moving)
    weights = np.vstack(weights)
    fade = np.concatenate(fade)
    anchor = np.vstack(anchor)
    base_lm = np.array([lm[lid] for lid in landmark_ids])
    aug = np.c_[base_lm, np.ones(len(base_lm))]
    affine_fit = np.linalg.pinv(aug)  # (4, L)
    return Rig(list(landmark_ids), base_lm, moving, weights, fade, anchor, affine_fit, positions.copy())


RIG_ARRAYS = ("base_landmarks", "moving", "weights", "fade", "anchor", "affine_fit", "base_positions")


def load_rig(base: BaseMesh, landmark_ids: list[str], handles: set[str] | None = None) -> Rig:
    """The rig for this base mesh, from the disk cache when it was built before."""
    # The rig's own source is part of the key, so a change to build_rig rebuilds every rig.
    key = key_of([RIG_VERSION, file_digest(Path(__file__)), base.fingerprint, list(landmark_ids),
                  sorted(handles) if handles is not None else "*"])

    def build() -> dict[str, np.ndarray]:
        rig = build_rig(base, landmark_ids, handles)
        return {name: getattr(rig, name) for name in RIG_ARRAYS}

    arrays = cached_arrays("rigs", key, build, valid=lambda a: len(a["base_positions"]) == len(base.positions))
    return Rig(list(landmark_ids), **{name: arrays[name] for name in RIG_ARRAYS})
