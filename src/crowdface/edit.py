"""Editing one member of a crowd: the operations the studio (and scripts) perform.

Each operation takes a `Crowd` and returns a new one (the old one is never changed). A member
is a landmark configuration: a changed measurement is solved from the member's current
landmarks (the joint solver: what the request leaves free stays where it was), a dragged
landmark goes where it is dragged and the measurements follow it, and the achieved values
are re-measured on the mesh the crowd's own engine makes (the same sampler, solver and rig
as `crowdface generate`).
"""

from __future__ import annotations

import numpy as np

from crowdface.anthropometry.populations import complete_norms, load_populations
from crowdface.anthropometry.sampling import CrowdSampler
from crowdface.anthropometry.streams import MEASURE_STREAM, MemberStreams
from crowdface.anthropometry.body import BODY_IDS, BODY_MEASURES, draw_bodies, tolerance
from crowdface.crowd import DEFAULT_TRUNCATE_SD, STORED_DECIMALS, Crowd, NormTable, group_key, stored, stored_array
from crowdface.errors import CrowdfaceError
from crowdface.geometry.body import AGE_STAGES, CONTROLS, age_weights
from crowdface.geometry.nuance import NUANCE_IDS, draw_nuance

# No face is meant beyond these. The largest norm shipped, v-gn of NIOSH African-American
# men, reaches 306 mm at mean + 6 SD; 500 mm leaves room for caricature and none for a typo.
MAX_MEASURE_MM = 500.0
# A dragged landmark stays within 10 m of the base mesh's origin (the feet); a farther one is no drag.
MAX_COORDINATE_MM = 10_000.0
# An edit asks for a face within 4 SD of the member's own norms, the plausible range issue 9
# sets as the default: the samplers stop at 3 SD, and beyond 4 the rig tears lips and chin.
PLAUSIBLE_SD = 4.0


def _with_requested(crowd: Crowd, i: int, requested: np.ndarray, **changes) -> Crowd:
    requested = stored_array(requested)
    geometry = crowd.geometry(i, requested)
    return _reshaped(crowd.with_member(i, landmarks=stored_array(geometry.landmarks), requested=requested,
                                       achieved=stored_array(geometry.achieved), **changes), i)


def _with_landmarks(crowd: Crowd, i: int, landmarks: np.ndarray, **changes) -> Crowd:
    """Member i made of `landmarks` (mm): its requested values are what they measure."""
    landmarks = stored_array(landmarks)
    at = crowd.with_member(i, landmarks=landmarks)
    geometry = at.geometry(i)
    requested = stored_array(crowd.mset_of(i).measure(landmarks))
    if (requested <= 0).any():
        bad = [crowd.measurement_ids[k] for k in np.where(requested <= 0)[0]]
        raise CrowdfaceError(f"that face would measure {', '.join(bad[:3])} as zero or less: not a face")
    return _reshaped(at.with_member(i, requested=requested, achieved=stored_array(geometry.achieved), **changes), i)


def _reshaped(crowd: Crowd, i: int, body_requested: np.ndarray | None = None) -> Crowd:
    """Member i's body solved again for its face (a new head changes the stature) and its
    body values (`body_requested`, default its own), and measured on the mesh."""
    if not crowd.has_bodies:
        return crowd
    requested = crowd.body_requested[i] if body_requested is None else stored_array(body_requested)
    controls = stored_array(crowd.solve_bodies([i], requested[None])[0])
    at = crowd.with_member(i, body_requested=requested, body_controls=controls)
    achieved = at.measure_bodies(at.meshes(i, i + 1))[0]
    return at.with_member(i, body_achieved=stored_array(achieved))


def _body_drawn(crowd: Crowd, i: int, head_values: np.ndarray, rerolls: int) -> np.ndarray:
    """Member i's body values (B,) as draw number `rerolls` makes them, given its head."""
    key = group_key(crowd.member_populations[i], crowd.sexes[i])
    head = crowd.norms_of(i)
    return stored_array(draw_bodies(crowd.body_norms[key], np.asarray(head_values)[None], head.mean, head.sd,
                                    crowd.measurement_ids, crowd.spec.seed, [i], rerolls, crowd.spec.truncate_sd,
                                    crowd.ages[i:i + 1])[0])


def checked_body_id(body_id: str) -> str:
    if body_id not in BODY_IDS:
        raise CrowdfaceError(f"unknown body measure '{body_id}' (use one of {', '.join(BODY_IDS)})")
    return body_id


def checked_body_value(body_id: str, value) -> float:
    """A requested body value: a finite positive number (mm; weight in kg)."""
    checked_body_id(body_id)
    unit = BODY_MEASURES[BODY_IDS.index(body_id)].unit
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise CrowdfaceError(f"{body_id}: {value!r} is not a number of {unit}")
    value = float(value)
    if not np.isfinite(value) or stored(value) <= 0:
        raise CrowdfaceError(f"{body_id}: {value} is not a positive number of {unit}")
    return stored(value)


def body_within_norms(crowd: Crowd, member_id: str, values: dict[str, float],
                      limit_sd: float = PLAUSIBLE_SD) -> tuple[dict[str, float], dict[str, str]]:
    """Body `values` limited to mean +/- limit_sd SD of the member's body norms, with notes."""
    i = crowd.index_of(member_id)
    if not crowd.has_bodies:
        raise CrowdfaceError("this crowd has no bodies (an older crowd file or a custom base mesh)")
    norms = crowd.member(i).body_norms
    kept, notes = {}, {}
    for bid, value in values.items():
        k = BODY_IDS.index(checked_body_id(bid))
        kept[bid], note = _limited(bid, checked_body_value(bid, value), norms.mean[k], norms.sd[k],
                                   BODY_MEASURES[k].unit, limit_sd)
        if note:
            notes[bid] = note
    return kept, notes


def _limited(name: str, value: float, mean: float, sd: float, unit: str, limit_sd: float) -> tuple[float, str]:
    """`value` limited to mean +/- limit_sd SD (and above zero), and a note where it was."""
    low = max(float(mean - limit_sd * sd), 10.0 ** -STORED_DECIMALS)
    high = float(mean + limit_sd * sd)
    kept = min(max(value, low), high)
    if kept == value:
        return kept, ""
    return kept, (f"{name}: {value:g} {unit} is beyond {limit_sd:g} SD of the norm "
                  f"({mean:.1f} +/- {sd:.1f} {unit}); limited to {kept:.1f} {unit}")


def set_body(crowd: Crowd, member_id: str, values: dict[str, float]) -> Crowd:
    """Set body values (mm, weight kg) of one member: its body is solved again to meet them."""
    i = crowd.index_of(member_id)
    if not crowd.has_bodies:
        raise CrowdfaceError("this crowd has no bodies (an older crowd file or a custom base mesh)")
    row = np.array(crowd.body_requested[i])
    for bid, value in values.items():
        value = checked_body_value(bid, value)
        row[BODY_IDS.index(bid)] = value
    return _reshaped(crowd, i, row)


def _with_body_drawn(crowd: Crowd, i: int, head_values: np.ndarray, rerolls: int) -> Crowd:
    """The crowd with member i's body values as its draw makes them (solved by the face edit
    that follows)."""
    if not crowd.has_bodies:
        return crowd
    nuance = stored_array(draw_nuance(crowd.spec.seed, [i], rerolls, crowd.spec.nuance)[0])
    return crowd.with_member(i, body_requested=_body_drawn(crowd, i, head_values, rerolls), nuance=nuance)


def checked_length(measurement_id: str, value) -> float:
    """A requested value in mm: a finite positive number that stays positive once stored."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise CrowdfaceError(f"{measurement_id}: {value!r} is not a length in mm")
    try:
        value = float(value)
    except OverflowError:
        raise CrowdfaceError(f"{measurement_id}: {value:.3g} is not a length in mm") from None
    if not np.isfinite(value) or stored(value) <= 0:
        raise CrowdfaceError(f"{measurement_id}: {value} is not a positive length in mm")
    if value > MAX_MEASURE_MM:
        raise CrowdfaceError(f"{measurement_id}: {value:g} mm is beyond any face (at most {MAX_MEASURE_MM:g} mm)")
    return stored(value)


def requested_row(crowd: Crowd, i: int, values: dict[str, float]) -> np.ndarray:
    """Member i's requested values with `values` (measurement id -> mm) applied."""
    row = np.array(crowd.requested[i])
    for mid, value in values.items():
        row[crowd.column(mid)] = checked_length(mid, value)
    return row



def within_norms(crowd: Crowd, member_id: str, values: dict[str, float],
                 limit_sd: float = PLAUSIBLE_SD) -> tuple[dict[str, float], dict[str, str]]:
    """`values` limited to mean +/- limit_sd SD of the member's norms, and a note (mm) for each
    value that was limited."""
    i = crowd.index_of(member_id)
    norms = crowd.norms_of(i)
    kept, notes = {}, {}
    for mid, value in values.items():
        k = crowd.column(mid)
        kept[mid], note = _limited(mid, checked_length(mid, value), norms.mean[k], norms.sd[k], "mm", limit_sd)
        if note:
            notes[mid] = note
    return kept, notes


def set_requested(crowd: Crowd, member_id: str, values: dict[str, float]) -> Crowd:
    """Set requested values (mm) of one member; unknown ids and non-positive values are refused."""
    i = crowd.index_of(member_id)
    return _with_requested(crowd, i, requested_row(crowd, i, values))


def _as_drawn(crowd: Crowd, i: int, landmarks: np.ndarray, values: np.ndarray, **changes) -> Crowd:
    """Member i as a draw made it: a gaussian draw is its landmarks (its requests what they
    measure); a thesis draw requests its numbers, and `landmarks` are their solved face."""
    if crowd.spec.sampler == "gaussian":
        return _with_landmarks(crowd, i, landmarks, **changes)
    at = crowd.with_member(i, landmarks=stored_array(landmarks))
    return _reshaped(at.with_member(i, requested=stored_array(values), achieved=stored_array(at.geometry(i).achieved),
                                    **changes), i)


def _sampler(crowd: Crowd, sampler: str | None = None, truncate_sd: float | None = None) -> CrowdSampler:
    """The crowd's own sampler (or `sampler`, with the crowd's seed, truncation (or
    `truncate_sd`), asymmetry and randomize_faces)."""
    pops = load_populations()
    missing = sorted(pid for pid in crowd.populations if pid not in pops)
    if missing:
        raise CrowdfaceError(f"population(s) {', '.join(missing)} not installed here: cannot draw members")
    for i in {crowd.groups.index(g) for g in set(crowd.groups)}:
        population, sex = crowd.groups[i]
        now = NormTable.from_norms(complete_norms(pops[population], sex, crowd.base_values, crowd.mset, pops), crowd.mset)
        then = crowd.norms[group_key(population, sex)]
        if not (np.allclose(now.mean, then.mean) and np.allclose(now.sd, then.sd)):
            raise CrowdfaceError(f"the norms of {population} ({sex}) changed since the crowd was made: "
                                 "a draw would come from other norms than its crowd")
    spec = crowd.spec
    sampler = sampler or spec.sampler
    return CrowdSampler(spec.size, spec.female_percent, spec.mix, spec.seed, sampler, crowd.base_values, pops,
                        spec.truncate_sd if truncate_sd is None else truncate_sd,
                        structure=crowd.engine.landmark_structure if sampler == "gaussian" else None,
                        asymmetry=spec.asymmetry, ages=spec.ages, randomize_faces=spec.randomize_faces)


def _landmark_model(crowd: Crowd, i: int):
    """Member i's population model in landmark space; for a crowd the thesis sampler drew (its
    faces have no truncation: only its bodies take the crowd's), at the default one, which the
    model's fit always allows."""
    population, sex = crowd.groups[i]
    truncation = None if crowd.spec.sampler == "gaussian" else DEFAULT_TRUNCATE_SD
    return _sampler(crowd, "gaussian", truncation).model(population, sex)


def _drawn(crowd: Crowd, i: int, rerolls: int) -> tuple[np.ndarray, np.ndarray]:
    """Member i as draw number `rerolls` made it: landmarks (L, 3) and values (M,), mm."""
    draw = _sampler(crowd).member(i, stream=MEASURE_STREAM + rerolls)
    if draw.landmarks is not None:
        return draw.landmarks, draw.values
    table = crowd.norms_of(i)
    landmarks = crowd.engine.solve(draw.values[None], table.weights, crowd.faces.solver, table.mset)[0]
    return landmarks, draw.values


def reset_member(crowd: Crowd, member_id: str, ids: list[str] | None = None) -> Crowd:
    """Back to the sampled face (all of it), or the sampled values of `ids` (solved from the
    member's current face)."""
    i = crowd.index_of(member_id)
    for mid in ids or []:
        crowd.mset.get(mid)
    if ids is None:
        landmarks, _values = _drawn(crowd, i, int(crowd.rerolls[i]))
        crowd = _with_body_drawn(crowd, i, crowd.sampled[i], int(crowd.rerolls[i]))
        return _as_drawn(crowd, i, landmarks, crowd.sampled[i])
    reset = np.isin(crowd.measurement_ids, ids)
    return _with_requested(crowd, i, np.where(reset, crowd.sampled[i], crowd.requested[i]))


def reroll_member(crowd: Crowd, member_id: str, locked: list[str]) -> Crowd:
    """Draw the member anew (a fresh, reproducible stream per re-roll). Locked measurements
    keep their values: in landmark space the fresh draw is conditioned on them (what they
    imply for the rest follows, as in the population: a locked long face brings its
    correlated measures along), then the joint solver meets them exactly.

    In a crowd whose faces are not randomized (CrowdSpec.randomize_faces false) the face comes
    back as its population's mean for its sex and age, edits and locks notwithstanding: there
    is no draw to keep a value against. Its body and nuance are drawn anew, as in any re-roll."""
    i = crowd.index_of(member_id)
    for mid in locked:
        crowd.mset.get(mid)
    rerolls = int(crowd.rerolls[i]) + 1
    keep = np.isin(crowd.measurement_ids, locked) & crowd.spec.randomize_faces
    if crowd.spec.sampler == "gaussian" and keep.any():
        model = _landmark_model(crowd, i)
        age = crowd.ages[i:i + 1]
        z, a, _X, _values = model.bounded_draws(MemberStreams(crowd.spec.seed, [i], MEASURE_STREAM + rerolls), age)
        rows = np.flatnonzero(keep)
        shift = model.age_shift(age)
        z = model.condition(z, a, _observe_measurements(model.mset, rows), crowd.requested[i][rows][None], shift)
        landmarks, values = (v[0] for v in model.configurations(z, a, shift))
    else:
        landmarks, values = _drawn(crowd, i, rerolls)
    sampled = np.where(keep, crowd.sampled[i], stored_array(values))
    crowd = _with_body_drawn(crowd, i, sampled, rerolls)
    if not keep.any():
        return _as_drawn(crowd, i, landmarks, sampled, sampled=sampled, rerolls=rerolls)
    fresh = crowd.with_member(i, landmarks=stored_array(landmarks), requested=stored_array(values), rerolls=rerolls)
    requested = np.where(keep, crowd.requested[i], stored_array(values))
    return _with_requested(fresh, i, requested, sampled=sampled)


def _observe_measurements(mset, rows: np.ndarray):
    """For LandmarkModel.condition: the measurements in `rows` and their Jacobian."""
    def observe(X):
        return mset.measure(X)[:, rows], mset.jacobians(X)[:, rows]
    return observe


def _observe_coordinates(coordinates: np.ndarray):
    """For LandmarkModel.condition: landmark coordinates (flat indices into (L, 3)), linear."""
    def observe(X):
        flat = X.reshape(len(X), -1)
        jac = np.zeros((len(X), len(coordinates), flat.shape[1]))
        jac[:, np.arange(len(coordinates)), coordinates] = 1.0
        return flat[:, coordinates], jac
    return observe


# A scan's landmarks are aligned by a rigid motion only: their scale is the person's size.
# At least 3 landmarks, spread over more than a line, fix that motion.
MIN_IMPORTED_LANDMARKS = 3


def import_measurements(crowd: Crowd, member_id: str, values: dict[str, float],
                        limit_sd: float = PLAUSIBLE_SD) -> tuple[Crowd, dict[str, str]]:
    """Member `member_id` made from measured values (mm), a person's or a caliper session's:
    those given are met exactly; those missing are filled in from the member's population
    (sex and population stay the member's): its landmark model's most probable face given the
    values (the conditional mean, conditioning as in a locked re-roll). Values beyond
    `limit_sd` of the norms are limited as an edit's are; the notes say which."""
    i = crowd.index_of(member_id)
    if not values:
        raise CrowdfaceError("measurements: give at least one measurement id and its value in mm")
    kept, notes = within_norms(crowd, member_id, values, limit_sd)
    model = _landmark_model(crowd, i)
    rows = np.array([crowd.column(mid) for mid in kept])
    targets = np.array([kept[mid] for mid in kept])[None]
    K, R = model.G.shape[1], len(model.regions[0])
    z = model.condition(np.zeros((1, K)), np.zeros((1, R)), _observe_measurements(model.mset, rows), targets)
    landmarks, filled = (v[0] for v in model.configurations(z, np.zeros((1, R))))
    requested = stored_array(filled)
    requested[rows] = targets[0]
    at = crowd.with_member(i, landmarks=stored_array(landmarks), requested=stored_array(filled))
    return _with_requested(at, i, requested), notes


def import_landmarks(crowd: Crowd, member_id: str, positions: dict[str, list[float]],
                     align: bool = True) -> Crowd:
    """Member `member_id` made from landmark positions (mm), a scan's for example: those given
    are where the face has them; the others are filled in from the member's population (its
    landmark model's most probable configuration given them). With `align` the positions may
    be in any frame: a rigid motion (no scaling: the size is the person's) takes them onto
    the population's mean face first; without it they are in the base mesh's frame (mm,
    Y up, Z forward, feet at y = 0)."""
    i = crowd.index_of(member_id)
    mset = crowd.mset
    unknown = sorted(lid for lid in positions if lid not in mset.landmark_index)
    if unknown:
        raise CrowdfaceError(f"landmarks: unknown landmark(s) {', '.join(unknown[:5])} (see 'crowdface measurements')")
    ids = [lid for lid in mset.landmark_ids if lid in positions]
    try:
        P = np.array([positions[lid] for lid in ids], dtype=float).reshape(len(ids), 3)
    except (TypeError, ValueError, OverflowError):
        raise CrowdfaceError("landmarks: each landmark needs three numbers (x, y, z) in mm") from None
    if not np.isfinite(P).all() or (len(P) and np.abs(P).max() > MAX_COORDINATE_MM):
        raise CrowdfaceError(f"landmarks: positions must be finite numbers in mm within {MAX_COORDINATE_MM:g} mm of the origin")
    k = np.array([mset.landmark_index[lid] for lid in ids], dtype=int)
    model = _landmark_model(crowd, i)
    K, R = model.G.shape[1], len(model.regions[0])
    mean_face = model.configurations(np.zeros((1, K)), np.zeros((1, R)))[0][0]
    if align:
        if len(ids) < MIN_IMPORTED_LANDMARKS or np.linalg.matrix_rank(P - P.mean(0), tol=1.0) < 2:
            raise CrowdfaceError(f"landmarks: aligning needs at least {MIN_IMPORTED_LANDMARKS} landmarks not on one "
                                 "line (or give them in the base mesh's frame, without alignment)")
        P = rigid_onto(P, mean_face[k])
    elif not ids:
        raise CrowdfaceError("landmarks: give at least one landmark's position in mm")
    given = np.full(3 * len(mset.landmark_ids), np.nan)
    given[(3 * k[:, None] + np.arange(3)).reshape(-1)] = P.reshape(-1)
    # What the model leaves to rules stays theirs: a midline landmark's x is 0, a pupil's depth
    # follows its fissure (the eyeball keeps its place behind the lids).
    coordinates = np.array([c for c in model.structure.free if np.isfinite(given[c])], dtype=int)
    z = model.condition(np.zeros((1, K)), np.zeros((1, R)), _observe_coordinates(coordinates),
                        given[coordinates][None])
    X = model.configurations(z, np.zeros((1, R)))[0]
    X.reshape(1, -1)[0, coordinates] = given[coordinates]
    return _with_landmarks(crowd, i, model.place_pupils(X)[0])


def import_member(crowd: Crowd, member_id: str, measurements_mm: dict[str, float] | None = None,
                  landmarks_mm: dict[str, list[float]] | None = None, align: bool = True,
                  allow_extreme: bool = False) -> tuple[Crowd, dict[str, str]]:
    """`import_measurements` or `import_landmarks`, whichever is given; notes of limited values."""
    if (measurements_mm is None) == (landmarks_mm is None):
        raise CrowdfaceError("give measurements or landmarks to import (one of them)")
    if measurements_mm is not None:
        return import_measurements(crowd, member_id, measurements_mm, np.inf if allow_extreme else PLAUSIBLE_SD)
    return import_landmarks(crowd, member_id, landmarks_mm, align), {}


def rigid_onto(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """P (n, 3) moved by the rotation and translation that take it nearest Q (Kabsch 1976,
    "A solution for the best rotation to relate two sets of vectors", Acta Cryst. A32), mm."""
    p0, q0 = P.mean(axis=0), Q.mean(axis=0)
    U, _s, Vt = np.linalg.svd((P - p0).T @ (Q - q0))
    d = np.sign(np.linalg.det(U @ Vt))
    return (P - p0) @ (U @ np.diag([1.0, 1.0, d]) @ Vt) + q0


def move_landmark(crowd: Crowd, member_id: str, landmark: str, position_mm) -> Crowd:
    """Direct landmark editing (thesis 3.2): the landmark goes where it is dragged (mm) and the
    measurements follow it; nothing else moves."""
    mset = crowd.mset
    if landmark not in mset.landmark_index:
        raise CrowdfaceError(f"unknown landmark '{landmark}'")
    try:
        position = np.asarray(position_mm, dtype=float)
    except (OverflowError, TypeError, ValueError):
        position = np.full(0, np.nan)
    if position.shape != (3,) or not np.isfinite(position).all() or np.abs(position).max() > MAX_COORDINATE_MM:
        raise CrowdfaceError(f"position of '{landmark}' must be three numbers in mm, within "
                             f"{MAX_COORDINATE_MM:g} mm of the origin")
    i = crowd.index_of(member_id)
    X = np.array(crowd.landmarks[i])
    k = mset.landmark_index[landmark]
    X[k] = position
    if mset.midline[k]:
        X[k, 0] = 0.0
    return _with_landmarks(crowd, i, X)


def member_view(crowd: Crowd, member_id: str) -> dict:
    """Everything the studio shows for a member (mm): measurements by region with their norms,
    requested and achieved on the member's current mesh, and its landmarks on that mesh."""
    i = crowd.index_of(member_id)
    member = crowd.member(i)
    geometry = crowd.geometry(i)
    on_mesh = crowd.engine.landmarks_on(geometry.positions[None])[0]
    rows = []
    for k, mid in enumerate(crowd.measurement_ids):
        m = crowd.mset.get(mid)
        rows.append({"id": m.id, "name": m.name, "region": m.region, "axis": member.norms.definitions[k],
                     "pair": m.pair,
                     "landmarks": [m.a, m.b], "sampled": float(member.sampled[k]),
                     "requested": float(member.requested[k]), "achieved": stored(geometry.achieved[k]),
                     "derived": bool(member.norms.derived[k]),
                     "norm": {"mean": float(member.norms.mean[k]), "sd": float(member.norms.sd[k]),
                              "source": member.norms.source[k]}})
    body = None
    if crowd.has_bodies:
        norms = member.body_norms
        allowed = tolerance(member.body_requested)  # what the solve may miss by (its goal)
        body = {"units": "mm, weight kg",
                "measures": [{"id": m.id, "name": m.name, "unit": m.unit, "how": m.how,
                              "requested": float(member.body_requested[k]),
                              "achieved": None if not np.isfinite(member.body_achieved[k]) else
                              float(member.body_achieved[k]),
                              "tolerance": float(allowed[k]),
                              "derived": bool(norms.derived[k]),
                              "norm": {"mean": float(norms.mean[k]), "sd": float(norms.sd[k]), "source": norms.source[k]}}
                             for k, m in enumerate(BODY_MEASURES)],
                "makehuman_weights": {name: float(w) for name, w in zip(CONTROLS, member.body_controls)},
                "makehuman_age": dict(zip(AGE_STAGES, (float(w) for w in age_weights(member.age)[0]))),
                "nuance": {name: float(w) for name, w in zip(NUANCE_IDS, crowd.nuance[i])}}
    return {"id": member.id, "sex": member.sex, "population": member.population, "rerolls": member.rerolls,
            "age_years": float(member.age) if np.isfinite(member.age) else None,
            "units": "mm", "measurements": rows, "body": body,
            "landmarks": {lid: [round(float(v), 3) for v in on_mesh[k]] for k, lid in enumerate(crowd.mset.landmark_ids)}}
