"""`crowdface report CROWD_DIR`: how good a crowd is, on one page.

Writes CROWD_DIR/report/index.html, report.md, report.json (every figure, machine-readable)
and PNG plots. Measures (mm unless stated): requested vs achieved accuracy; fidelity of each
population x sex x measurement to its norm (mean and SD in SD units, Kolmogorov-Smirnov);
correlations against the population's; plausibility (measures within +/- 3 SD, proportion
indices against the ranges their norms imply, folds, eyeball-lid penetration, smoothness);
diversity (nearest neighbours in measurement z-space and in mm over the head, the closest
pair, and the thesis sampler against the gaussian one on the same request).
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.spatial import cKDTree

from crowdface.exchange.atomic import atomic_write_text
from crowdface.crowd import read_crowd, requested_matrix
from crowdface.anthropometry.measurements import MeasurementSet, load_measurement_set
from crowdface.anthropometry.populations import Norm, complete_norms, correlation_pairs, load_populations
from crowdface.anthropometry.sampling import CrowdSampler, GaussianModel

INDICES = {
    "facial index (n-gn / zy-zy)": ("n-gn", "zy-zy"),
    "nasal index (al-al / n-sn)": ("al-al", "n-sn"),
    "intercanthal index (en-en / ex-ex)": ("en-en", "ex-ex"),
    "mouth-face width index (ch-ch / zy-zy)": ("ch-ch", "zy-zy"),
}
MAIN_MEASURES = ("eu-eu", "g-op", "zy-zy", "n-gn", "en-en", "al-al", "ch-ch", "n-sn")
PENETRATION_TOLERANCE_MM = 0.2


@dataclass
class CrowdData:
    doc: dict
    mset: MeasurementSet
    requested: np.ndarray  # (N, M) mm
    achieved: np.ndarray  # (N, M) mm (requested where the crowd has no meshes)
    groups: list[tuple[str, str]]  # (population, sex) per member
    norms: dict[tuple[str, str], dict[str, Norm]]


def load_crowd_data(doc: dict) -> CrowdData:
    mset = load_measurement_set()
    pops = load_populations()
    base = doc["base_mesh"]["base_values_mm"]
    requested = requested_matrix(doc, mset)
    achieved = np.array([[m["measurements"][i].get("achieved", m["measurements"][i]["requested"]) for i in mset.ids]
                         for m in doc["members"]])
    groups = [(m["population"], m["sex"]) for m in doc["members"]]
    norms = {g: complete_norms(pops[g[0]], g[1], base, mset, pops) for g in sorted(set(groups))}
    return CrowdData(doc, mset, requested, achieved, groups, norms)


def accuracy(data: CrowdData) -> list[dict]:
    err = np.abs(data.achieved - data.requested)
    return [{"measure": mid, "mean_abs_mm": float(err[:, k].mean()), "max_abs_mm": float(err[:, k].max())}
            for k, mid in enumerate(data.mset.ids)]


def fidelity(data: CrowdData) -> list[dict]:
    rows = []
    for group, norms in data.norms.items():
        idx = [i for i, g in enumerate(data.groups) if g == group]
        if len(idx) < 2:
            continue
        X = data.requested[idx]
        for k, mid in enumerate(data.mset.ids):
            n = norms[mid]
            x = X[:, k]
            rows.append({"population": group[0], "sex": group[1], "measure": mid, "n": len(idx),
                         "derived": n.derived, "norm_mean_mm": n.mean, "norm_sd_mm": n.sd,
                         "crowd_mean_mm": float(x.mean()), "crowd_sd_mm": float(x.std(ddof=1)),
                         "mean_diff_sd": float((x.mean() - n.mean) / n.sd), "sd_ratio": float(x.std(ddof=1) / n.sd),
                         "ks": float(stats.kstest(x, "norm", args=(n.mean, n.sd)).statistic)})
    return rows


def correlation_fidelity(data: CrowdData) -> list[dict]:
    pops = load_populations()
    rows = []
    for group in data.norms:
        idx = [i for i, g in enumerate(data.groups) if g == group]
        pairs, source = correlation_pairs(pops[group[0]], group[1], pops)
        if len(idx) < 10 or not pairs:
            continue
        corr = np.corrcoef(data.requested[idx], rowvar=False)
        diffs = [abs(corr[data.mset.ids.index(a), data.mset.ids.index(b)] - r) for (a, b), r in pairs.items()
                 if a[:-2] != b[:-2] or not a.endswith(("_l", "_r"))]
        rows.append({"population": group[0], "sex": group[1], "n": len(idx), "source": source,
                     "pairs": len(diffs), "mean_abs_diff": float(np.mean(diffs)), "max_abs_diff": float(np.max(diffs))})
    return rows


def index_ranges(data: CrowdData, draws: int = 4000) -> dict:
    """Per group and index, the 0.5-99.5 % range the group's norms imply (Monte Carlo)."""
    pops = load_populations()
    base = data.doc["base_mesh"]["base_values_mm"]
    out = {}
    for group in data.norms:
        model = GaussianModel.cached(pops[group[0]], group[1], base, data.mset, pops)
        rng = np.random.default_rng(0)
        X = np.array([model.sample(rng, 6.0) for _ in range(draws)])
        for name, (a, b) in INDICES.items():
            ratio = 100 * X[:, data.mset.ids.index(a)] / X[:, data.mset.ids.index(b)]
            out[(group, name)] = (float(np.percentile(ratio, 0.5)), float(np.percentile(ratio, 99.5)))
    return out


def mesh_checks(data: CrowdData, positions: np.ndarray, engine) -> list[dict]:
    """Per member: flipped triangles, eyeball-lid penetration (mm) and a smoothness statistic."""
    base = engine.base
    P0 = base.positions
    checks = [{} for _ in range(len(positions))]
    flips = engine.flipped(positions).sum(axis=1)
    lids = {}
    for part, verts in base.rigid_parts.items():
        # The eyeball as a sphere (mean radius); the lids are the skin just outside it in front.
        centre = P0[verts].mean(0)
        radius = float(np.linalg.norm(P0[verts] - centre, axis=1).mean())
        skin = np.arange(base.skin_vertex_count)
        d = np.linalg.norm(P0[skin] - centre, axis=1)
        lids[part] = (verts, skin[(d >= radius) & (d < radius + 2.5) & (P0[skin, 2] > centre[2])], radius)
    head = engine.head_vertices[engine.head_vertices < base.skin_vertex_count]
    tris = engine.skin_tris
    edges = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1), axis=0)
    for k, P in enumerate(positions):
        penetration = 0.0
        for verts, lid, radius in lids.values():
            centre = P[verts].mean(0)
            penetration = max(penetration, float((radius - np.linalg.norm(P[lid] - centre, axis=1)).max()))
        disp = P - P0
        # Smoothness: mean length of the displacement difference across an edge, per mm of edge.
        edge_len = np.linalg.norm(P0[edges[:, 0]] - P0[edges[:, 1]], axis=1)
        rough = np.linalg.norm(disp[edges[:, 0]] - disp[edges[:, 1]], axis=1) / np.maximum(edge_len, 1e-6)
        checks[k] = {"flipped_triangles": int(flips[k]), "eyeball_penetration_mm": max(0.0, penetration),
                     "displacement_gradient_p95": float(np.percentile(rough, 95)),
                     "max_displacement_mm": float(np.linalg.norm(disp[head], axis=1).max())}
    return checks


def z_scores(data: CrowdData, requested: np.ndarray | None = None, groups=None) -> np.ndarray:
    requested = data.requested if requested is None else requested
    groups = data.groups if groups is None else groups
    mean = np.array([[data.norms[g][mid].mean for mid in data.mset.ids] for g in groups])
    sd = np.array([[data.norms[g][mid].sd for mid in data.mset.ids] for g in groups])
    return (requested - mean) / sd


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


def other_sampler_requests(doc: dict, sampler: str) -> tuple[np.ndarray, list]:
    spec = doc["spec"]
    pops = load_populations()
    base = doc["base_mesh"]["base_values_mm"]
    cs = CrowdSampler(spec["size"], spec["female_percent"], spec["mix"], spec["seed"], sampler, base, pops,
                      spec.get("truncate_sd", 3.0))
    draws = cs.members()
    return np.array([d.values for d in draws]), [(d.population, d.sex) for d in draws]


def build_report(crowd_dir: Path, progress=None) -> dict:
    """Compute every figure of the report (no files written)."""
    from crowdface.geometry.engine import face_engine, member_weights, solve_members

    progress = progress or (lambda _m: None)
    doc = read_crowd(crowd_dir)
    data = load_crowd_data(doc)
    engine = face_engine()
    solver = doc.get("faces", {}).get("solver", "joint")
    progress("rebuilding meshes for the checks")
    landmarks = solve_members(engine, data.requested, member_weights(doc, data.mset), solver)
    positions = np.concatenate([engine.deform(landmarks[i:i + 128]) for i in range(0, len(landmarks), 128)])
    if "faces" not in doc:
        data.achieved = engine.measure_meshes(positions)
    progress("fidelity and plausibility")
    z = z_scores(data)
    within = np.all(np.abs(z) <= 3.0, axis=1)
    ranges = index_ranges(data)
    checks = mesh_checks(data, positions, engine)
    members = []
    for i, m in enumerate(doc["members"]):
        reasons = []
        out = [data.mset.ids[k] for k in np.where(np.abs(z[i]) > 3.0)[0]]
        if out:
            reasons.append("beyond 3 SD: " + ", ".join(out))
        for name, (a, b) in INDICES.items():
            value = 100 * data.requested[i, data.mset.ids.index(a)] / data.requested[i, data.mset.ids.index(b)]
            lo, hi = ranges[(data.groups[i], name)]
            if not lo <= value <= hi:
                reasons.append(f"{name} {value:.1f} outside {lo:.1f}-{hi:.1f}")
        if checks[i]["flipped_triangles"]:
            reasons.append(f"{checks[i]['flipped_triangles']} flipped triangles")
        if checks[i]["eyeball_penetration_mm"] > PENETRATION_TOLERANCE_MM:
            reasons.append(f"eyeball through the lid by {checks[i]['eyeball_penetration_mm']:.2f} mm")
        members.append({"id": m["id"], "population": m["population"], "sex": m["sex"], **checks[i],
                        "reasons": reasons})
    progress("diversity")
    nn_z, nn_z_idx = nearest_neighbours(z)
    head = engine.head_vertices[engine.head_vertices < engine.base.skin_vertex_count][::3]
    nn_mm, nn_mm_idx = mesh_nearest_neighbours(positions, head)
    closest = int(np.argmin(nn_mm)) if len(nn_mm) else 0
    current = doc["spec"]["sampler"]
    other = "thesis" if current == "gaussian" else "gaussian"
    other_req, other_groups = other_sampler_requests(doc, other)
    other_z = z_scores(data, other_req, other_groups) if set(other_groups) <= set(data.norms) else None
    diversity = {
        "z_space_nn": _summary(nn_z), "mm_nn_rms": _summary(nn_mm),
        "closest_pair": [doc["members"][closest]["id"], doc["members"][int(nn_mm_idx[closest])]["id"]]
        if len(nn_mm) else [],
        "closest_pair_rms_mm": float(nn_mm[closest]) if len(nn_mm) else 0.0,
        "samplers": {current: {"z_space_nn": _summary(nn_z), "share_within_3sd": float(within.mean())}},
    }
    if other_z is not None:
        diversity["samplers"][other] = {"z_space_nn": _summary(nearest_neighbours(other_z)[0]),
                                        "share_within_3sd": float(np.all(np.abs(other_z) <= 3, axis=1).mean())}
    return {
        "crowd": {"name": doc["name"], "members": len(doc["members"]), "sampler": current, "solver": solver},
        "accuracy": accuracy(data), "fidelity": fidelity(data), "correlations": correlation_fidelity(data),
        "plausibility": {"share_within_3sd": float(within.mean()),
                         "index_ranges": [{"population": g[0], "sex": g[1], "index": name, "low": lo, "high": hi}
                                          for (g, name), (lo, hi) in ranges.items()],
                         "members_flagged": sum(bool(m["reasons"]) for m in members),
                         "members_with_flips": sum(m["flipped_triangles"] > 0 for m in members),
                         "max_eyeball_penetration_mm": max((m["eyeball_penetration_mm"] for m in members), default=0.0)},
        "members": members, "diversity": diversity,
        "_arrays": {"z": z, "nn_z": nn_z, "nn_mm": nn_mm, "positions": positions, "engine": engine, "data": data,
                    "other_nn_z": nearest_neighbours(other_z)[0] if other_z is not None else None, "other": other},
    }


def _summary(x: np.ndarray) -> dict:
    if not len(x):
        return {}
    return {"min": float(x.min()), "median": float(np.median(x)), "mean": float(x.mean()), "max": float(x.max())}


def write_report(crowd_dir: Path, progress=None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crowdface.exchange.render import contact_sheet, render_contact_sheet, render_view, save_png

    crowd_dir = Path(crowd_dir)
    report = build_report(crowd_dir, progress)
    arrays = report.pop("_arrays")
    out = crowd_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    data: CrowdData = arrays["data"]
    images = []

    def savefig(fig, name: str) -> None:
        import io

        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        from crowdface.exchange.atomic import atomic_write_bytes

        atomic_write_bytes(out / name, buffer.getvalue())
        images.append(name)

    acc = report["accuracy"]
    fig, ax = plt.subplots(figsize=(12, 3.5))
    ax.bar(range(len(acc)), [a["mean_abs_mm"] for a in acc], label="mean |achieved - requested|")
    ax.plot(range(len(acc)), [a["max_abs_mm"] for a in acc], "r.", label="max")
    ax.set_xticks(range(len(acc)), [a["measure"] for a in acc], rotation=90, fontsize=6)
    ax.set_ylabel("mm")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.legend()
    ax.set_title("Measurement accuracy on the mesh")
    savefig(fig, "accuracy.png")

    groups = sorted(data.norms)
    fig, axes = plt.subplots(len(groups), len(MAIN_MEASURES), figsize=(2.2 * len(MAIN_MEASURES), 2.3 * len(groups)),
                             squeeze=False)
    for r, g in enumerate(groups):
        idx = [i for i, gg in enumerate(data.groups) if gg == g]
        for c, mid in enumerate(MAIN_MEASURES):
            ax = axes[r][c]
            k = data.mset.ids.index(mid)
            n = data.norms[g][mid]
            ax.hist(data.requested[idx, k], bins=20, density=True, alpha=0.6)
            xs = np.linspace(n.mean - 4 * n.sd, n.mean + 4 * n.sd, 200)
            ax.plot(xs, stats.norm.pdf(xs, n.mean, n.sd), "k-", lw=1)
            ax.set_title(f"{mid} {'(derived)' if n.derived else ''}", fontsize=7)
            ax.tick_params(labelsize=6)
            if c == 0:
                ax.set_ylabel(f"{g[0]}\n{g[1]}", fontsize=7)
    fig.suptitle("Crowd histograms (mm) with the norm's density")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    savefig(fig, "histograms.png")

    # Correlation matrices: the crowd's against the population's, for the largest group
    # whose population has them (individual records, or borrowed).
    pops = load_populations()
    sizes = sorted(((sum(g == gg for gg in data.groups), g) for g in groups), reverse=True)
    for count, g in sizes:
        pairs, source = correlation_pairs(pops[g[0]], g[1], pops)
        if count < 10 or not pairs:
            continue
        ids = sorted({a for a, _ in pairs}, key=data.mset.ids.index)
        cols = [data.mset.ids.index(i) for i in ids]
        idx = [i for i, gg in enumerate(data.groups) if gg == g]
        crowd_corr = np.corrcoef(data.requested[idx][:, cols], rowvar=False)
        pop_corr = np.array([[1.0 if a == b else pairs.get((a, b), np.nan) for b in ids] for a in ids])
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
        for ax, mat, title in ((axes[0], crowd_corr, f"crowd ({count} {g[0]} {g[1]})"),
                               (axes[1], pop_corr, f"population ({source})")):
            im = ax.imshow(mat, vmin=-1, vmax=1, cmap="RdBu_r")
            ax.set_xticks(range(len(ids)), ids, rotation=90, fontsize=6)
            ax.set_yticks(range(len(ids)), ids, fontsize=6)
            ax.set_title(title, fontsize=8)
        fig.colorbar(im, ax=axes, shrink=0.8)
        savefig(fig, "correlations.png")
        break

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(arrays["nn_z"], bins=30, alpha=0.6, label=report["crowd"]["sampler"])
    if arrays["other_nn_z"] is not None:
        ax.hist(arrays["other_nn_z"], bins=30, alpha=0.6, label=arrays["other"])
    ax.set_xlabel("nearest-neighbour distance in measurement z-space")
    ax.legend()
    savefig(fig, "diversity_z.png")
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(arrays["nn_mm"], bins=30)
    ax.set_xlabel("nearest-neighbour RMS distance over the head (mm)")
    savefig(fig, "diversity_mm.png")

    engine, positions = arrays["engine"], arrays["positions"]
    pair = report["diversity"]["closest_pair"]
    if pair:
        ids = [m["id"] for m in data.doc["members"]]
        tris, centre, extent = engine.head_frame
        tiles = [(f"{mid} (closest pair, {report['diversity']['closest_pair_rms_mm']:.2f} mm RMS)",
                  [render_view(positions[ids.index(mid)], tris, yaw, size=240, centre=centre, extent=extent)
                   for yaw in (0.0, 90.0)]) for mid in pair]
        save_png(contact_sheet(tiles, columns=2), out / "closest_pair.png")
        images.append("closest_pair.png")
    sheet = crowd_dir / "contact_sheet.png"
    if not sheet.exists():
        members = [(m["id"], positions[i]) for i, m in enumerate(data.doc["members"][:16])]
        render_contact_sheet(engine, members, out / "contact_sheet.png")
        sheet_rel = "contact_sheet.png"
    else:
        sheet_rel = "../contact_sheet.png"

    atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    md = render_markdown(report, images, sheet_rel)
    atomic_write_text(out / "report.md", md)
    atomic_write_text(out / "index.html", render_html(report, images, sheet_rel))
    return out / "index.html"


def _worst(rows: list[dict], key: str, n: int = 12) -> list[dict]:
    return sorted(rows, key=lambda r: -abs(r[key]))[:n]


def render_markdown(report: dict, images: list[str], sheet: str) -> str:
    c, p, d = report["crowd"], report["plausibility"], report["diversity"]
    acc = report["accuracy"]
    lines = [f"# crowdface report: {c['name']}", "",
             f"{c['members']} members, sampler `{c['sampler']}`, solver `{c['solver']}`. Values in mm.", "",
             "## Measurement accuracy (requested vs achieved on the mesh)", "",
             f"Mean |error| over all measures {np.mean([a['mean_abs_mm'] for a in acc]):.3f} mm; "
             f"worst max {max(a['max_abs_mm'] for a in acc):.2f} mm.", "",
             "| measure | mean abs mm | max abs mm |", "|---|---|---|"]
    lines += [f"| {a['measure']} | {a['mean_abs_mm']:.3f} | {a['max_abs_mm']:.2f} |" for a in _worst(acc, "mean_abs_mm")]
    lines += ["", "## Population fidelity (worst mean differences)", "",
              "| population | sex | measure | derived | n | mean diff (SD) | SD ratio | KS |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['population']} | {r['sex']} | {r['measure']} | {r['derived']} | {r['n']} | {r['mean_diff_sd']:+.2f} | "
              f"{r['sd_ratio']:.2f} | {r['ks']:.3f} |" for r in _worst(report["fidelity"], "mean_diff_sd")]
    lines += ["", "| population | sex | n | correlation source | pairs | mean abs diff | max abs diff |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['population']} | {r['sex']} | {r['n']} | {r['source']} | {r['pairs']} | {r['mean_abs_diff']:.3f} | "
              f"{r['max_abs_diff']:.3f} |" for r in report["correlations"]]
    lines += ["", "## Plausibility", "",
              f"- members with every measure within +/- 3 SD: {100 * p['share_within_3sd']:.1f} %",
              f"- members flagged: {p['members_flagged']}; with flipped triangles: {p['members_with_flips']}; "
              f"worst eyeball-lid penetration: {p['max_eyeball_penetration_mm']:.2f} mm", ""]
    flagged = [m for m in report["members"] if m["reasons"]]
    lines += [f"- {m['id']} ({m['population']}, {m['sex']}): " + "; ".join(m["reasons"]) for m in flagged[:50]]
    lines += ["", "## Diversity", "",
              f"- nearest neighbour in z-space: median {d['z_space_nn'].get('median', 0):.2f}, "
              f"min {d['z_space_nn'].get('min', 0):.2f}",
              f"- nearest neighbour over the head: median {d['mm_nn_rms'].get('median', 0):.2f} mm RMS, "
              f"closest pair {', '.join(d['closest_pair'])} at {d['closest_pair_rms_mm']:.2f} mm"]
    for name, s in d["samplers"].items():
        lines.append(f"- sampler {name}: z-space nearest neighbour median {s['z_space_nn'].get('median', 0):.2f}, "
                     f"within +/- 3 SD {100 * s['share_within_3sd']:.1f} %")
    lines += [""] + [f"![{img}]({img})" for img in images] + [f"![contact sheet]({sheet})", ""]
    return "\n".join(lines)


def render_html(report: dict, images: list[str], sheet: str) -> str:
    md = render_markdown(report, [], sheet)
    body = []
    table: list[str] = []
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [html.escape(c.strip()) for c in line.strip("|").split("|")]
            if set("".join(cells)) <= set("-"):
                continue
            tag = "th" if not table else "td"
            table.append("<tr>" + "".join(f"<{tag}>{c}</{tag}>" for c in cells) + "</tr>")
            continue
        if table:
            body.append("<table>" + "".join(table) + "</table>")
            table = []
        if line.startswith("# "):
            body.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.startswith("## "):
            body.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.startswith("- "):
            body.append(f"<li>{html.escape(line[2:])}</li>")
        elif line.startswith("!["):
            src = line[line.index("(") + 1:-1]
            body.append(f'<img src="{html.escape(src)}" alt="">')
        elif line.strip():
            body.append(f"<p>{html.escape(line)}</p>")
    if table:
        body.append("<table>" + "".join(table) + "</table>")
    body += [f'<img src="{html.escape(img)}" alt="{html.escape(img)}">' for img in images]
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}"
             "img{max-width:100%;display:block;margin:1em 0}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>crowdface report</title><style>{style}</style>"
            f"</head><body>{''.join(body)}</body></html>\n")
