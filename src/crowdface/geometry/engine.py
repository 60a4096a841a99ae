"""The face engine of one base mesh: landmarks (mm) -> meshes, and requests -> landmarks.

A member is a landmark configuration (the population model samples it directly); the
engine deforms the base mesh to it (the rig's one matrix product, then the lids slide over
the eyeballs) and measures the result. A requested change of measurements (an edit, the
thesis sampler's numbers) is solved into landmarks from where the member's are.

Everything that is the same for every member (the rig operator, the solvers' factorised
systems, the eyeballs' lid bands, the landmark structure, the contact-sheet frame) is built
once per base mesh and kept on the engine (the export topologies, in exchange.topology,
are cached per engine too); members are deformed in batches.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from crowdface.anthropometry.landmark_model import Eyes, LandmarkStructure
from crowdface.anthropometry.measurements import MeasurementSet, load_measurement_set
from crowdface.cache import bytes_digest
from crowdface.errors import CrowdfaceError
from crowdface.geometry.basemesh import MIDLINE_TOLERANCE_MM, BaseMesh, load_base_mesh
from crowdface.geometry.eyes import ADULT_GLOBE_RADIUS_MM, eyeballs, slide_lids
from crowdface.geometry.mesh import flipped_triangles, triangle_normals
from crowdface.geometry.rig import Rig, load_rig, neck_levels
from crowdface.geometry.solver import SOLVERS, JointSolver, solve_thesis

# Members solved per batch: the joint solver's per-member tensors are (N, F, Md); 128
# members keep them at a few tens of MB while amortising numpy's per-call overhead.
BATCH = 128
# Contact-sheet framing: the neck 25 mm below gnathion shows the jaw line without the
# shoulders; a half-width of 0.62 x the framed height leaves a 12 % margin around the
# head and room for the widest ears in profile (checked on the demo's contact sheet).
CONTACT_SHEET_BELOW_CHIN_MM = 25.0
CONTACT_SHEET_MARGIN = 0.62
# Recent single-member solves kept per engine: the studio asks for one member's face
# several times per edit (save, view, mesh fetch); 64 covers a session's open members.
RECENT_SOLVES = 64


@dataclass(frozen=True)
class SolverWeights:
    """How a member's norms weigh its measurements in the joint solver, per measurement (M,)."""

    sd: np.ndarray  # the norm's SD (mm)
    derived: np.ndarray  # the norm came from a rule, not the population's data
    guessed: np.ndarray  # no population measured it: the base-mesh rule's guess

    def key(self) -> bytes:
        return self.sd.tobytes() + self.derived.tobytes() + self.guessed.tobytes()


@dataclass(frozen=True)
class MemberGeometry:
    """One member's solved face: landmarks (L, 3) mm, mesh (V, 3) mm (on a body: moved so that
    its landmarks are `landmarks`, engine.head_frame_of), achieved values (M,) mm."""

    landmarks: np.ndarray
    positions: np.ndarray
    achieved: np.ndarray


@dataclass(eq=False)  # compared and hashed by identity: one engine per base mesh, caches key on it
class FaceEngine:
    """Solver and rig of one base mesh, built once."""

    base: BaseMesh
    mset: MeasurementSet
    rig: Rig
    solver: JointSolver
    base_landmarks: np.ndarray  # (L, 3) mm
    head_vertices: np.ndarray  # vertices of the head-and-neck region (what the rig moves, and a bust)
    skin_tris: np.ndarray  # (T, 3) skin triangles of the head, checked for folds
    skin_normals: np.ndarray  # (T, 3) their base normals
    _recent: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _solvers: dict = field(default_factory=dict, repr=False)

    def solver_for(self, mset: MeasurementSet) -> JointSolver:
        """The joint solver for one set of measurement definitions, built once."""
        if mset is self.mset:
            return self.solver
        key = mset.definitions
        if key not in self._solvers:
            self._solvers[key] = JointSolver.build(mset, self.base_landmarks)
        return self._solvers[key]

    def solve(self, targets: np.ndarray, weights: SolverWeights, mode: str = "joint",
              mset: MeasurementSet | None = None, start: np.ndarray | None = None) -> np.ndarray:
        """Landmarks (N, L, 3) mm for requests (N, M) mm of one population and sex, taken as
        `mset` defines them, solved from `start` (N, L, 3) (default: the base landmarks), BATCH
        members at a time."""
        if mode not in SOLVERS:
            raise CrowdfaceError(f"unknown solver '{mode}' (use {' or '.join(SOLVERS)})")
        mset = mset or self.mset
        targets = np.atleast_2d(targets)
        if len(targets) > BATCH:
            return np.concatenate([self.solve(targets[k:k + BATCH], weights, mode, mset,
                                              None if start is None else start[k:k + BATCH])
                                   for k in range(0, len(targets), BATCH)])
        if mode == "thesis":
            starts = [self.base_landmarks] * len(targets) if start is None else start
            return np.array([solve_thesis(mset, X, t) for X, t in zip(starts, targets)])
        return self.solver_for(mset).solve(targets, weights.sd, weights.derived, weights.guessed, start=start)

    def deform(self, landmarks: np.ndarray) -> np.ndarray:
        """Meshes (N, V, 3) mm for landmarks (N, L, 3) mm: the rig, then the lids onto the globes."""
        return slide_lids(self.rig.deform_batch(landmarks), self.eyeballs)

    def deform_with(self, landmarks: np.ndarray, offsets: np.ndarray | None) -> np.ndarray:
        """Meshes (N, V, 3) mm for landmarks (N, L, 3) mm on a base shaped by `offsets` (N, V,
        3) mm (a body, geometry.body): the offsets, then the rig, which puts every landmark
        where `landmarks` has it, moved by the mean motion the offsets gave the landmarks (the
        head rides on the body; a translation changes no measurement), then the lids; the
        whole stands with its soles on the base mesh's floor (`ground_mm`)."""
        if offsets is None:
            return self.deform(landmarks)
        moved = self.landmarks_on(offsets)
        ride = moved[:, self.pinned].mean(axis=1, keepdims=True)
        meshes = slide_lids(self.rig.deform_batch(landmarks + ride - moved) + offsets, self.eyeballs)
        # The soles back on the base mesh's floor (a body's targets move its feet too).
        meshes[..., 1] += self.ground_mm - meshes[:, :self.base.skin_vertex_count, 1].min(axis=1)[:, None]
        return meshes

    def carried(self, offsets: np.ndarray) -> np.ndarray:
        """(N, V, 3) mm: what body offsets (N, V, 3) mm make of a member's mesh once the rig
        has put its landmarks back where the face has them, ridden by the head. deform_with is
        this plus the rig and the lids, and the rig is affine, so deform_with(L, a + b) is
        deform_with(L, a) + carried(b) up to the lids' slide and the floor (a translation):
        the body solve builds its meshes so, without the rig at each step."""
        moved = self.landmarks_on(offsets)
        ride = moved[:, self.pinned].mean(axis=1, keepdims=True)
        out = np.array(offsets, dtype=float)
        out[:, self.rig.moving] += self.rig.moved_batch(self.base_landmarks + ride - moved) - \
            self.rig.base_positions[self.rig.moving]
        return out

    def head_frame_of(self, meshes: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
        """Meshes (N, V, 3) moved so that their landmarks' mean is that of `landmarks` (N, L, 3):
        a body-borne head back where its face's landmarks are (busts, contact sheets, the
        studio), a translation only."""
        ride = (self.landmarks_on(meshes) - landmarks)[:, self.pinned].mean(axis=1, keepdims=True)
        return meshes - ride

    @cached_property
    def pinned(self) -> np.ndarray:
        """Indices of the landmarks the rig puts exactly where asked (those some measurement
        uses): the others (cdl, pg) ride with the skin, and would bias a mean of them all."""
        used = self.mset.used_landmarks
        return np.array([k for k, lid in enumerate(self.mset.landmark_ids) if lid in used], dtype=int)

    def deform_head(self, landmarks: np.ndarray) -> np.ndarray:
        """Only the vertices the rig moves (`rig.moving`: head, neck, eyes, teeth), (N, K, 3) mm
        in float32, lids slid as in `deform`: what a real-time consumer of the heads needs,
        without the copy of the still body."""
        return slide_lids(self.rig.moved_batch(landmarks, np.float32), self.head_eyeballs)

    @cached_property
    def head_eyeballs(self):
        """The eyeballs with their vertex indices into `rig.moving`'s order."""
        local = np.full(len(self.base.positions), -1)
        local[self.rig.moving] = np.arange(len(self.rig.moving))
        return [replace(ball, vertices=local[ball.vertices], lid=local[ball.lid]) for ball in self.eyeballs]

    def member_geometry(self, landmarks: np.ndarray, mset: MeasurementSet,
                        requested: np.ndarray | None = None, weights: SolverWeights | None = None,
                        mode: str = "joint", offsets: np.ndarray | None = None) -> MemberGeometry:
        """One member's face (mm): its landmarks deformed (on a base shaped by `offsets` (V, 3)
        mm, its body: `deform_with`), or, given `requested` values, the face solved from those
        landmarks to meet them. Recent answers are reused (the studio asks for one member's
        face several times per edit)."""
        landmarks = np.asarray(landmarks, dtype=float)
        key = (landmarks.tobytes(), mset.definitions, None if requested is None else
               (mode, weights.key(), np.asarray(requested, dtype=float).tobytes()),
               None if offsets is None else bytes_digest(np.ascontiguousarray(offsets).tobytes(), 16))
        hit = self._recent.get(key)
        if hit is not None:
            self._recent.move_to_end(key)
            return hit
        if requested is not None:
            landmarks = self.solve(np.asarray(requested, dtype=float)[None], weights, mode, mset, landmarks[None])[0]
        positions = self.deform_with(landmarks[None], None if offsets is None else offsets[None])
        if offsets is not None:
            positions = self.head_frame_of(positions, landmarks[None])
        geometry = MemberGeometry(landmarks, positions[0], self.measure_meshes(positions, mset)[0])
        for array in (geometry.landmarks, geometry.positions, geometry.achieved):
            array.flags.writeable = False  # shared between callers
        self._recent[key] = geometry
        while len(self._recent) > RECENT_SOLVES:
            self._recent.popitem(last=False)
        return geometry

    @cached_property
    def eyeballs(self):
        """The eyeballs and the lid skin resting on them (landmark vertices left out)."""
        keep = np.unique(np.concatenate([self.base.landmarks[lid].vertices for lid in self.mset.landmark_ids]))
        return eyeballs(self.base, keep)

    @cached_property
    def landmark_structure(self) -> LandmarkStructure:
        """What the population model needs of this base mesh: its landmarks, their symmetry and
        each pupil's fissure (en, ex, ps, pi)."""
        idx = self.mset.landmark_index
        needed = [f"{n}_{s}" for s in "lr" for n in ("p", "en", "ex", "ps", "pi")]
        missing = [lid for lid in needed if lid not in idx]
        if missing:
            raise CrowdfaceError(f"the landmark set lacks {', '.join(missing)}, which the eye rule needs")
        eyes = Eyes(tuple(idx[f"p_{s}"] for s in "lr"),
                    tuple(tuple(idx[f"{n}_{s}"] for n in ("en", "ex", "ps", "pi")) for s in "lr"))
        # The face model mirrors a left landmark onto its right one across x = 0 (x negated):
        # a head whose midline lies elsewhere would come out lopsided (a prepared head at
        # x = 57 mm sampled go-gn 149 mm on the left and 92 on the right).
        offset = float(np.median(self.base_landmarks[self.mset.midline, 0]))
        if abs(offset) > MIDLINE_TOLERANCE_MM:
            raise CrowdfaceError(
                f"the base mesh's midline landmarks lie at x = {offset:.1f} mm, not 0: crowdface mirrors left "
                "and right across x = 0 (Y up, Z forward); write a copy placed so with crowdface base-mesh "
                "prepare MESH --out LANDMARKS.json --aligned-obj ALIGNED.obj, and use that")
        return LandmarkStructure(self.mset, self.base_landmarks, eyes)

    def flipped(self, positions: np.ndarray, rest: np.ndarray | None = None) -> np.ndarray:
        """Skin triangles (..., T) of the head whose normal turned more than 90 degrees from the
        base mesh's, or from each mesh's own `rest` (N, V, 3): its body with the base face, so
        that only what the face rig did is judged (MakeHuman's own sex shapes crease 26-34
        triangles at the inner eye corners against the neutral base: a lid fold, not a tear)."""
        if rest is None:
            return flipped_triangles(positions, self.skin_tris, self.skin_normals)
        return np.array([flipped_triangles(p, self.skin_tris, triangle_normals(r, self.skin_tris))
                         for p, r in zip(positions, rest)])

    @cached_property
    def globe_radius_mm(self) -> float:
        """The eyeballs' mean semi-axis (mm) on the base mesh (after any refit): what the eye
        texture's iris and pupil are sized by. A mesh without eyeballs gives the mean of its
        'eye' part, or the refitted MakeHuman globe's if it has neither."""
        base = self.base
        globes = list(base.rigid_parts.values())
        if not globes and "eye" in base.part_names:
            k = base.part_names.index("eye")
            globes = [np.flatnonzero(base.vertex_part == k)]
        if not globes:
            return ADULT_GLOBE_RADIUS_MM
        return float(np.mean([(base.positions[g].max(0) - base.positions[g].min(0)).mean() / 2 for g in globes]))

    @cached_property
    def ground_mm(self) -> float:
        """The base mesh's lowest point: y = 0 of the per-member glTF files."""
        return float(self.base.positions[:, 1].min())

    @cached_property
    def head_frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Triangles of the head above the chin-neck line and one camera frame (mm) for every member,
        so contact sheets compare faces at one scale."""
        positions = self.base.positions
        lm = self.base.landmark_positions()
        floor = lm["gn"][1] - CONTACT_SHEET_BELOW_CHIN_MM
        tris = self.base.triangles
        head_tris = tris[(positions[tris][:, :, 1] > floor).all(axis=1)]
        centre = np.array([0.0, (lm["v"][1] + floor) / 2, lm["t_l"][2]])
        extent = CONTACT_SHEET_MARGIN * (lm["v"][1] - floor)
        return head_tris, centre, extent

    def landmarks_on(self, positions: np.ndarray) -> np.ndarray:
        """Landmark positions (N, L, 3) read off meshes (N, V, 3) through the landmark file."""
        out = np.zeros((len(positions), len(self.mset.landmark_ids), 3))
        for k, lid in enumerate(self.mset.landmark_ids):
            lm = self.base.landmarks[lid]
            out[:, k] = np.einsum("nvc,v->nc", positions[:, lm.vertices], lm.weights)
        return out

    def measure_meshes(self, positions: np.ndarray, mset: MeasurementSet | None = None) -> np.ndarray:
        """Measurement values (N, M) mm re-measured on meshes (N, V, 3) mm, taken as `mset` defines them."""
        return (mset or self.mset).measure(self.landmarks_on(positions))


@lru_cache(maxsize=4)
def _engine(mesh_key: str, landmark_key: str) -> FaceEngine:
    base = load_base_mesh(Path(mesh_key) if mesh_key else None, Path(landmark_key) if landmark_key else None)
    mset = load_measurement_set()
    base.require_landmarks(mset.landmark_ids)
    rig = load_rig(base, mset.landmark_ids, mset.used_landmarks)
    lm = base.landmark_positions()
    X0 = np.array([lm[lid] for lid in mset.landmark_ids])
    fixed_y, _ = neck_levels(base, lm)
    head = np.where(base.positions[:, 1] > fixed_y)[0]
    tris = base.skin_triangles
    tris = tris[(base.positions[tris][:, :, 1] > fixed_y).all(axis=1)]
    return FaceEngine(base, mset, rig, JointSolver.build(mset, X0), X0, head, tris,
                      triangle_normals(base.positions, tris))


def face_engine(mesh_path: Path | None = None, landmark_path: Path | None = None) -> FaceEngine:
    """The engine of a base mesh pair (both None: MakeHuman's default pair), built once per process."""
    return _engine(str(Path(mesh_path).resolve()) if mesh_path else "",
                   str(Path(landmark_path).resolve()) if landmark_path else "")
