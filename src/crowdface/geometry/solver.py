"""Landmark solvers: measurements (mm) -> new 3D landmark positions (mm).

`joint` (default): all landmarks at once. Minimises sum_k ((m_k(X) - t_k) / sd_k)^2 / mu
plus a smoothness energy on the landmark displacements (the graph Laplacian of each
landmark's nearest landmarks), with midline landmarks held on the plane x = 0. mu is
small, so a self-consistent request is met to a fraction of a micrometre while the
displacement field decides everything the measurements leave free (the "unconstrained
coordinates carried along smoothly"). Axis measures are linear in X; 3D distances are
handled by a chord-Newton iteration with the base mesh's Jacobian, batched over members.

`thesis`: the rules of thesis 3.1.4.6, one measurement at a time in the file's order
(head size, then the facial frame, then local features), each moving its designated
landmark(s) along its axis or its vector, midline landmarks kept on the midline, centre
points keeping their ratios. Later rules override earlier ones, as in the thesis, so its
residuals are reported, not hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdface.errors import CrowdfaceError
from crowdface.anthropometry.measurements import AXES, MeasurementSet
from crowdface.numerics import one_blas_thread

SOLVERS = ("joint", "thesis")
# A measurement met "exactly" weighs 1/(sd^2 MU) against the unit prior: at MU = 1e-6 a
# residual of 1e-3 SD costs as much as a 1 mm^2 departure from the prior, so a consistent
# request is met to ~1e-4 mm (README: MAE 7e-5 mm) while the prior decides the free coordinates.
MU = 1e-6
# The first, soft pass weighs 3D distances and derived measures 1e4 times less: a residual
# of 0.1 SD then costs what 1 mm^2 of prior does, so conflicting distances (six pin tragion)
# are traded against each other instead of distorting the face to meet them all.
MU_SOFT = 1e-2
# The values below were chosen by hand, not tuned; each with the reason it has that size.
# The exact pass is kept unless it moves some landmark this much further than the soft one:
# a move of centimetres to meet a contradictory request would tear the face.
FEASIBLE_MOVE_MM = 15.0
# The smoothness graph links each landmark to its nearest 6: enough that a landmark of a lid,
# lip or ala has neighbours on both sides of its feature, few enough to keep the prior local.
NEIGHBOURS = 6
# Continuation: the targets are approached in STAGES stages of STEPS_PER_STAGE Gauss-Newton
# steps, then FINAL_STEPS at the goal, so the 3D distances' linearisation stays valid for
# faces far from the base mesh.
STAGES = 2
STEPS_PER_STAGE = 2
FINAL_STEPS = 2
# A unit cost per mm^2 of departure from per-axis scaling: the same unit as the smoothness
# term (its Laplacian is normalised to a unit mean diagonal), so neither dominates.
STIFFNESS = 1.0
# The smoothness Laplacian is singular (any common translation is free); a ridge of 1e-4 of
# its mean diagonal makes the system invertible while weighing next to nothing in it.
RIDGE = 1e-4
# Neighbours weigh 1/distance, capped for landmarks closer than 1 mm (a weight of at most 1
# per mm), so two nearly coincident landmarks do not lock together.
NEAREST_LINK_MM = 1.0
# Backtracking: the full Gauss-Newton step, else halves, else a tenth; a member none of them
# improves keeps its landmarks for that step.
LINE_SEARCH_STEPS = (1.0, 0.5, 0.25, 0.1)


@dataclass
class JointSolver:
    mset: MeasurementSet
    base: np.ndarray  # (L, 3) base landmark positions, mm
    free: np.ndarray  # indices into the flattened (3L,) coordinates that may move
    smooth: np.ndarray  # (F, F) smoothness energy of the free coordinates' displacements
    axis_rows: np.ndarray  # measurement rows that are axis projections (linear)
    dist_rows: np.ndarray  # measurement rows that are 3D distances
    J_axis: np.ndarray  # (Ma, F) constant Jacobian of the axis measures
    cols_a: np.ndarray  # (Md, 3) free-coordinate column of landmark A's x, y, z (F = fixed)
    cols_b: np.ndarray  # (Md, 3)
    _cache: dict

    @classmethod
    @one_blas_thread
    def build(cls, mset: MeasurementSet, base_landmarks: np.ndarray) -> "JointSolver":
        L = len(mset.landmark_ids)
        d = np.linalg.norm(base_landmarks[:, None] - base_landmarks[None], axis=-1)
        graph = np.zeros((L, L))
        for i in range(L):
            near = np.argsort(d[i])[1:NEIGHBOURS + 1]
            graph[i, near] = 1.0 / np.maximum(d[i, near], NEAREST_LINK_MM)
        graph = np.maximum(graph, graph.T)
        lap = np.diag(graph.sum(1)) - graph
        lap /= np.abs(np.diag(lap)).mean()
        # The prior on displacements: free scaling along each axis and translation (head
        # size and proportions), a unit cost per mm^2 of each landmark's departure from that
        # motion (so the head cannot rotate or shear its way to a fit), a smoothness cost
        # between neighbours, and a whisper of stiffness for what is left.
        smooth = np.kron(lap.T @ lap + RIDGE * np.eye(L), np.eye(3))
        for c in range(3):
            aug = np.c_[base_landmarks[:, c], np.ones(L)]
            off_scaling = np.eye(L) - aug @ np.linalg.pinv(aug)
            smooth[c::3, c::3] += STIFFNESS * off_scaling
        fixed = {3 * i for i, is_mid in enumerate(mset.midline) if is_mid}  # x of midline landmarks
        free = np.array([k for k in range(3 * L) if k not in fixed])
        column = np.full(3 * L, len(free))
        column[free] = np.arange(len(free))
        axis_rows = np.array([k for k, m in enumerate(mset.measurements) if m.axis in AXES])
        dist_rows = np.array([k for k, m in enumerate(mset.measurements) if m.axis not in AXES])
        J_axis = mset.jacobian_rows(base_landmarks)[axis_rows][:, free]
        idx = mset.landmark_index
        cols_a = np.array([[column[3 * idx[mset.measurements[k].a] + c] for c in range(3)] for k in dist_rows])
        cols_b = np.array([[column[3 * idx[mset.measurements[k].b] + c] for c in range(3)] for k in dist_rows])
        return cls(mset, base_landmarks, free, smooth[np.ix_(free, free)], axis_rows, dist_rows, J_axis,
                   cols_a, cols_b, {})

    def _constant_part(self, w: np.ndarray) -> np.ndarray:
        """Inverse of the axis measures' normal matrix plus the prior, for weights `w`."""
        key = w.tobytes()
        if key not in self._cache:
            A0 = self.J_axis.T @ (w[self.axis_rows, None] * self.J_axis) + self.smooth
            inv = np.linalg.inv(A0)
            padded = np.zeros((len(inv) + 1, len(inv) + 1))
            padded[:-1, :-1] = inv  # the extra row and column stand for a fixed coordinate
            self._cache[key] = padded
        return self._cache[key]

    def solve(self, targets: np.ndarray, sd: np.ndarray, derived: np.ndarray | None = None,
              guessed: np.ndarray | None = None, start: np.ndarray | None = None) -> np.ndarray:
        """Landmarks (N, L, 3) mm for targets (N, M) mm, from `start` (N, L, 3) mm, the
        member's current landmarks (default: the base mesh's): the prior keeps what the
        request leaves free where it was.

        `sd` (M,) mm weights each measurement; `derived` (M,) marks norms that came from a
        rule rather than the population's data; `guessed` (M,) marks those no population
        measured at all (the thesis's base-mesh rule): their sampled deviations are noise
        around a guess, so they are only ever met softly, and never fold a face to be met.
        Everything else is met exactly when it can be. When it cannot (its
        3D distances conflict: t-t, v-t, t-n, t-sn, t-gn and ex-t all pin tragion), a first,
        soft pass meets the measured axis measures exactly and the 3D distances and derived
        measures in the least-squares sense, which finds the face the request describes
        without distorting it; a second pass then meets everything exactly, and is kept
        unless that needed a landmark to move more than FEASIBLE_MOVE_MM further: then the
        request conflicts with itself, the soft face stands and its residuals are reported.
        """
        targets = np.atleast_2d(np.asarray(targets, dtype=float))
        derived = np.zeros(len(sd), bool) if derived is None else np.asarray(derived, bool)
        guessed = np.zeros(len(sd), bool) if guessed is None else np.asarray(guessed, bool)
        n = len(targets)
        exact = 1.0 / np.asarray(sd, dtype=float) ** 2 / MU
        soft = exact * MU / MU_SOFT
        first = np.where(derived, soft, exact)
        first[self.dist_rows] = soft[self.dist_rows]
        second = np.where(guessed, soft, exact)
        base = np.repeat(self.base[None], n, axis=0) if start is None else np.array(start, dtype=float)
        X1 = self._gauss_newton(base, base, targets, first, STAGES)
        X2 = self._gauss_newton(X1, X1, targets, second, 1)
        moved = np.linalg.norm(X2 - X1, axis=-1).max(axis=1)
        return np.where((moved <= FEASIBLE_MOVE_MM)[:, None, None], X2, X1)

    def _gauss_newton(self, X: np.ndarray, centre: np.ndarray, targets: np.ndarray, w: np.ndarray,
                      stages: int) -> np.ndarray:
        """Gauss-Newton on sum w (m(X) - t)^2 + prior(X - centre), batched over members.

        The axis measures' normal matrix is constant, inverted once per weight vector; the
        3D distances enter as a rank-Md update by Woodbury."""
        inv = self._constant_part(w)
        n, F = len(targets), len(self.free)
        wd = np.repeat(w[self.dist_rows][None], n, axis=0)
        idx = self.mset.landmark_index
        ia = [idx[self.mset.measurements[k].a] for k in self.dist_rows]
        ib = [idx[self.mset.measurements[k].b] for k in self.dist_rows]
        start = self.mset.measure(X)
        # Continuation: walk the targets from where the landmarks are to the request in
        # `stages` steps, so each linearisation of the 3D distances stays valid even for
        # a face far from the base.
        schedule = [k / stages for k in range(1, stages + 1) for _ in range(STEPS_PER_STAGE)] + [1.0] * FINAL_STEPS
        w_all = np.repeat(w[None], n, axis=0)
        for fraction in schedule:
            goal = start + fraction * (targets - start)
            r = goal - self.mset.measure(X)
            diff = X[:, ia] - X[:, ib]
            u = diff / np.maximum(np.linalg.norm(diff, axis=-1, keepdims=True), 1e-9)  # (N, Md, 3)
            flat = (X - centre).reshape(n, -1)[:, self.free]
            g = np.zeros((n, F + 1))
            g[:, :F] = (r[:, self.axis_rows] * w[self.axis_rows]) @ self.J_axis - flat @ self.smooth
            wr = (r[:, self.dist_rows] * wd)[:, :, None] * u
            np.add.at(g, (slice(None), self.cols_a), wr)
            np.add.at(g, (slice(None), self.cols_b), -wr)
            g[:, F] = 0.0
            y = g @ inv  # inv is symmetric
            Z = np.einsum("nkc,ikc->nik", u, inv[:, self.cols_a] - inv[:, self.cols_b])  # (N, F+1, Md)
            UtZ = np.einsum("nkc,nkcj->nkj", u, Z[:, self.cols_a, :] - Z[:, self.cols_b, :])
            Uty = np.einsum("nkc,nkc->nk", u, y[:, self.cols_a] - y[:, self.cols_b])
            K = UtZ + np.einsum("nk,kj->nkj", 1.0 / wd, np.eye(wd.shape[1]))
            step = y - np.einsum("nik,nk->ni", Z, np.linalg.solve(K, Uty[..., None])[..., 0])
            full = np.zeros((n, 3 * len(self.base)))
            full[:, self.free] = step[:, :F]
            X = self._line_search(X, full.reshape(X.shape), centre, goal, w_all)
        return X

    def objective(self, X: np.ndarray, centre: np.ndarray, targets: np.ndarray, w: np.ndarray) -> np.ndarray:
        r = targets - self.mset.measure(X)
        flat = (X - centre).reshape(len(X), -1)[:, self.free]
        return (r * r * w).sum(1) + np.einsum("ni,ij,nj->n", flat, self.smooth, flat)

    def _line_search(self, X: np.ndarray, step: np.ndarray, centre: np.ndarray, targets: np.ndarray,
                     w: np.ndarray) -> np.ndarray:
        """Take the full Gauss-Newton step where it helps, a shorter one where it overshoots."""
        f0 = self.objective(X, centre, targets, w)
        out = X.copy()
        todo = np.arange(len(X))
        for alpha in LINE_SEARCH_STEPS:
            trial = X[todo] + alpha * step[todo]
            better = self.objective(trial, centre[todo], targets[todo], w[todo]) < f0[todo]
            out[todo[better]] = trial[better]
            todo = todo[~better]
            if not len(todo):
                break
        return out


def solve_thesis(mset: MeasurementSet, base_landmarks: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The thesis's sequential rules for one member: (M,) targets -> (L, 3) landmarks."""
    X = base_landmarks.copy()
    idx = mset.landmark_index
    for k, m in enumerate(mset.measurements):
        a, b = idx[m.a], idx[m.b]
        current = float(mset.measure(X)[k])
        target = float(targets[k])
        if m.axis in AXES:
            ax = AXES[m.axis]
            if m.centre:
                c = X[idx[m.centre], ax]
                ratio = target / current
                X[a, ax] = c + (X[a, ax] - c) * ratio
                X[b, ax] = c + (X[b, ax] - c) * ratio
                continue
            diff = target - current
            share = {"a": (1.0, 0.0), "b": (0.0, 1.0), "both": (0.5, 0.5)}[m.thesis_moves]
            X[a, ax] += diff * share[0]
            X[b, ax] -= diff * share[1]
            continue
        if m.centre:
            raise CrowdfaceError(f"measurement {m.id}: a centre point needs an axis measure")
        movers = {"a": [a], "b": [b], "both": [a, b]}[m.thesis_moves]
        for mover in movers:
            other = b if mover == a else a
            share = 1.0 if len(movers) == 1 else 0.5
            goal = current + (target - current) * share if len(movers) == 2 and mover == movers[0] else target
            X[mover] = _move_to_distance(X[mover], X[other], goal, on_midline=bool(mset.midline[mover]))
            current = float(np.linalg.norm(X[a] - X[b]))
    return X


def _move_to_distance(point: np.ndarray, anchor: np.ndarray, distance: float, on_midline: bool) -> np.ndarray:
    """Slide `point` along the anchor->point vector (kept on x = 0 if it is a midline point)."""
    v = point - anchor
    if not on_midline:
        return anchor + v / max(np.linalg.norm(v), 1e-9) * distance
    # Move within the midline plane along v's in-plane direction: |point + s u - anchor| = distance.
    u = np.array([0.0, v[1], v[2]])
    u /= max(np.linalg.norm(u), 1e-9)
    bq = 2 * (v @ u)
    cq = v @ v - distance**2
    disc = bq * bq - 4 * cq
    if disc < 0:
        s = -bq / 2  # closest reachable distance
    else:
        s = (-bq + np.sqrt(disc)) / 2
    out = point + s * u
    out[0] = 0.0
    return out
