"""A population model in landmark space: a member is a 3D landmark configuration (mm).

Why landmarks and not numbers: the sources measure straight-line distances (and a few
projections), and numbers sampled one by one contradict each other (3DFN's men have
n-gn 126.5 mm but n-sn + sn-gn 129.1 mm, impossible for vertical differences, natural for
3D chords). A configuration has no such contradictions: its measurements, taken as each
source defines them, are what the member *is*, so requested equals achieved by construction.

The model of one population and sex:

    X = mean + A (G z)  (+ the thesis's per-region asymmetry, + the eye rule)

- `z` (K,) independent standard normals, each truncated at +/- k (by the inverse CDF);
- `G` (F, K): factors in the *symmetric* landmark subspace (a pair moves as mirror images,
  midline landmarks stay on x = 0), so left and right vary together and the asymmetry is
  the thesis's: one draw per region (thesis 3.1.4.4), bounded at +/- 5 %;
- `A` maps the free coordinates to all landmarks; a pupil's depth is not free: it sits its
  base distance in front of its fissure's four landmarks (en, ex, ps, pi), so the eyeball
  (which follows the pupil and keeps its size) rests behind the lids as on the base mesh.

Fitting (moment matching, once per population and sex, cached on disk): the mean is the
configuration whose measurements meet the norms' means, pulled toward the base shape by a
smoothness prior (what the data leaves free stays the base mesh's); the factors are the
regularised least-squares solution of J G G' J' = Sigma (J: the measurements' Jacobian at
the mean; Sigma: the norms' SDs with the individual records' correlations, and elsewhere
the correlations the geometry itself implies). Measurements are
not linear (3D chords), so the fit is corrected on a fixed, whitened sample of the model
itself (FIT_SAMPLE members) until the sample's means, SDs and correlations meet the norms.
Derived norms are soft targets (SOFTNESS): met where the data and the prior allow.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.special import ndtr, ndtri

from crowdface.anthropometry.measurements import MeasurementSet
from crowdface.anthropometry.populations import Norm, nearest_correlation
from crowdface.anthropometry.streams import MemberStreams
from crowdface.errors import CrowdfaceError
from crowdface.numerics import one_blas_thread

LANDMARK_MODEL_VERSION = "landmark-2"  # part of the disk-cache key: bump when fit() computes something else
# Thesis 3.1.4.4: the percentage-of-asymmetry range of a region stays inside +/- 5 %.
ASYMMETRY_LIMIT = 0.05
# The fit's own sample: 8,192 members, whitened, so its linear part meets the targets exactly
# and the nonlinear rest is estimated to about 1 % of an SD (1 / sqrt(8192)).
FIT_SAMPLE = 8192
FIT_ITERATIONS = 24
# Each correction of the spread goes this fraction of the way (in log scale): coupled chords
# (the eye's en-en, en-ex, ex-ex) overshoot one another when corrected in full.
SPREAD_DAMPING = 0.5
# The same for the means: a full correction of a mean that chords and the truncation couple
# to others can overshoot and cycle (NIOSH African-American women's se-sn did).
MEAN_DAMPING = 0.6
FIT_SEED = 0xF17
# How far a target may be missed, in SDs, by how its norm was obtained: a measured norm
# is met (0.002 SD); a norm transferred from another population, or from the thesis's base
# rule, is a soft target: met where the measured ones and the prior allow it.
SOFTNESS = {"data": 0.002, "convention": 0.002, "transfer": 0.5, "rule": 1.0}
# The same for the spread, in SDs of each factor's effect: near-collinear chords (sn-sto,
# sn-ls, ls-sto) cannot vary independently without the landmarks swinging sideways, and a
# tight fit would swing them by centimetres; this tolerance lets such a fit compromise
# (the sample correction below then brings each SD back to its norm). A transferred SD is
# another population's, and where a chain of them contradicts this population's own chord
# the measured one must win: ANSUR II Asian women's se-gn SD (5.46 mm) asks se-sn and sn-gn
# (3.69, 5.27 mm, from 3DFN) to correlate at -0.29; at 0.5 the fit missed se-gn's SD by
# 5.8 %, at 1.0 by 2.7 %, at 2.0 by 0.8 %.
SPREAD_SOFTNESS = {"data": 0.2, "convention": 0.2, "transfer": 2.0, "rule": 1.0}
# The prior's correlation length: the median distance from a landmark to its 6th nearest on
# the base head (the neighbourhood the joint solver's smoothness uses), so a landmark moves
# its neighbours along and not the far side of the head.
PRIOR_NEIGHBOURS = 6
# The prior's relative SD of each axis's scaling (see LandmarkStructure.prior): generous
# beside the spread of measured head sizes (ANSUR II White men: head breadth 5.33 mm SD on a
# 155 mm mean, 3.4 %), so the data, not this prior, set each member's size.
SCALING_PRIOR = 0.05
# Each landmark also wobbles on its own by this share of the prior's variance, so two
# neighbours are never forced to move identically (and the prior stays well conditioned).
PRIOR_NUGGET = 0.05
# Draws beyond +/- k SD in any measurement are redrawn this many times, then pulled in.
REDRAWS = 20
# A member whose pairs differ beyond the asymmetry limit has its asymmetry halved, at most
# this many times (then it is 1/64 of the draw: what is left is the population's own mean
# left/right difference, which the limit also bounds where the fit meets the side means).
ASYMMETRY_HALVINGS = 6
# See fit_landmark_model: the published side means differ by about 1 % (3DFN en-ex 28.74 vs
# 29.01 mm), which a tiny asymmetric change meets; without this a free depth would drift
# one eye 5 mm forward of the other on the way.
MEAN_ASYMMETRY_STIFFNESS = 100.0
# A rigid motion of the whole head costs this many times a free deformation of the same size
# (see LandmarkStructure.rigid_projector): in effect, the head neither turns nor shifts.
RIGID_STIFFNESS = 1e4
# Conditioning (LandmarkModel.condition): Gauss-Newton steps, the miss (mm) at which it stops
# (far below the 1e-4 mm crowds store), and the pseudo-inverse's relative cut-off, which drops
# directions the observed values cannot tell apart (a locked pair's left/right difference).
CONDITION_STEPS = 12
CONDITION_TOLERANCE_MM = 1e-7
CONDITION_RCOND = 1e-8
# The age direction's ridge (LandmarkModel.set_ages), relative to the chords' mean variance
# under the prior, each miss weighed in its SD: the slopes of 34 chords are not all
# compatible (collinear lip chords), and met exactly they ask for a step of 1,300 mm per year
# whose second-order effect swamps the first (3DFN women). At 1e-3 the step is 0.31 mm per
# year, every slope is met within 0.09 SD over 20 years and the chords' departure from
# linear over 20 years stays under 0.03 SD (3DFN women, ANSUR II White men, NIOSH White men).
AGE_RIDGE = 1e-3
# Gauss-Newton steps for the mean configuration (each with a backtracking line search).
MEAN_STEPS = 30


def derivation_of(norm: Norm) -> str:
    return norm.method if norm.derived else "data"


def truncated_normal(u: np.ndarray, k: float) -> np.ndarray:
    """Standard normals truncated at +/- k from uniforms u in [0, 1) (the inverse CDF: exact,
    one uniform each, nothing redrawn)."""
    tail = ndtr(-k)
    return np.clip(ndtri(tail + (1 - 2 * tail) * u), -k, k)


def asymmetry_range(u_low: np.ndarray, u_high: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Thesis 3.1.4.4: per region a percentage-of-asymmetry range [lo, hi], lo < 0 < hi,
    inside +/- limit (fractions, not percent), from two uniforms."""
    return -limit * u_low, limit * u_high


def region_asymmetry(u: np.ndarray, limit: float) -> np.ndarray:
    """One draw inside each region's range (asymmetry_range) from uniforms u (..., 3, R):
    what the landmark model scales by."""
    lo, hi = asymmetry_range(u[..., 0, :], u[..., 1, :], limit)
    return lo + (hi - lo) * u[..., 2, :]


def _pair_difference(values: np.ndarray, mset: MeasurementSet) -> np.ndarray:
    """Each left/right pair's relative difference (L - R) / max(L, R), (N, pairs)."""
    L, R = values[:, mset.left_rows], values[:, mset.right_rows]
    return (L - R) / np.maximum(np.maximum(L, R), 1e-9)


def truncated_variance(k: float) -> float:
    """Variance of a standard normal truncated at +/- k."""
    phi = np.exp(-k * k / 2) / np.sqrt(2 * np.pi)
    return float(1 - 2 * k * phi / (2 * ndtr(k) - 1))


@dataclass(frozen=True)
class Eyes:
    """Per side (left, right): the pupil landmark's index and its fissure's (en, ex, ps, pi)."""

    pupil: tuple[int, int]
    fissure: tuple[tuple[int, ...], tuple[int, ...]]


@dataclass
class LandmarkStructure:
    """What every population's model shares: the landmark set, its symmetry, the eye rule and
    the prior over displacements from the base configuration (all mm)."""

    mset: MeasurementSet
    base: np.ndarray  # (L, 3)
    eyes: Eyes
    A: np.ndarray = field(init=False)  # (3L, F) free coordinates -> all coordinates (pupils from their fissures)
    c: np.ndarray = field(init=False)  # (3L,) the pupils' base depth offsets
    S: np.ndarray = field(init=False)  # (F, d) symmetric parameters -> free coordinates
    free_base: np.ndarray = field(init=False)  # (F,)

    def __post_init__(self):
        ids = self.mset.landmark_ids
        L = len(ids)
        self.mirror = np.array([ids.index(self._mirror_id(lid)) for lid in ids])
        pupils = set(self.eyes.pupil)
        midline = self.mset.midline
        # A pupil's x and y are free (p-p is measured); its depth is not (see pupil_depth).
        free = [3 * i + c for i in range(L) for c in range(3)
                if not (midline[i] and c == 0) and not (i in pupils and c == 2)]
        self.free = np.array(free)
        F = len(free)
        A = np.zeros((3 * L, F))
        A[self.free, np.arange(F)] = 1.0
        c = np.zeros(3 * L)
        flat = self.base.reshape(-1)
        for side in range(2):
            p, fis = self.eyes.pupil[side], self.eyes.fissure[side]
            row = 3 * p + 2
            for k in fis:
                A[row] += A[3 * k + 2] / len(fis)
            c[row] = self.pupil_depth_mm[side]
        self.A, self.c = A, c
        self.free_base = flat[self.free]
        # Symmetric parameters: a midline landmark's y and z; a pair's (x, y, z) of its left
        # landmark, mirrored (x negated) onto the right one.
        columns = {}
        S = []
        for j, coord in enumerate(free):
            i, axis = divmod(coord, 3)
            owner = min(i, self.mirror[i]) if not midline[i] else i
            key = (ids[owner].rsplit("_", 1)[0] if not midline[i] else ids[i], axis)
            sign = -1.0 if (not midline[i] and axis == 0 and ids[i].endswith("_r")) else 1.0
            if key not in columns:
                columns[key] = len(columns)
            S.append((j, columns[key], sign))
        self.S = np.zeros((F, len(columns)))
        for j, col, sign in S:
            self.S[j, col] = sign

    @staticmethod
    def _mirror_id(lid: str) -> str:
        if lid.endswith("_l"):
            return lid[:-2] + "_r"
        if lid.endswith("_r"):
            return lid[:-2] + "_l"
        return lid

    @cached_property
    def pupil_depth_mm(self) -> tuple[float, float]:
        """How far each pupil sits in front of its fissure's mean depth on the base mesh (mm).
        The globe keeps its size, so this stays: the eye rests behind the lids as on the base."""
        return tuple(float(self.base[p, 2] - self.base[list(f), 2].mean())
                     for p, f in zip(self.eyes.pupil, self.eyes.fissure))

    def configuration(self, q: np.ndarray) -> np.ndarray:
        """Free coordinates (..., F) -> landmarks (..., L, 3): `A q + c` as a scatter (A is a
        selection but for the pupils' depths), so a row's result is its own, bit for bit,
        whatever batch it is in."""
        flat = np.zeros(q.shape[:-1] + (len(self.base) * 3,))
        flat[..., self.free] = q
        return self.place_pupils(flat.reshape(*q.shape[:-1], -1, 3))

    def place_pupils(self, X: np.ndarray) -> np.ndarray:
        """Each pupil's depth (in place) its base distance in front of its fissure's mean depth."""
        for pupil, fissure, depth in zip(self.eyes.pupil, self.eyes.fissure, self.pupil_depth_mm):
            X[..., pupil, 2] = X[..., list(fissure), 2].mean(axis=-1) + depth
        return X

    @cached_property
    def prior(self) -> np.ndarray:
        """Prior covariance (F, F) of the free coordinates' displacements, in units of the
        population's prior scale (mm^2): each axis's scaling about the head's centroid (head
        size and proportions: SCALING_PRIOR relative SD) plus a local Gaussian kernel over the
        base landmarks (each axis on its own). A shear or a bend of the whole head is then a
        sum of many local moves and costs what they cost; a head can grow but not tilt its
        crown forward to meet a projected norm. Rigid motions are the fit's to forbid."""
        L = len(self.base)
        d = np.linalg.norm(self.base[:, None] - self.base[None], axis=-1)
        length = float(np.median(np.sort(d, axis=1)[:, PRIOR_NEIGHBOURS]))
        kernel = (1 - PRIOR_NUGGET) * np.exp(-(d / length) ** 2 / 2) + PRIOR_NUGGET * np.eye(L)
        P = np.kron(kernel, np.eye(3))
        centred = self.base - self.base.mean(axis=0)
        for axis in range(3):
            field = np.zeros((L, 3))
            field[:, axis] = centred[:, axis] * SCALING_PRIOR
            P += np.outer(field.reshape(-1), field.reshape(-1))
        return P[np.ix_(self.free, self.free)]

    @cached_property
    def rigid_projector(self) -> np.ndarray:
        """(F, F): the projector onto rigid motions of the whole head (3 translations, 3
        rotations about the base centroid) in free coordinates. Such motions change no
        straight-line distance, but they do change a projection (a nod moves v-n along y), so
        a fit left free to use them would tilt the head to meet a projected norm."""
        centred = self.base - self.base.mean(axis=0)
        modes = []
        for axis in range(3):
            t = np.zeros_like(self.base)
            t[:, axis] = 1.0
            modes += [t.reshape(-1), np.cross(np.eye(3)[axis], centred).reshape(-1)]
        R = np.array(modes).T[self.free]
        Qr, _ = np.linalg.qr(R)
        return Qr @ Qr.T

    @cached_property
    def symmetric_prior(self) -> np.ndarray:
        Sp = np.linalg.pinv(self.S)
        return Sp @ self.prior @ Sp.T


@dataclass
class LandmarkModel:
    """One population and sex: mean configuration, factors and asymmetry rule (mm)."""

    structure: LandmarkStructure
    mset: MeasurementSet  # with this population's definitions
    mean_q: np.ndarray  # (F,) free coordinates of the mean configuration
    G: np.ndarray  # (F, K) factors (already mapped from the symmetric subspace)
    target_mean: np.ndarray  # (M,) the norms' means
    target_sd: np.ndarray  # (M,)
    bound_mean: np.ndarray  # (M,) the model's own mean and SD of each measurement: the +/- k SD bounds
    bound_sd: np.ndarray  # (M,)   (equal to the norms for measured norms; a derived one is soft)
    truncate_sd: float
    asymmetry: float = 1.0  # strength: 1 is the thesis's +/- 5 %
    # Age (set_ages): the free coordinates' change per year of age (F,), what it does to each
    # measurement (M,) mm/year, and the age the mean configuration has; none: no change.
    age_step: np.ndarray | None = None
    age_response: np.ndarray | None = None
    reference_age: float = float("nan")

    ARRAYS = ("mean_q", "G", "target_mean", "target_sd", "bound_mean", "bound_sd")

    # ------------------------------------------------------------ age

    def set_ages(self, slopes: dict[str, float], reference_age: float) -> None:
        """The population's change with age (anthropometry.ages), as one direction in landmark
        space: the smallest change under the shape prior (symmetric, no rigid motion) whose
        linear effect on the measurements with records meets their slopes per year. What the
        records do not measure moves as the prior carries it along (a longer face lengthens
        the nose's neighbourhood with it), as the mean's fit does."""
        st = self.structure
        rows = np.array([k for k, mid in enumerate(self.mset.ids) if mid in slopes], dtype=int)
        F = len(st.free)
        if not len(rows):
            self.age_step, self.age_response, self.reference_age = np.zeros(F), np.zeros(len(self.mset.ids)), float("nan")
            return
        J = self.mset.jacobian_rows(st.configuration(self.mean_q)) @ st.A  # (M, F)
        non_rigid = np.eye(F) - st.rigid_projector
        Sp = np.linalg.pinv(st.S)
        P_s = Sp @ non_rigid @ st.prior @ non_rigid @ Sp.T
        Js = J[rows] @ st.S
        target = np.array([slopes[self.mset.ids[k]] for k in rows])
        C = Js @ P_s @ Js.T
        sd2 = self.target_sd[rows] ** 2
        ridge = AGE_RIDGE * np.trace(C) / len(rows) * np.diag(sd2 / sd2.mean())
        step_s = P_s @ Js.T @ np.linalg.solve(C + ridge, target)
        self.age_step = st.S @ step_s
        self.age_response = J @ self.age_step
        self.reference_age = float(reference_age)

    def _years(self, ages: np.ndarray | None) -> np.ndarray | None:
        """(N,) years from the reference age (an age of NaN: 0); None where the model has no
        ages or none are given."""
        if ages is None or self.age_step is None or not np.isfinite(self.reference_age):
            return None
        return np.nan_to_num(np.asarray(ages, dtype=float) - self.reference_age)

    def age_shift(self, ages: np.ndarray | None) -> np.ndarray | None:
        """(N, F) the free coordinates' change for members aged `ages` (N,) years; None where
        the model has no ages or none are given (an age of NaN: no change)."""
        years = self._years(ages)
        return None if years is None else years[:, None] * self.age_step[None]

    # ------------------------------------------------------------ sampling

    def configurations(self, z: np.ndarray, a: np.ndarray, shift: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Landmarks (N, L, 3) mm for factor draws z (N, K), region asymmetries a (N, R) and
        age shifts (N, F) (age_shift; None: none), and their measurements (N, M) mm.

        The drawn asymmetry comes on top of the population's own left/right differences (its
        side means and side spreads, which the factors carry). Where it would change a pair's
        relative difference by more than the limit times the strength (a chord across
        regions), or leave a pair differing by more than the limit itself, it is halved until
        it does not."""
        # One (1, K) x (K, F) product per member (a stacked matmul): a row's result does not
        # depend on the batch it is in, as one product over the batch's rows need not.
        q = self.mean_q + np.matmul(z[:, None, :], self.G.T)[:, 0]
        if shift is not None:
            q = q + shift
        unscaled = self.structure.configuration(q)
        own_difference = _pair_difference(self.mset.measure(unscaled), self.mset)
        X = self.place_pupils(self.apply_asymmetry(unscaled, a))
        values = self.mset.measure(X)
        limit = ASYMMETRY_LIMIT * max(self.asymmetry, 1e-9)
        a = np.array(a, dtype=float)
        todo = np.arange(len(X))
        for _halving in range(ASYMMETRY_HALVINGS):
            total = _pair_difference(values[todo], self.mset)
            drawn = total - own_difference[todo]
            todo = todo[((np.abs(drawn) > limit) | (np.abs(total) > ASYMMETRY_LIMIT)).any(axis=1)]
            if not len(todo):
                break
            a[todo] /= 2
            X[todo] = self.place_pupils(self.apply_asymmetry(unscaled[todo], a[todo]))
            values[todo] = self.mset.measure(X[todo])
        return X, values

    def place_pupils(self, X: np.ndarray) -> np.ndarray:
        """Each pupil's depth from its fissure again (after the asymmetry moved the fissure)."""
        return self.structure.place_pupils(X.copy())

    @cached_property
    def regions(self) -> tuple[list[str], list[np.ndarray], list[np.ndarray]]:
        """The thesis's asymmetry regions (those with left/right measures), per region the left
        landmarks it scales (each in the region with the most pairs that names it) and the
        midline landmarks its pairs reach to (the centre of the scaling; none: each side's
        own centroid)."""
        ms = self.mset
        pairs_in: dict[str, list] = {}
        for k in ms.left_rows:
            pairs_in.setdefault(ms.measurements[k].region, []).append(ms.measurements[k])
        names = sorted(pairs_in, key=lambda r: (-len(pairs_in[r]), r))
        taken: set[int] = set()
        members, anchors = [], []
        for region in names:
            idx, mid = [], set()
            for m in pairs_in[region]:
                for lid in (m.a, m.b):
                    i = ms.landmark_index[lid]
                    if ms.midline[i]:
                        mid.add(i)
                    elif i not in taken and lid.endswith("_l"):
                        taken.add(i)
                        idx.append(i)
            members.append(np.array(sorted(idx), dtype=int))
            anchors.append(np.array(sorted(mid), dtype=int))
        return names, members, anchors

    def apply_asymmetry(self, X: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Per region, its left landmarks scaled by (1 + a/2) and their mirrors by (1 - a/2),
        about the midline landmarks its pairs reach to (or each side's centroid where they
        reach none, as within an eye or an ear): a distance within one side changes by exactly
        that factor, one to the midline by about it, so the region's left/right difference is a."""
        X = X.copy()
        mirror = self.structure.mirror
        _names, members, anchors = self.regions
        for r, (left, anchor) in enumerate(zip(members, anchors)):
            if not len(left):
                continue
            for idx, sign in ((left, 1.0), (mirror[left], -1.0)):
                centre = X[..., anchor if len(anchor) else idx, :].mean(axis=-2, keepdims=True)
                X[..., idx, :] = centre + (X[..., idx, :] - centre) * (1 + sign * a[..., r, None, None] / 2)
        return X

    def mean_faces(self, ages: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mean face at each age (N,) years (NaN: the reference age): landmarks (N, L, 3) mm
        and their measurements (N, M) mm, with every factor and every region's asymmetry at
        zero (each side keeps the population's own side mean). Its values are a configuration's,
        so they agree with one another as a draw's do; on the measured norms they are within
        0.04 SD of the norms' means (3DFN's sto-sl: 0.03 SD), where the model's sample meets them
        to about 0.01 SD: the rest is the chords' curvature over the spread."""
        ages = np.asarray(ages, dtype=float)
        K, R = self.G.shape[1], len(self.regions[0])
        return self.configurations(np.zeros((len(ages), K)), np.zeros((len(ages), R)), self.age_shift(ages))

    def draw(self, streams: MemberStreams, block: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Members' factor draws z (N, K) and region asymmetries a (N, R): block `block` of
        each member's own stream (draw t of a member is its block t)."""
        K, R = self.G.shape[1], len(self.regions[0])
        u = streams.uniforms(block, K + 3 * R)
        z = truncated_normal(u[:, :K], self.truncate_sd)
        return z, region_asymmetry(u[:, K:].reshape(-1, 3, R), ASYMMETRY_LIMIT * self.asymmetry)

    def sample_batch(self, streams: MemberStreams, ages: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Members' landmarks (N, L, 3) mm and their measurements (N, M) mm (see `bounded_draws`)."""
        return self.bounded_draws(streams, ages)[2:]

    def bounded_draws(self, streams: MemberStreams, ages: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Members' draws z (N, K) and a (N, R), their landmarks (N, L, 3) mm and measurements
        (N, M) mm, each member from its own stream and at its age (N,) years (None: the
        reference age), every measurement within +/- k SD of the model's spread about its
        mean at that age: a member outside is drawn again from its stream's next block, up to
        REDRAWS draws in all, then its last draw is pulled toward the mean until it is inside.
        The batch only groups the arithmetic: each member's numbers are its stream's alone."""
        shift = self.age_shift(ages)
        moved = self._bound_shift(ages, len(streams))

        def at(rows):
            return None if shift is None else shift[rows]

        z, a = self.draw(streams)
        X, values = self.configurations(z, a, shift)
        todo = np.where(~self.within_bounds(values, moved))[0]
        for attempt in range(1, REDRAWS):
            if not len(todo):
                return z, a, X, values
            z[todo], a[todo] = self.draw(streams[todo], attempt)
            X[todo], values[todo] = self.configurations(z[todo], a[todo], at(todo))
            todo = todo[~self.within_bounds(values[todo], moved[todo])]
        for shrink in np.linspace(0.95, 0.0, 20):
            if not len(todo):
                break
            z[todo], a[todo] = z[todo] * shrink, a[todo] * shrink
            X[todo], values[todo] = self.configurations(z[todo], a[todo], at(todo))
            todo = todo[~self.within_bounds(values[todo], moved[todo])]
        return z, a, X, values

    def _bound_shift(self, ages: np.ndarray | None, n: int) -> np.ndarray:
        """(N, M) mm: how far each member's bounds move with its age (the linear response)."""
        years = self._years(ages)
        if years is None:
            return np.zeros((n, len(self.bound_mean)))
        return years[:, None] * self.age_response[None]

    def condition(self, z0: np.ndarray, a: np.ndarray, observe, targets: np.ndarray,
                  shift: np.ndarray | None = None) -> np.ndarray:
        """The factor draws nearest z0 (N, K) whose configurations (with asymmetries a) show
        `targets` (N, R) in `observe(X) -> (values (N, R), d values / d coordinates (N, R, 3L))`.

        For a Gaussian z0 and linear observations this is an exact draw from the conditional
        distribution given the observed values (conditioning by kriging: z0 + C'(CC')^+ (t - C z0),
        C = d observation / d z); chords are not linear, so the correction is repeated at the
        current z (Gauss-Newton on the nearest point), CONDITION_STEPS at most. Values the
        factors cannot show (a locked left/right difference) are met as closely as
        they allow (the pseudo-inverse); the joint solver makes them exact afterwards."""
        z = np.array(z0, dtype=float)
        AG = self.structure.A @ self.G  # (3L, K)
        for _step in range(CONDITION_STEPS):
            X, _values = self.configurations(z, a, shift)
            seen, jac = observe(X)
            miss = targets - seen
            if np.abs(miss).max(initial=0.0) < CONDITION_TOLERANCE_MM:
                break
            C = jac @ AG  # (N, R, K)
            rhs = miss + np.einsum("nrk,nk->nr", C, z - z0)
            z = z0 + np.einsum("nkr,nr->nk", np.linalg.pinv(C, rcond=CONDITION_RCOND), rhs)
        return z

    def within_bounds(self, values: np.ndarray, moved: np.ndarray | None = None) -> np.ndarray:
        """Which members' measurements (N, M) lie within +/- k SD of the model's spread (about
        its mean moved by `moved` (N, M) mm, the members' ages)."""
        centre = self.bound_mean if moved is None else self.bound_mean + moved
        z = np.abs(values - centre) / self.bound_sd
        return (z <= self.truncate_sd).all(axis=-1)

    def measure(self, X: np.ndarray) -> np.ndarray:
        return self.mset.measure(X)


@one_blas_thread  # cached on disk: the same bits whatever process fits it
def fit_landmark_model(structure: LandmarkStructure, mset: MeasurementSet, norms: dict[str, Norm],
                       correlations: dict[tuple[str, str], float], truncate_sd: float) -> tuple[LandmarkModel, dict]:
    """Fit one population and sex (see the module's docstring). Returns the model and its fit
    report: per measurement the sample's mean error (SD units) and SD ratio, and the mean
    absolute correlation error over the pairs with individual records."""
    ids = mset.ids
    M = len(ids)
    mu = np.array([norms[i].mean for i in ids])
    sd = np.array([norms[i].sd for i in ids])
    softness = np.array([SOFTNESS[derivation_of(norms[i])] for i in ids])
    is_measure = np.array([m.role == "measure" for m in mset.measurements])
    # A link (n-se) ties two landmark conventions together and is met like data.
    softness = np.where(is_measure, softness, SOFTNESS["data"])
    W = 1.0 / (sd * softness) ** 2
    spread_softness = np.array([SPREAD_SOFTNESS[derivation_of(norms[i])] if m.role == "measure" else
                                SPREAD_SOFTNESS["data"] for i, m in zip(ids, mset.measurements)])
    W_spread = 1.0 / (sd * spread_softness) ** 2

    known_r = np.eye(M)
    known = np.zeros((M, M), bool)
    for (a, b), r in correlations.items():
        if a in mset.by_id and b in mset.by_id:
            i, j = ids.index(a), ids.index(b)
            known_r[i, j] = known_r[j, i] = r
            known[i, j] = known[j, i] = True

    st = structure
    F = len(st.free)
    # The prior's scale: half the median variance of the measured norms, so a landmark's free
    # wobble is what one end of a typical measured distance contributes to its spread.
    measured_var = [norms[i].sd ** 2 for i in ids if not norms[i].derived]
    prior_scale = float(np.median(measured_var)) / 2
    P_inv = np.linalg.inv(st.prior * prior_scale)
    # The mean face departs from mirror symmetry only as far as the side means ask: a
    # left/right difference costs MEAN_ASYMMETRY_STIFFNESS times a symmetric change.
    anti = np.eye(F) - st.S @ np.linalg.pinv(st.S)
    rigid = RIGID_STIFFNESS * st.rigid_projector / prior_scale
    P_inv_mean = P_inv + MEAN_ASYMMETRY_STIFFNESS * anti.T @ anti / prior_scale + rigid
    P_s = st.symmetric_prior * prior_scale
    P_s_inv = np.linalg.inv(P_s) + st.S.T @ rigid @ st.S

    def jacobian(q: np.ndarray) -> np.ndarray:
        X = st.configuration(q)
        return mset.jacobian_rows(X) @ st.A  # (M, F)

    # Fixed whitened truncated normals: the linear part of the fit meets its targets exactly.
    rng = np.random.Generator(np.random.PCG64(FIT_SEED))
    K = M
    Z = truncated_normal(rng.random((FIT_SAMPLE, K)), truncate_sd)
    Z -= Z.mean(axis=0)
    cov = Z.T @ Z / FIT_SAMPLE
    Z = Z @ np.linalg.inv(np.linalg.cholesky(cov)).T * np.sqrt(truncated_variance(truncate_sd))
    zero_a = None

    lin_mu, lin_sd, lin_R = mu.copy(), sd.copy(), None
    q = st.free_base.copy()
    model = None
    report: dict = {}
    bound_mean, bound_sd = mu, sd
    for iteration in range(FIT_ITERATIONS + 1):
        q = _fit_mean(q, st, mset, lin_mu, W, P_inv_mean, jacobian)
        J = jacobian(q)
        Js = J @ st.S
        if lin_R is None:
            # The targets stay the records' own numbers; what the factors are built from is
            # the nearest correlation matrix (the merge need not be positive definite).
            R = target_correlation(Js, P_s, known_r, known, mset)
            lin_R = nearest_correlation(R)
        # Factors: J_s G1 = C (C C' = Sigma) in the weighted least-squares sense. What no
        # measurement constrains moves only as the prior carries it along with what does: a
        # free wobble of its own (the prior's posterior spread) folded mouth corners and lids
        # in 24 % of members, against 9 % without it (600 members, all populations).
        Sigma = lin_R * np.outer(lin_sd, lin_sd)
        w, V = np.linalg.eigh(Sigma)
        C = V * np.sqrt(np.clip(w, 0, None))
        # The factors live in the symmetric subspace, so the sides share one spread: where the
        # published side SDs differ (3DFN women en-ex 1.99 vs 1.88 mm) both get about their
        # pooled SD. A mirror-breaking part could meet each side, but then a scan's left
        # landmarks no longer carry its right ones (filled-in values 1.8 -> 3.6 mm off).
        Hs = Js.T @ (W_spread[:, None] * Js) + P_s_inv
        G = st.S @ np.linalg.solve(Hs, Js.T @ (W_spread[:, None] * C))
        model = LandmarkModel(st, mset, q.copy(), G, mu, sd, bound_mean, bound_sd, truncate_sd)
        if zero_a is None:
            zero_a = region_asymmetry(rng.random((FIT_SAMPLE, 3, len(model.regions[0]))), ASYMMETRY_LIMIT)
        X, values = model.configurations(Z, zero_a)
        # The bounds follow the model's own spread of each measurement (a derived norm's SD
        # is a guess the geometry may not share); for measured norms the two agree once fitted.
        # Settled halfway, so the last rounds correct a fixed distribution, not a moving one.
        if iteration <= FIT_ITERATIONS // 2:
            bound_mean, bound_sd = values.mean(axis=0), values.std(axis=0)
        model.bound_mean, model.bound_sd = bound_mean, bound_sd
        if not (np.isfinite(values).all() and (bound_sd > 0).all()):
            raise CrowdfaceError("the landmark model's fit made faces without finite measurements (is the base "
                                 "mesh's landmark file right?)")
        keep = model.within_bounds(values)
        if keep.sum() <= M:
            # Too few to estimate M measurements' correlations (the fit would divide by nothing:
            # of the 8,192 faces of 3DFN women's fitted model, at +/- 1.25 SD none kept all 74
            # inside, at 1.5 SD 22, at 2 SD 1,839, at 3 SD 7,631).
            raise CrowdfaceError(f"truncation (--truncate) {truncate_sd:g}: of the {FIT_SAMPLE} faces drawn to fit "
                                 f"the model, {int(keep.sum())} keep all {M} measurements within +/- {truncate_sd:g} "
                                 f"SD; more than {M} are needed to fit their correlations: use a larger truncation "
                                 "(the default is 3 SD)")
        values = values[keep]
        got_mu, got_sd = values.mean(axis=0), values.std(axis=0)
        got_R = np.corrcoef(values.T)
        report = {"mean_error_sd": (got_mu - mu) / sd, "sd_ratio": got_sd / sd,
                  "correlation_mae": float(np.abs(got_R - R)[known].mean()) if known.any() else None,
                  "redrawn_fraction": float(1 - keep.mean())}
        if iteration == FIT_ITERATIONS:
            break
        lin_mu = lin_mu + MEAN_DAMPING * (mu - got_mu)
        lin_sd = lin_sd * np.clip(sd / got_sd, 0.7, 1.4) ** SPREAD_DAMPING
        # Correlations the records give are corrected toward them; the others are left to
        # what the geometry made of them, so the targets stay ones a face can have.
        lin_R = np.where(known, np.clip(lin_R + (R - got_R), -0.99, 0.99), got_R)
        np.fill_diagonal(lin_R, 1.0)
        lin_R = nearest_correlation(lin_R)
    return model, report


def target_correlation(Js: np.ndarray, P_s: np.ndarray, known_r: np.ndarray, known: np.ndarray,
                       mset: MeasurementSet) -> np.ndarray:
    """The correlations the fit aims at: the individual records' where they exist; elsewhere
    the geometry's own, as the prior moves the landmarks (near-collinear chords such as
    sn-sto, sn-ls and ls-sto, or ex-ex, en-en and en-ex, are bound to vary together, and a
    guessed correlation would ask for the impossible); left and right of a pair fully (the
    symmetric part: the asymmetry adds the rest)."""
    C = Js @ P_s @ Js.T
    d = np.sqrt(np.diag(C))
    R = np.where(known, known_r, C / np.outer(d, d))
    for k_l, k_r in zip(mset.left_rows, mset.right_rows):
        R[k_l, k_r] = R[k_r, k_l] = 1.0
    np.fill_diagonal(R, 1.0)
    return R


def _fit_mean(q: np.ndarray, st: LandmarkStructure, mset: MeasurementSet, target: np.ndarray, W: np.ndarray,
              P_inv: np.ndarray, jacobian) -> np.ndarray:
    """The configuration whose measurements meet `target` (weighted by W) nearest the base
    shape under the prior: Gauss-Newton with backtracking (chords are not linear)."""
    def objective(q):
        r = target - mset.measure(st.configuration(q))
        d = q - st.free_base
        return float(W @ (r * r) + d @ P_inv @ d)

    f = objective(q)
    for _ in range(MEAN_STEPS):
        J = jacobian(q)
        r = target - mset.measure(st.configuration(q))
        g = J.T @ (W * r) - P_inv @ (q - st.free_base)
        step = np.linalg.solve(J.T @ (W[:, None] * J) + P_inv, g)
        for alpha in (1.0, 0.5, 0.25, 0.1, 0.03):
            trial = q + alpha * step
            f_trial = objective(trial)
            if f_trial < f:
                break
        else:
            break
        converged = f - f_trial < 1e-10 * max(f, 1.0)
        q, f = trial, f_trial
        if converged:
            break
    return q


