"""The deformation rig: landmark displacements (mm) -> vertex displacements (mm), one linear map.

The thesis blends three Maya deformers (joints for eyes and mouth, a local and a global
harmonic cage). crowdface builds the same behaviour as one operator computed once per
base mesh and cached on disk, so it runs anywhere numpy runs:

1. Global part (the thesis's global cage): the least-squares affine map of the landmark
   displacements, applied to the whole head, so head-size measures move the whole head.
   It fades to zero down the neck with a smoothstep, and the body below stays unchanged.
2. Local part (the thesis's local cage and joints): the rest of each landmark's
   displacement, spread over the skin by biharmonic interpolation on the mesh (cotangent
   Laplacian, lumped Voronoi mass; Jacobson et al. 2010/2011 "bounded biharmonic weights"
   without the bounds). It minimises the surface's bending, so the skin stays smooth
   around each landmark; it follows the surface, not space, so the upper and lower lids
   and lips (close in space, far apart on the surface) move independently; and it is
   exact: each landmark's own vertices (or barycentric point) land where the solver put
   them, so landmarks stay on the surface by construction.
3. Rigid and attached parts: each eyeball translates with its socket (the mean motion of
   its four fissure landmarks, so it cannot poke through the lids the way it would if it
   followed the pupil landmark while en-en narrows and p-p widens); the pupil landmark
   rides on the eyeball, and p-p is measured where the eyes end up. Eyelashes, teeth and
   tongue follow their nearest skin vertex.

Why biharmonic on the mesh rather than harmonic coordinates on a cage or an RBF: there is
no cage to build and maintain per base mesh; RBFs in space couple lips and lids across
the gap; biharmonic weights are smooth at the handles (harmonic weights have cusps
there) and are one sparse factorisation per mesh.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from crowdface.geometry.basemesh import BaseMesh
from crowdface.errors import CrowdfaceError

RIG_VERSION = "rig-2"


def cache_dir() -> Path:
    import os

    root = os.environ.get("CROWDFACE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.join(Path.home(), ".cache")), "crowdface")
    return Path(root)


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
        n, L = landmarks.shape[:2]
        disp = landmarks - self.base_landmarks[None]
        flat = disp.transpose(1, 0, 2).reshape(L, n * 3)  # (L, N*3): one matrix product per term
        B = self.affine_fit @ flat  # (4, N*3) affine coefficients of every member
        aug = np.c_[self.base_landmarks, np.ones(L)]
        residual = flat - aug @ B
        moved = np.c_[self.anchor, np.ones(len(self.anchor))]
        change = self.weights @ residual + self.fade[:, None] * (moved @ B)  # (K, N*3)
        out = np.repeat(self.base_positions[None], n, axis=0)
        out[:, self.moving] += change.reshape(len(self.moving), n, 3).transpose(1, 0, 2)
        return out


def cotangent_laplacian(positions: np.ndarray, triangles: np.ndarray, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent Laplacian (negative semi-definite) and lumped (one third of area) mass."""
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    rows, cols, vals = [], [], []
    for (i, j, k), (p, q, r) in (((0, 1, 2), (a, b, c)), ((1, 2, 0), (b, c, a)), ((2, 0, 1), (c, a, b))):
        # angle at p, opposite edge q-r
        u, v = q - p, r - p
        cross = np.linalg.norm(np.cross(u, v), axis=1)
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(cross, 1e-12)
        cot = np.clip(cot, -10, 10) / 2
        qi, ri = triangles[:, j], triangles[:, k]
        rows += [qi, ri]
        cols += [ri, qi]
        vals += [cot, cot]
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    off = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    lap = off - sp.diags(np.asarray(off.sum(axis=1)).ravel())
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    mass = np.bincount(triangles.ravel(), weights=np.repeat(area / 3, 3), minlength=n)
    return lap, mass


def neck_levels(base: BaseMesh, landmark_positions: dict[str, np.ndarray]) -> tuple[float, float]:
    """Below `fixed` nothing moves; between `fixed` and `full` the head's motion fades in.

    Rule (any base mesh): full = gnathion's height; fixed = 18 % of the vertex-gnathion
    height below it (on MakeHuman's mesh: the neck just above the shoulders).
    """
    gn, v = landmark_positions["gn"][1], landmark_positions["v"][1]
    return gn - 0.18 * (v - gn), gn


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
    missing = [lid for lid in landmark_ids if lid not in lm]
    if missing:
        raise CrowdfaceError(f"landmark file {base.landmark_file} lacks {', '.join(missing)}")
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
    lap, mass = cotangent_laplacian(positions[domain], tris_local, n)
    mass = np.maximum(mass, mass[mass > 0].min() if (mass > 0).any() else 1.0)
    Q = (lap.T @ sp.diags(1.0 / mass) @ lap).tocsc()

    # The bottom of the domain and one ring above it are held still (value and slope).
    band = np.where(skin_y[domain] < fixed_y + 0.02 * (lm["v"][1] - lm["gn"][1]))[0]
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


def load_rig(base: BaseMesh, landmark_ids: list[str], handles: set[str] | None = None) -> Rig:
    """The rig for this base mesh, from the disk cache when it was built before."""
    handle_key = ",".join(sorted(handles)) if handles is not None else "*"
    key = hashlib.sha256((RIG_VERSION + base.fingerprint + ",".join(landmark_ids) + "|" + handle_key).encode()
                         ).hexdigest()[:20]
    path = cache_dir() / f"rig-{key}.npz"
    if path.exists():
        try:
            z = np.load(path)
            if len(z["base_positions"]) == len(base.positions):
                return Rig(list(landmark_ids), z["base_landmarks"], z["moving"], z["weights"], z["fade"],
                           z["anchor"], z["affine_fit"], z["base_positions"])
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache entry is rebuilt below
    rig = build_rig(base, landmark_ids, handles)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, base_landmarks=rig.base_landmarks, moving=rig.moving, weights=rig.weights, fade=rig.fade,
                 anchor=rig.anchor, affine_fit=rig.affine_fit, base_positions=rig.base_positions)
        tmp.replace(path)
    except OSError:
        pass  # an unwritable cache only costs the rebuild next time
    return rig
