"""The report's files: plots (matplotlib), report.md, report.json and index.html."""

from __future__ import annotations

import html
import io
import json
from pathlib import Path

import numpy as np
from scipy import stats

from crowdface.anthropometry.body import BODY_MEASURES
from crowdface.anthropometry.populations import correlation_pairs, load_populations
from crowdface.crowd import Crowd, group_key
from crowdface.errors import CrowdfaceError
from crowdface.atomic import atomic_write_bytes, atomic_write_text
from crowdface.crowd import CONTACT_SHEET_FILE, REPORT_DIR
from crowdface.pipeline import CONTACT_SHEET_MEMBERS
from crowdface.report.analysis import CORRELATION_MIN_MEMBERS, MAIN_MEASURES, CrowdData, build_report

PLOT_DPI = 90  # plots stay legible at 100 % zoom and the whole report under ~2 MB
MEAN_FACES_NOTE = ("**Facial measures are not randomized** (the thesis's \"Randomize facial measures: Off\"): "
                   "every member's face is its population's mean for its sex and age. The faces have no spread, "
                   "so this report compares each group's mean face with its norms' means and leaves out the SD "
                   "ratios, distributions, correlations and age trends of facial measures. Bodies are drawn given "
                   "the head as ever; with every head at its mean, their spread is only what the head leaves free "
                   "(body SD ratios below 1).")


def write_report(crowd_dir: Path, progress=None) -> Path:
    """Write CROWD_DIR/report/: index.html, report.md, report.json and the PNG plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crowdface.exchange.render import contact_sheet, render_contact_sheet, render_view, save_png

    crowd_dir = Path(crowd_dir)
    crowd = Crowd.load(crowd_dir)
    report = build_report(crowd, progress)
    arrays = report.pop("_arrays")
    out = crowd_dir / REPORT_DIR
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CrowdfaceError(f"cannot write the report into {out}: {exc.strerror or exc}") from None
    data: CrowdData = arrays["data"]
    images = []

    def savefig(fig, name: str) -> None:
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=PLOT_DPI, bbox_inches="tight")
        plt.close(fig)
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
    # Mean faces have no distribution to draw against the norms' (MEAN_FACES_NOTE).
    randomized = crowd.spec.randomize_faces
    if randomized:
        fig, axes = plt.subplots(len(groups), len(MAIN_MEASURES), squeeze=False,
                                 figsize=(2.2 * len(MAIN_MEASURES), 2.3 * len(groups)))
        for r, g in enumerate(groups):
            idx = [i for i, gg in enumerate(data.groups) if gg == g]
            for c, mid in enumerate(MAIN_MEASURES):
                ax = axes[r][c]
                k = data.mset.ids.index(mid)
                mean, sd, derived = data.norms[g].mean[k], data.norms[g].sd[k], data.norms[g].derived[k]
                ax.hist(data.requested[idx, k] - data.age_shift[idx, k], bins=20, density=True, alpha=0.6)
                xs = np.linspace(mean - 4 * sd, mean + 4 * sd, 200)
                ax.plot(xs, stats.norm.pdf(xs, mean, sd), "k-", lw=1)
                ax.set_title(f"{mid} {'(derived)' if derived else ''}", fontsize=7)
                ax.tick_params(labelsize=6)
                if c == 0:
                    ax.set_ylabel(f"{g[0]}\n{g[1]}", fontsize=7)
        fig.suptitle("Crowd histograms (mm), each member taken to the records' own age, with the norm's density")
        fig.tight_layout(rect=(0, 0, 1, 0.97))
        savefig(fig, "histograms.png")

    # Correlation matrices: the crowd's against the population's, for the largest group
    # whose population has them (individual records, or borrowed); mean faces have none.
    pops = load_populations()
    sizes = sorted(((sum(g == gg for gg in data.groups), g) for g in groups), reverse=True)
    for count, g in sizes if randomized else []:
        pairs, source = correlation_pairs(pops[g[0]], g[1], pops)
        if count < CORRELATION_MIN_MEMBERS or not pairs:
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

    if crowd.has_bodies:
        body_groups = sorted(crowd.body_norms)
        fig, axes = plt.subplots(len(body_groups), len(BODY_MEASURES), squeeze=False,
                                 figsize=(2.0 * len(BODY_MEASURES), 2.1 * len(body_groups)))
        for r, key in enumerate(body_groups):
            idx = [i for i, g in enumerate(crowd.groups) if group_key(*g) == key]
            norms = crowd.body_norms[key]
            # Each member as if at the records' own age, where the density is theirs.
            values = crowd.body_requested[idx] - (norms.means_at(crowd.ages[idx]) - norms.mean)
            for c, m in enumerate(BODY_MEASURES):
                ax = axes[r][c]
                mean, sd = norms.mean[c], norms.sd[c]
                ax.hist(values[:, c], bins=15, density=True, alpha=0.6)
                xs = np.linspace(mean - 4 * sd, mean + 4 * sd, 200)
                ax.plot(xs, stats.norm.pdf(xs, mean, sd), "k-", lw=1)
                ax.set_title(f"{m.id} ({m.unit}){' derived' if norms.derived[c] else ''}", fontsize=6)
                ax.tick_params(labelsize=5)
                if c == 0:
                    ax.set_ylabel(key.replace("/", "\n"), fontsize=7)
        fig.suptitle("Body measures of the crowd, each member taken to the records' own age, with the records' density")
        fig.tight_layout(rect=(0, 0, 1, 0.96))
        savefig(fig, "bodies.png")

    engine, positions = arrays["engine"], arrays["heads"]
    pair = report["diversity"]["closest_pair"]
    if pair:
        ids = list(crowd.ids)
        tris, centre, extent = engine.head_frame
        tiles = [(f"{mid} (closest pair, {report['diversity']['closest_pair_rms_mm']:.2f} mm RMS)",
                  [render_view(positions[ids.index(mid)], tris, yaw, size=240, centre=centre, extent=extent)
                   for yaw in (0.0, 90.0)]) for mid in pair]
        save_png(contact_sheet(tiles, columns=2), out / "closest_pair.png")
        images.append("closest_pair.png")
    sheet = crowd_dir / CONTACT_SHEET_FILE
    if not sheet.exists():
        members = [(mid, positions[i]) for i, mid in enumerate(crowd.ids[:CONTACT_SHEET_MEMBERS])]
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
             f"{c['members']} members, sampler `{c['sampler']}`, solver `{c['solver']}`. Values in mm.", ""]
    if not c["randomize_faces"]:
        lines += [MEAN_FACES_NOTE, ""]
    lines += ["## Measurement accuracy (requested vs achieved on the mesh)", "",
             f"Mean |error| over all measures {np.mean([a['mean_abs_mm'] for a in acc]):.3f} mm; "
             f"worst max {max(a['max_abs_mm'] for a in acc):.2f} mm.", "",
             "| measure | mean abs mm | max abs mm |", "|---|---|---|"]
    lines += [f"| {a['measure']} | {a['mean_abs_mm']:.3f} | {a['max_abs_mm']:.2f} |" for a in _worst(acc, "mean_abs_mm")]
    if c["randomize_faces"]:
        lines += ["", "## Population fidelity (worst mean differences)", "",
                  "| population | sex | measure | derived | n | mean diff (SD) | SD ratio | KS |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['population']} | {r['sex']} | {r['measure']} | {r['derived']} | {r['n']} | "
                  f"{r['mean_diff_sd']:+.2f} | {r['sd_ratio']:.2f} | {r['ks']:.3f} |"
                  for r in _worst(report["fidelity"], "mean_diff_sd")]
    else:
        lines += ["", "## Mean faces against the norms (worst mean differences)", "",
                  "Each group's mean face, taken to the records' own age, against its norms' means.", "",
                  "| population | sex | measure | derived | n | norm (mm) | mean face (mm) | mean diff (SD) |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['population']} | {r['sex']} | {r['measure']} | {r['derived']} | {r['n']} | "
                  f"{r['norm_mean_mm']:.1f} ± {r['norm_sd_mm']:.1f} | {r['crowd_mean_mm']:.1f} | {r['mean_diff_sd']:+.2f} |"
                  for r in _worst(report["fidelity"], "mean_diff_sd")]
    if report["correlations"]:
        lines += ["", "| population | sex | n | correlation source | pairs | mean abs diff | max abs diff |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['population']} | {r['sex']} | {r['n']} | {r['source']} | {r['pairs']} | "
                  f"{r['mean_abs_diff']:.3f} | {r['max_abs_diff']:.3f} |" for r in report["correlations"]]
    elif not c["randomize_faces"]:
        lines += ["", "The facial measures are not randomized: they have no correlations to compare with the "
                      "population's."]
    else:
        lines += ["", f"Correlations are compared for groups of at least {CORRELATION_MIN_MEMBERS} members with "
                      "known correlations; this crowd has none."]
    lines += _body_lines(report.get("bodies") or {})
    lines += _age_lines(report.get("ages") or [])
    lines += ["", "## Plausibility", "",
              f"- members with every measure within +/- 3 SD: {100 * p['share_within_3sd']:.1f} %",
              f"- members flagged: {p['members_flagged']}; with flipped triangles: {p['members_with_flips']}; "
              f"worst eyeball-lid penetration: {p['max_eyeball_penetration_mm']:.2f} mm", ""]
    flagged = [m for m in report["members"] if m["reasons"]]
    lines += [f"- {m['id']} ({m['population']}, {m['sex']}): " + "; ".join(m["reasons"]) for m in flagged[:50]]
    lines += ["", "## Landmark axes no measurement constrains", "",
              "The population model carries these along with their neighbours; no norm says where they are.", ""]
    lines += [f"- {group}: {', '.join(axes) or 'none'}" for group, axes in report["unconstrained_axes"].items()]
    lines += ["", "## Diversity", "",
              f"- nearest neighbour in z-space: median {d['z_space_nn'].get('median', 0):.2f}, "
              f"min {d['z_space_nn'].get('min', 0):.2f}",
              f"- nearest neighbour over the head: median {d['mm_nn_rms'].get('median', 0):.2f} mm RMS, "
              f"closest pair {', '.join(d['closest_pair'])} at {d['closest_pair_rms_mm']:.2f} mm"]
    for name, s in d["samplers"].items():
        lines.append(f"- sampler {name}: z-space nearest neighbour median {s['z_space_nn'].get('median', 0):.2f}, "
                     f"within +/- 3 SD {100 * s['share_within_3sd']:.1f} %")
    lines += [""] + [f"![{img}]({img})" for img in images] + [f"![contact sheet]({sheet})", ""]
    if report.get("bodies"):
        lines += [f"![lineup]({sheet.replace('contact_sheet.png', 'lineup.png')})", ""]
    return "\n".join(lines)


def _body_lines(bodies: dict) -> list[str]:
    """The body section: accuracy on the mesh, fidelity to the norms, correlations to the records."""
    if not bodies:
        return []
    lines = ["", "## Bodies", "",
             f"Members whose every body measure is within its tolerance on the mesh (stature, breadths and "
             f"lengths 2 mm, girths 1 %, weight 3 %): {100 * bodies['members_within_all_tolerances']:.1f} %.", "",
             "| body measure | unit | mean abs error | max abs error | within tolerance |", "|---|---|---|---|---|"]
    lines += [f"| {a['measure']} | {a['unit']} | {a['mean_abs']:.2f} | {a['max_abs']:.2f} | "
              f"{100 * a['share_within_tolerance']:.1f} % |" for a in bodies["accuracy"]]
    lines += ["", "| population | sex | body measure | derived | n | norm | crowd | mean diff (SD) | SD ratio |",
              "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['population']} | {r['sex']} | {r['measure']} | {r['derived']} | {r['n']} | "
              f"{r['norm_mean']:.1f} ± {r['norm_sd']:.1f} {r['unit']} | {r['crowd_mean']:.1f} ± {r['crowd_sd']:.1f} | "
              f"{r['mean_diff_sd']:+.2f} | {r['sd_ratio']:.2f} |" for r in _worst(bodies["fidelity"], "mean_diff_sd")]
    if bodies["correlations"]:
        lines += ["", "| population | sex | n | records | head-body mean abs diff | body-body mean abs diff | "
                      "stature-weight r (crowd / records) |", "|---|---|---|---|---|---|---|"]
        for r in bodies["correlations"]:
            # Absent for mean faces: one head per age has no correlation with the bodies.
            head_body = f"{r['head_body_mean_abs_diff']:.3f}" if "head_body_mean_abs_diff" in r else "none (mean faces)"
            lines.append(f"| {r['population']} | {r['sex']} | {r['n']} | {r['source']} | {head_body} | "
                         f"{r['body_body_mean_abs_diff']:.3f} | {r['stature_weight_r']:.2f} / "
                         f"{r['records_stature_weight_r']:.2f} |")
    return lines


def _age_lines(groups: list[dict]) -> list[str]:
    """The ages section: who is how old, and whether the crowd changes with age as the records do."""
    if not groups:
        return []
    lines = ["", "## Ages", "",
             "Members' ages (whole years) and, where a group spans enough years, the crowd's own change per year "
             "of each measure against the records' (the line crowdface draws about; anthropometry.ages). "
             "Largest changes per decade first.", "",
             "| population | sex | n | ages | mean age | records' reference age |", "|---|---|---|---|---|---|"]
    lines += [f"| {g['population']} | {g['sex']} | {g['n']} | {g['age_min']:.0f}-{g['age_max']:.0f} | "
              f"{g['age_mean']:.1f} | {g['reference_age']:.1f} |" for g in groups]
    trends = [(g, t) for g in groups for t in g["trends"]]
    if trends:
        lines += ["", "| population | sex | measure | crowd per year | records per year | difference (SE) | "
                      "records per decade (SD) |", "|---|---|---|---|---|---|---|"]
        trends.sort(key=lambda gt: -abs(gt[1]["per_decade_sd"]))
        lines += [f"| {g['population']} | {g['sex']} | {t['measure']} | {t['crowd_per_year']:+.3f} ± {t['crowd_se']:.3f} "
                  f"{t['unit']} | {t['records_per_year']:+.3f} | {t['difference_se']:+.1f} | {t['per_decade_sd']:+.2f} |"
                  for g, t in trends[:12]]
    return lines


def render_html(report: dict, images: list[str], sheet: str) -> str:
    """The markdown report as one HTML page (markdown-it-py, CommonMark with tables)."""
    from markdown_it import MarkdownIt

    body = MarkdownIt("commonmark", {"html": False}).enable("table").render(render_markdown(report, images, sheet))
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}"
             "img{max-width:100%;display:block;margin:1em 0}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>crowdface report: "
            f"{html.escape(report['crowd']['name'])}</title><style>{style}</style></head><body>{body}</body></html>\n")
