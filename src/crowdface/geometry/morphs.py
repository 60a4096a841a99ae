"""Anthropometric morph targets: the rig baked into one blend shape per measurement.

The thesis names as future work a face an artist can change by its measurements inside an
engine. A measurement's morph is the member's face solved, from its own landmarks, with that
one measurement MORPH_STEP_MM longer and the least landmark motion that achieves it (the
joint solver with every other measurement left free: its prior keeps what the request does
not ask for where it was), the rig and the lids' slide applied, and the difference from the
rest face kept where it is larger than MORPH_ZERO_MM. Re-measuring the morphed mesh gives
the morph's millimetres per unit weight, stored with it: an engine slider at weight w
changes the measurement by about w times that (exactly at w = 1; the solve is nonlinear,
the blend linear).

Unlike the studio's slider, which holds every other measurement where it is, a morph lets
the measurements geometry ties to its own follow (lengthening v-gn moves v-n or n-gn with
it; held, they would cancel the change): each morph records the largest change it makes to
any other measurement, so an engine can show it.
"""

from __future__ import annotations

import numpy as np

from crowdface.geometry.faceshapes import Shape

# One millimetre: the unit every measurement is in, and small against every one of them
# (the smallest norm, ps-pi, is about 7 mm), so the solve stays near the member's face.
MORPH_STEP_MM = 1.0
# Offsets below a micrometre are dropped from the sparse targets: far below the 5 um steps
# of a quantised gallery and any visible change.
MORPH_ZERO_MM = 1e-3
# The SD (mm) that leaves a measurement free in the solve: its weight, 1 / SD^2, is 1e-12 of
# a millimetre-SD measurement's, far below the prior that keeps the face where it was.
FREE_SD_MM = 1e6
MORPH_PREFIX = "measure_"  # target names: measure_<measurement id>, apart from ARKit's


def measure_morphs(crowd, i: int, positions_mm: np.ndarray, measurement_ids=None) -> list[Shape]:
    """Member i's morph per measurement (default: every one), over its mesh (V, 3) mm."""
    engine = crowd.engine
    table = crowd.norms_of(i)
    mset = table.mset
    ids = list(mset.ids) if measurement_ids is None else list(measurement_ids)
    columns = np.array([mset.ids.index(mid) for mid in ids])
    rest_values = engine.measure_meshes(positions_mm[None], mset)[0]
    current = mset.measure(crowd.landmarks[i])
    start = np.asarray(crowd.landmarks[i], dtype=float)[None]
    solver = engine.solver_for(mset)
    exact = np.zeros(len(mset.ids), bool)
    landmarks = []
    for col in columns:
        target = current.copy()
        target[col] += MORPH_STEP_MM
        sd = np.full(len(mset.ids), FREE_SD_MM)
        sd[col] = table.weights.sd[col]
        landmarks.append(solver.solve(target[None], sd, exact, exact, start=start)[0])
    # Each morph is the face's change alone, the same on any body (the rig is linear in the
    # landmarks; a body only adds its offsets under both), added to the member's own mesh.
    morphed = engine.deform(np.array(landmarks))
    unmorphed = engine.deform(start)[0]
    values = engine.measure_meshes(positions_mm[None] + (morphed - unmorphed), mset)
    out = []
    for k, (mid, col) in enumerate(zip(ids, columns)):
        delta = morphed[k] - unmorphed
        moved = np.where(np.abs(delta).max(axis=1) > MORPH_ZERO_MM)[0]
        change = values[k] - rest_values
        others = np.delete(np.abs(change), col)
        out.append(Shape(f"{MORPH_PREFIX}{mid}", moved, delta[moved].astype(np.float32),
                         {"measurement": mid, "mm_per_unit_weight": round(float(change[col]), 4),
                          "largest_other_change_mm": round(float(others.max()) if len(others) else 0.0, 4),
                          "units": "millimetres of the measurement per unit morph weight"}))
    return out
