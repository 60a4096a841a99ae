// The crowd overview: for one measurement, each member as a dot against the norm its members
// were drawn from. People would rather look than read: an implausible member stands out.
import { zBand } from "./bands";
export interface OverviewMember { id: string; sex: string; population: string; age_years: number | null; value: number; achieved: number | null; z: number; norm_mean: number; norm_sd: number; }
export interface Overview { measure: { id: string; name: string; unit: string }; members: OverviewMember[]; }

const SVG = "http://www.w3.org/2000/svg";
const PANEL_HEIGHT = 120; // px per group: room for a density curve, a few stacked dots and the scale
const AXIS_LABEL_PX = 14; // each panel's scale, under its baseline
const MARGIN = { left: 190, right: 20, top: 10, bottom: 4 };
const DOT_MAX = 10; // px: dots shrink (to DOT_MIN) when a group's stacks would leave the panel
const DOT_MIN = 2;
const CURVE_POINTS = 160;
// The plot spans the norms to this many SD either side, so a member beyond 3 SD is inside it.
const NORM_SPAN_SD = 4;

const el = <K extends keyof SVGElementTagNameMap>(name: K, attrs: Record<string, string | number>): SVGElementTagNameMap[K] => {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  return node;
};

/** Draw `data` into `host`, one panel per population and sex; a click on a dot calls `open`. */
export function renderOverview(host: HTMLElement, data: Overview, open: (id: string) => void): void {
  host.innerHTML = "";
  const { measure, members } = data;
  if (!members.length) { host.textContent = "This crowd has no members."; return; }
  const groups = new Map<string, OverviewMember[]>();
  for (const m of members) {
    const key = `${m.population} · ${m.sex === "female" ? "women" : "men"}`;
    groups.set(key, [...(groups.get(key) ?? []), m]);
  }
  let lo = Infinity, hi = -Infinity;
  for (const m of members) {
    lo = Math.min(lo, m.value, m.norm_mean - NORM_SPAN_SD * m.norm_sd);
    hi = Math.max(hi, m.value, m.norm_mean + NORM_SPAN_SD * m.norm_sd);
  }
  const width = Math.max(host.clientWidth || 900, 500);
  const plotW = width - MARGIN.left - MARGIN.right;
  const x = (v: number) => MARGIN.left + ((v - lo) / (hi - lo)) * plotW;
  const height = groups.size * PANEL_HEIGHT + MARGIN.bottom + MARGIN.top;
  const svg = el("svg", { width, height, role: "img", "aria-label": `${measure.name} of every member against its norm` });
  [...groups.entries()].sort(([a], [b]) => a.localeCompare(b)).forEach(([label, group], g) => {
    const top = MARGIN.top + g * PANEL_HEIGHT, base = top + PANEL_HEIGHT - AXIS_LABEL_PX - 4;
    // The norm of this group: the mean of its members' own densities (each at its age).
    const xs = Array.from({ length: CURVE_POINTS }, (_, k) => lo + ((hi - lo) * k) / (CURVE_POINTS - 1));
    const pdf = xs.map((v) => group.reduce((s, m) => s + Math.exp(-0.5 * ((v - m.norm_mean) / m.norm_sd) ** 2) / m.norm_sd, 0) / group.length);
    const peak = Math.max(...pdf);
    const curveH = PANEL_HEIGHT * 0.62;
    const path = xs.map((v, k) => `${k ? "L" : "M"}${x(v).toFixed(1)},${(base - (pdf[k] / peak) * curveH).toFixed(1)}`).join("");
    svg.append(el("path", { d: `${path}L${x(hi)},${base}L${x(lo)},${base}Z`, class: "norm" }));
    svg.append(el("line", { x1: x(lo), x2: x(hi), y1: base, y2: base, class: "axis" }));
    const mean = group.reduce((s, m) => s + m.norm_mean, 0) / group.length;
    const sd = group.reduce((s, m) => s + m.norm_sd, 0) / group.length;
    for (const k of [-3, -2, -1, 0, 1, 2, 3]) {
      svg.append(el("line", { x1: x(mean + k * sd), x2: x(mean + k * sd), y1: base, y2: base - (k ? 6 : curveH), class: k ? "sd" : "mean" }));
    }
    // The scale, in the measurement's unit, under every panel: no scrolling to read a value.
    const step = niceStep((hi - lo) / 8);
    for (let v = Math.ceil(lo / step) * step; v <= hi; v += step) {
      const t = el("text", { x: x(v), y: base + AXIS_LABEL_PX, class: "tick" });
      t.textContent = `${+v.toFixed(6)}`;
      svg.append(t);
    }
    const unit = el("text", { x: MARGIN.left - 8, y: base + AXIS_LABEL_PX, class: "unit" });
    unit.textContent = measure.unit;
    svg.append(unit);
    const title = el("text", { x: 8, y: top + 18, class: "group" });
    title.textContent = label;
    const sub = el("text", { x: 8, y: top + 34, class: "sub" });
    sub.textContent = `${group.length} member${group.length === 1 ? "" : "s"} · norm ${mean.toFixed(1)} ± ${sd.toFixed(1)} ${measure.unit}`;
    svg.append(title, sub);
    // Dots stacked in columns one dot wide, smaller where a column would leave the panel.
    const stacks = new Map<number, number>();
    let dot = DOT_MAX;
    const tallest = () => Math.max(...stacks.values());
    for (;;) {
      stacks.clear();
      for (const m of group) { const c = Math.floor(x(m.value) / dot); stacks.set(c, (stacks.get(c) ?? 0) + 1); }
      if (tallest() * dot <= PANEL_HEIGHT - AXIS_LABEL_PX - 16 || dot <= DOT_MIN) break;
      dot = Math.max(DOT_MIN, dot * 0.8);
    }
    stacks.clear();
    for (const m of [...group].sort((a, b) => a.value - b.value)) {
      const c = Math.floor(x(m.value) / dot), level = stacks.get(c) ?? 0;
      stacks.set(c, level + 1);
      const circle = el("circle", { cx: (c + 0.5) * dot, cy: base - (level + 0.5) * dot, r: dot / 2 - 0.4, class: `dot ${zBand(m.z)}`, "data-id": m.id, tabindex: 0 });
      const tip = el("title", {});
      const on = m.achieved === null ? "" : `, on the mesh ${m.achieved.toFixed(1)} ${measure.unit}`;
      tip.textContent = `${m.id}: ${m.value.toFixed(1)} ${measure.unit}${on}, z ${m.z >= 0 ? "+" : ""}${m.z.toFixed(1)}${m.age_years === null ? "" : `, ${m.age_years} years`}`;
      circle.append(tip);
      circle.addEventListener("click", () => open(m.id));
      circle.addEventListener("keydown", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); open(m.id); } });
      svg.append(circle);
    }
  });
  host.append(svg);
}

function niceStep(raw: number): number {
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((k) => k * p).find((s) => s >= raw) ?? 10 * p;
}
