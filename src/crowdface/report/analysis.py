"""`crowdface report CROWD_DIR`: how good a crowd is, on one page.

Writes CROWD_DIR/report/index.html, report.md, report.json (every figure, machine-readable)
and PNG plots. Measures (mm unless stated): requested vs achieved accuracy; fidelity of each
population x sex x measurement to its norm (mean and SD in SD units, Kolmogorov-Smirnov);
correlations against the population's; plausibility (measures within +/- 3 SD, proportion
indices against the ranges their norms imply, folds, eyeball-lid penetration, smoothness);
diversity (nearest neighbours in measurement z-space and in mm over the head, the closest
pair, and the thesis sampler against the gaussian one on the same request).

A crowd of mean faces (CrowdSpec.randomize_faces false) has no spread of facial measures:
its fidelity is each group's mean face against its norms' means, and the statistics of a
spread (SD ratios, Kolmogorov-Smirnov, correlations with or of facial measures, their
trends with age) are left out rather than divided by a zero SD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.spatial import cKDTree

from crowdface.anthropometry.body import BODY_IDS, BODY_MEASURES, body_correlation, tolerance
from crowdface.anthropometry.measurements import MeasurementSet
from crowdface.anthropometry.populations import correlation_pairs, load_populations
from crowdface.anthropometry.sampling import CrowdSampler
from crowdface.anthropometry.streams import MemberStreams
from crowdface.geometry.eyes import penetration_mm
from crowdface.crowd import Crowd, NormTable, group_key
from crowdface.errors import CrowdfaceError
from crowdface.geometry.engine import BATCH
from crowdface.geometry.mesh import unique_edges

INDICES = {
    "facial index (n-gn / zy-zy)": ("n-gn", "zy-zy"),
    "nasal index (al-al / n-sn)": ("al-al", "n-sn"),
    "intercanthal index (en-en / ex-ex)": ("en-en", "ex-ex"),
    "mouth-face width index (ch-ch / zy-zy)": ("ch-ch", "zy-zy"),
}
MAIN_MEASURES = ("eu-eu", "g-op", "zy-zy", "n-gn", "en-en", "al-al", "ch-ch", "n-sn")
# Lid-eyeball contact closer than 0.2 mm is below the mesh's own faceting error (MakeHuman's
# eyeball is a low-poly sphere of 15 mm radius: its flat facets sit up to 0.2 mm inside the
# true sphere). The lids' band is geometry.eyes's.
PENETRATION_TOLERANCE_MM = 0.2
# Members beyond this many SD in any measure are flagged, as the thesis's own plausibility bound.
FLAG_SD = 3.0
# Below 10 members a sample correlation's standard error (~1/sqrt(n-3) > 0.37) swamps the
# differences worth reporting, so smaller groups are left out of the correlation check.
CORRELATION_MIN_MEMBERS = 10
# A proportion index is flagged outside the central 99 % its population model implies,
# estimated from 4,000 draws (each 0.5 % tail then holds 20 of them) of the crowd's own model.
INDEX_RANGE_PERCENT = (0.5, 99.5)
INDEX_RANGE_DRAWS = 4000
INDEX_RANGE_SEED = 0  # the Monte Carlo's own streams, apart from any crowd's (members 0..DRAWS-1 of seed 0)
# Nearest neighbours over the head use every third skin vertex: ~1,700 of 5,000, a faithful
# RMS at a third of the cost of the N x N distance products.
HEAD_VERTEX_STRIDE = 3


@dataclass
class CrowdData:
    crowd: Crowd
    mset: MeasurementSet
    requested: np.ndarray  # (N, M) mm
    achieved: np.ndarray  # (N, M) mm, re-measured where the crowd has no meshes
    groups: list[tuple[str, str]]  # (population, sex) per member
    norms: dict[tuple[str, str], NormTable]  # at the records' own age
    # (N, M) mm: how far each member's norms' means moved with its age (anthropometry.ages);
    # requested - age_shift is the member as if at its records' reference age.
    age_shift: np.ndarray


def crowd_data(crowd: Crowd) -> CrowdData:
    groups = crowd.groups
    norms = {g: crowd.norms[group_key(*g)] for g in sorted(set(groups))}
    shift = np.zeros((len(groups), len(crowd.mset.ids)))
    for g, table in norms.items():
        rows = np.array([i for i, gg in enumerate(groups) if gg == g])
        shift[rows] = table.means_at(crowd.ages[rows]) - table.mean
    return CrowdData(crowd, crowd.mset, np.asarray(crowd.requested), np.array(crowd.achieved), groups, norms, shift)


def accuracy(data: CrowdData) -> list[dict]:
    err = np.abs(data.achieved - data.requested)
    return [{"measure": mid, "mean_abs_mm": float(err[:, k].mean()), "max_abs_mm": float(err[:, k].max())}
            for k, mid in enumerate(data.mset.ids)]


def fidelity(data: CrowdData) -> list[dict]:
    """Per group and measure, the crowd against its norm; for mean faces, their mean alone."""
    randomized = data.crowd.spec.randomize_faces
    rows = []
    for group, norms in data.norms.items():
        idx = [i for i, g in enumerate(data.groups) if g == group]
        if len(idx) < 2:
            continue
        X = data.requested[idx] - data.age_shift[idx]  # each member as if at the records' own age
        for k, mid in enumerate(data.mset.ids):
            mean, sd = float(norms.mean[k]), float(norms.sd[k])
            x = X[:, k]
            row = {"population": group[0], "sex": group[1], "measure": mid, "n": len(idx),
                   "derived": bool(norms.derived[k]), "norm_mean_mm": mean, "norm_sd_mm": sd,
                   "crowd_mean_mm": float(x.mean()), "mean_diff_sd": float((x.mean() - mean) / sd)}
            if randomized:
                row.update(crowd_sd_mm=float(x.std(ddof=1)), sd_ratio=float(x.std(ddof=1) / sd),
                           ks=float(stats.kstest(x, "norm", args=(mean, sd)).statistic))
            rows.append(row)
    return rows


def correlation_fidelity(data: CrowdData) -> list[dict]:
    if not data.crowd.spec.randomize_faces:  # mean faces: constant columns have no correlation
        return []
    pops = load_populations()
    rows = []
    for group in data.norms:
        idx = [i for i, g in enumerate(data.groups) if g == group]
        pairs, source = correlation_pairs(pops[group[0]], group[1], pops)
        if len(idx) < CORRELATION_MIN_MEMBERS or not pairs:
            continue
        corr = np.corrcoef(data.requested[idx], rowvar=False)
        diffs = [abs(corr[data.mset.ids.index(a), data.mset.ids.index(b)] - r) for (a, b), r in pairs.items()
                 if a[:-2] != b[:-2] or not a.endswith(("_l", "_r"))]
        rows.append({"population": group[0], "sex": group[1], "n": len(idx), "source": source,
                     "pairs": len(diffs), "mean_abs_diff": float(np.mean(diffs)), "max_abs_diff": float(np.max(diffs))})
    return rows


def index_ranges(data: CrowdData) -> dict:
    """Per group and index, the INDEX_RANGE_PERCENT range the group's model implies (Monte Carlo)."""
    pops = load_populations()
    base = data.crowd.base_values
    out = {}
    spec = data.crowd.spec
    sampler = CrowdSampler(spec.size, spec.female_percent, spec.mix, spec.seed, "gaussian", base, pops,
                           spec.truncate_sd, structure=data.crowd.engine.landmark_structure)
    for group in data.norms:
        model = sampler.model(*group)
        X = model.sample_batch(MemberStreams(INDEX_RANGE_SEED, range(INDEX_RANGE_DRAWS)))[1]
        for name, (a, b) in INDICES.items():
            ratio = 100 * X[:, data.mset.ids.index(a)] / X[:, data.mset.ids.index(b)]
            out[(group, name)] = tuple(float(v) for v in np.percentile(ratio, INDEX_RANGE_PERCENT))
    return out


def mesh_checks(positions: np.ndarray, engine, rest: np.ndarray | None = None) -> list[dict]:
    """Per member: flipped triangles, eyeball-lid penetration (mm) and a smoothness statistic
    of the face rig's work: against the base mesh, or against each member's `rest` (its body
    with the base face) where members have bodies."""
    base = engine.base
    P0 = base.positions
    checks = [{} for _ in range(len(positions))]
    flips = engine.flipped(positions, rest).sum(axis=1)
    depth = penetration_mm(positions, engine.eyeballs)
    head = engine.head_vertices[engine.head_vertices < base.skin_vertex_count]
    edges = unique_edges(engine.skin_tris)
    for k, P in enumerate(positions):
        disp = P - (P0 if rest is None else rest[k])
        # Smoothness: mean length of the displacement difference across an edge, per mm of edge.
        edge_len = np.linalg.norm(P0[edges[:, 0]] - P0[edges[:, 1]], axis=1)
        rough = np.linalg.norm(disp[edges[:, 0]] - disp[edges[:, 1]], axis=1) / np.maximum(edge_len, 1e-6)
        checks[k] = {"flipped_triangles": int(flips[k]), "eyeball_penetration_mm": float(depth[k]),
                     "displacement_gradient_p95": float(np.percentile(rough, 95)),
                     "max_displacement_mm": float(np.linalg.norm(disp[head], axis=1).max())}
    return checks


def body_fidelity(crowd: Crowd, meshes: np.ndarray) -> dict:
    """Bodies against their norms (requested values: means and SDs in SD units), on the mesh
    (achieved against requested, in each measure's tolerance), and their correlations with
    the head and with each other against the records' (anthropometry.body.body_correlation)."""
    if not crowd.has_bodies:
        return {}
    pops = load_populations()
    achieved = np.array(crowd.body_achieved)
    unmeasured = ~np.isfinite(achieved).all(axis=1)
    if unmeasured.any():
        achieved[unmeasured] = crowd.measure_bodies(meshes[unmeasured])
    requested = np.asarray(crowd.body_requested)
    miss = np.abs(achieved - requested)
    tol = tolerance(requested)
    accuracy_rows = [{"measure": m.id, "unit": m.unit, "mean_abs": float(miss[:, k].mean()),
                      "max_abs": float(miss[:, k].max()), "share_within_tolerance": float((miss[:, k] <= tol[:, k]).mean())}
                     for k, m in enumerate(BODY_MEASURES)]
    rows, corr_rows = [], []
    column = {mid: k for k, mid in enumerate(crowd.measurement_ids)}
    for key, norms in crowd.body_norms.items():
        population, sex = key.split("/")
        idx = [i for i, g in enumerate(crowd.groups) if group_key(*g) == key]
        if len(idx) < 2:
            continue
        at_age = norms.means_at(crowd.ages[idx])
        X = requested[idx] - (at_age - norms.mean)  # as if at the records' own age
        for k, m in enumerate(BODY_MEASURES):
            x = X[:, k]
            rows.append({"population": population, "sex": sex, "measure": m.id, "unit": m.unit, "n": len(idx),
                         "derived": bool(norms.derived[k]), "norm_mean": float(norms.mean[k]),
                         "norm_sd": float(norms.sd[k]), "crowd_mean": float(x.mean()), "crowd_sd": float(x.std(ddof=1)),
                         "mean_diff_sd": float((x.mean() - norms.mean[k]) / norms.sd[k]),
                         "sd_ratio": float(x.std(ddof=1) / norms.sd[k])})
        if len(idx) < CORRELATION_MIN_MEMBERS or population not in pops:
            continue
        head_ids, R, source = body_correlation(pops[population], sex, crowd.measurement_ids, pops)
        nb = len(BODY_IDS)
        # Mean faces are one head per age: only the bodies' own correlations can be compared.
        head_ids = head_ids if crowd.spec.randomize_faces else []
        values = np.c_[X, crowd.requested[idx][:, [column[h] for h in head_ids]]]
        crowd_R = np.corrcoef(values, rowvar=False)
        head_body = np.abs(crowd_R[:nb, nb:] - R[:nb, nb:nb + len(head_ids)])
        body_body = np.abs(crowd_R[:nb, :nb] - R[:nb, :nb])[np.triu_indices(nb, 1)]
        row = {"population": population, "sex": sex, "n": len(idx), "source": source,
               "body_body_mean_abs_diff": float(body_body.mean()),
               "stature_weight_r": float(crowd_R[0, 1]), "records_stature_weight_r": float(R[0, 1])}
        if crowd.spec.randomize_faces:
            row["head_body_mean_abs_diff"] = float(head_body.mean()) if head_body.size else 0.0
        corr_rows.append(row)
    return {"accuracy": accuracy_rows, "fidelity": rows, "correlations": corr_rows,
            "members_within_all_tolerances": float((miss <= tol).all(axis=1).mean())}


# The age trends shown per group (report "Ages"): the body measures that change most with age
# in the records, and a group needs this many members over this many years for a slope.
AGE_TREND_BODY = ("stature", "weight", "waist_circumference")
AGE_TREND_MIN_MEMBERS = 30
AGE_TREND_MIN_SPAN_YEARS = 5


def age_fidelity(crowd: Crowd) -> list[dict]:
    """Per group: its members' ages, and per measure with the records' slope (head measures
    the population measured; AGE_TREND_BODY) the crowd's own least-squares slope on age
    (with its standard error) against the records'."""
    rows = []
    for key in sorted(crowd.norms):
        idx = np.array([i for i, g in enumerate(crowd.groups) if group_key(*g) == key])
        ages = crowd.ages[idx] if len(idx) else np.zeros(0)
        if not len(idx) or not np.isfinite(ages).all():
            continue
        population, sex = key.split("/")
        row = {"population": population, "sex": sex, "n": len(idx), "age_min": float(ages.min()),
               "age_max": float(ages.max()), "age_mean": float(ages.mean()),
               "reference_age": crowd.norms[key].reference_age, "trends": []}
        if len(idx) >= AGE_TREND_MIN_MEMBERS and np.ptp(ages) >= AGE_TREND_MIN_SPAN_YEARS:
            table = crowd.norms[key]
            measured = [k for k, mid in enumerate(crowd.measurement_ids) if not table.derived[k]]
            # Mean faces follow their slope with no spread: no standard error to judge them by.
            series = [(crowd.measurement_ids[k], "mm", crowd.requested[idx, k], table.age_slope[k], table.sd[k])
                      for k in measured if table.age_slope is not None and crowd.spec.randomize_faces]
            body = crowd.body_norms.get(key)
            if body is not None and body.age_slope is not None:
                series += [(b, m.unit, crowd.body_requested[idx, BODY_IDS.index(b)], body.age_slope[BODY_IDS.index(b)],
                            body.sd[BODY_IDS.index(b)]) for b, m in zip(BODY_IDS, BODY_MEASURES) if b in AGE_TREND_BODY]
            for name, unit, values, records, sd in series:
                fit = stats.linregress(ages, values)
                row["trends"].append({"measure": name, "unit": unit, "crowd_per_year": float(fit.slope),
                                      "crowd_se": float(fit.stderr), "records_per_year": float(records),
                                      "difference_se": float((fit.slope - records) / fit.stderr) if fit.stderr else 0.0,
                                      "per_decade_sd": float(10 * records / sd)})
        rows.append(row)
    return rows


def z_scores(data: CrowdData, requested: np.ndarray | None = None, groups=None) -> np.ndarray:
    """z-scores under each member's norms at its age (other draws `requested` of the same
    request have the same members, so the same ages)."""
    shift = data.age_shift
    requested = data.requested if requested is None else requested
    groups = data.groups if groups is None else groups
    mean = np.array([data.norms[g].mean for g in groups])
    sd = np.array([data.norms[g].sd for g in groups])
    return (requested - shift - mean) / sd


def nearest_neighbours(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(points) < 2:
        return np.zeros(len(points)), np.zeros(len(points), dtype=int)
    d, i = cKDTree(points).query(points, k=2)
    return d[:, 1], i[:, 1]


def mesh_nearest_neighbours(positions: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest member by RMS vertex distance (mm) over `vertices`."""
    flat = positions[:, vertices].reshape(len(positions), -1)
    sq = (flat**2).sum(1)
    best_d = np.full(len(flat), np.inf)
    best_i = np.zeros(len(flat), dtype=int)
    for start in range(0, len(flat), 256):
        block = flat[start:start + 256]
        d2 = sq[start:start + 256, None] + sq[None] - 2 * block @ flat.T
        d2[np.arange(len(block)), np.arange(start, start + len(block))] = np.inf
        j = d2.argmin(1)
        best_i[start:start + 256] = j
        best_d[start:start + 256] = np.sqrt(np.maximum(d2[np.arange(len(block)), j], 0) / len(vertices))
    return best_d, best_i


def other_sampler_requests(crowd: Crowd, sampler: str) -> tuple[np.ndarray, list]:
    """The same request drawn by the other sampler, for the diversity comparison."""
    spec = crowd.spec
    cs = CrowdSampler(spec.size, spec.female_percent, spec.mix, spec.seed, sampler, crowd.base_values,
                      load_populations(), spec.truncate_sd, structure=crowd.engine.landmark_structure,
                      asymmetry=spec.asymmetry, ages=spec.ages, randomize_faces=spec.randomize_faces)
    draws = cs.members()
    return np.array([d.values for d in draws]), [(d.population, d.sex) for d in draws]


def unconstrained_axes(crowd: Crowd) -> dict[str, list[str]]:
    """Per population and sex, the landmark axes (`lid.x`, ...) no measurement constrains as
    that group's sources define them (midline x, held on the midline, left out): there the
    population model carries a landmark along with its neighbours, and nothing else says where it is."""
    out = {}
    base = crowd.engine.base_landmarks
    axes = "xyz"
    for key, table in crowd.norms.items():
        used = np.abs(table.mset.jacobian_rows(base)).sum(axis=0).reshape(-1, 3) > 0
        out[key] = [f"{lid}.{axes[c]}" for k, lid in enumerate(crowd.mset.landmark_ids) for c in range(3)
                    if not used[k, c] and not (crowd.mset.midline[k] and c == 0)]
    return out


def build_report(crowd: Crowd, progress=None) -> dict:
    """Compute every figure of the report on the crowd's own base mesh (no files written)."""
    progress = progress or (lambda _m: None)
    installed = load_populations()
    missing = sorted({p for p, _ in crowd.groups} - set(installed))
    if missing:
        raise CrowdfaceError(f"the report needs population(s) {', '.join(missing)} installed: the crowd records its "
                             "norms, but the index ranges, correlations and the other sampler come from the files")
    changed = sorted(p for p in crowd.populations if p in installed and installed[p].version != crowd.populations[p].version)
    if changed:
        progress(f"note: population(s) {', '.join(changed)} changed since the crowd was made; the index ranges, "
                 "correlations and the other sampler use the installed files")
    data = crowd_data(crowd)
    engine = crowd.engine
    solver = crowd.faces.solver
    progress("rebuilding meshes for the checks")
    positions = np.concatenate([batch for _start, batch in crowd.mesh_batches()])
    rest = (np.concatenate([crowd.rest_meshes(start, min(start + BATCH, len(crowd)))
                            for start in range(0, len(crowd), BATCH)]) if crowd.has_bodies else None)
    unmeasured = ~np.isfinite(data.achieved).all(axis=1)
    if unmeasured.any():
        rows = np.where(unmeasured)[0]
        data.achieved[unmeasured] = crowd.measure(engine.landmarks_on(positions[unmeasured]), rows)
    progress("fidelity and plausibility")
    z = z_scores(data)
    # Plausibility is judged on the measured norms: a derived one is a soft target of the
    # population model (a transfer or the thesis's guess), reported in the fidelity table.
    measured = ~np.array([data.norms[g].derived for g in data.groups])
    z_measured = np.where(measured, z, 0.0)
    within = np.all(np.abs(z_measured) <= FLAG_SD, axis=1)
    ranges = index_ranges(data)
    checks = mesh_checks(positions, engine, rest)
    members = []
    for i, m in enumerate(crowd.members()):
        reasons = []
        out = [data.mset.ids[k] for k in np.where(np.abs(z_measured[i]) > FLAG_SD)[0]]
        if out:
            reasons.append(f"beyond {FLAG_SD:g} SD: " + ", ".join(out))
        for name, (a, b) in INDICES.items():
            value = 100 * data.requested[i, data.mset.ids.index(a)] / data.requested[i, data.mset.ids.index(b)]
            lo, hi = ranges[(data.groups[i], name)]
            if not lo <= value <= hi:
                reasons.append(f"{name} {value:.1f} outside {lo:.1f}-{hi:.1f}")
        if checks[i]["flipped_triangles"]:
            reasons.append(f"{checks[i]['flipped_triangles']} flipped triangles")
        if checks[i]["eyeball_penetration_mm"] > PENETRATION_TOLERANCE_MM:
            reasons.append(f"eyeball through the lid by {checks[i]['eyeball_penetration_mm']:.2f} mm")
        members.append({"id": m.id, "population": m.population, "sex": m.sex, **checks[i],
                        "reasons": reasons})
    progress("diversity")
    nn_z, _ = nearest_neighbours(z)
    head = engine.head_vertices[engine.head_vertices < engine.base.skin_vertex_count][::HEAD_VERTEX_STRIDE]
    heads = np.concatenate([crowd.head_frame(positions[start:start + BATCH], start)
                            for start in range(0, len(crowd), BATCH)])  # faces compared where they are, not how tall
    nn_mm, nn_mm_idx = mesh_nearest_neighbours(heads, head)
    closest = int(np.argmin(nn_mm)) if len(nn_mm) else 0
    current = crowd.spec.sampler
    other = "thesis" if current == "gaussian" else "gaussian"
    other_req, other_groups = other_sampler_requests(crowd, other)
    other_z = z_scores(data, other_req, other_groups) if set(other_groups) <= set(data.norms) else None
    diversity = {
        "z_space_nn": _summary(nn_z), "mm_nn_rms": _summary(nn_mm),
        "closest_pair": [crowd.ids[closest], crowd.ids[int(nn_mm_idx[closest])]]
        if len(nn_mm) else [],
        "closest_pair_rms_mm": float(nn_mm[closest]) if len(nn_mm) else 0.0,
        "samplers": {current: {"z_space_nn": _summary(nn_z), "share_within_3sd": float(within.mean())}},
    }
    if other_z is not None:
        diversity["samplers"][other] = {"z_space_nn": _summary(nearest_neighbours(other_z)[0]),
                                        "share_within_3sd": float(np.all(np.abs(np.where(
                                            ~np.array([data.norms[g].derived for g in other_groups]), other_z, 0.0))
                                            <= FLAG_SD, axis=1).mean())}
    return {
        "crowd": {"name": crowd.name, "members": len(crowd), "sampler": current, "solver": solver,
                  "base_mesh": crowd.base_mesh.name, "randomize_faces": crowd.spec.randomize_faces},
        "accuracy": accuracy(data), "fidelity": fidelity(data), "correlations": correlation_fidelity(data),
        "plausibility": {"share_within_3sd": float(within.mean()),
                         "index_ranges": [{"population": g[0], "sex": g[1], "index": name, "low": lo, "high": hi}
                                          for (g, name), (lo, hi) in ranges.items()],
                         "members_flagged": sum(bool(m["reasons"]) for m in members),
                         "members_with_flips": sum(m["flipped_triangles"] > 0 for m in members),
                         "max_eyeball_penetration_mm": max((m["eyeball_penetration_mm"] for m in members), default=0.0)},
        "members": members, "diversity": diversity, "unconstrained_axes": unconstrained_axes(crowd),
        "bodies": body_fidelity(crowd, positions), "ages": age_fidelity(crowd),
        "_arrays": {"z": z, "nn_z": nn_z, "nn_mm": nn_mm, "positions": positions, "heads": heads, "engine": engine,
                    "data": data,
                    "other_nn_z": nearest_neighbours(other_z)[0] if other_z is not None else None, "other": other},
    }


def _summary(x: np.ndarray) -> dict:
    if not len(x):
        return {}
    return {"min": float(x.min()), "median": float(np.median(x)), "mean": float(x.mean()), "max": float(x.max())}
