// crowdface studio: new crowd (thesis Fig. E.1), crowd browser (Fig. E.2), landmark editing,
// crowd overview, gallery, downloads.
// All geometry arrives from the server in millimetres; the scene works in millimetres too.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { zBand } from "./bands";
import { download, fraction } from "./downloads";
import { Gallery } from "./gallery";
import { type Overview, renderOverview } from "./overview";

interface Population { id: string; label: string; age_range: string; ages: Record<string, [number, number]>; citation: string; sexes: string[]; sample_sizes: Record<string, number | null>; }
interface Norm { mean: number; sd: number; source: string; }
interface Row { id: string; name: string; region: string; pair: string | null; landmarks: [string, string]; sampled: number; requested: number; achieved: number | null; derived: boolean; norm: Norm; }
interface BodyRow { id: string; name: string; unit: string; how: string; requested: number; achieved: number | null; tolerance: number; derived: boolean; norm: Norm; }
// A body measure its MakeHuman targets could not bring within the solve's tolerance.
const missedBy = (b: BodyRow) => b.achieved !== null && Math.abs(b.achieved - b.requested) > b.tolerance;
interface MemberView { id: string; sex: string; population: string; age_years: number | null; measurements: Row[]; landmarks: Record<string, [number, number, number]>; body: { measures: BodyRow[] } | null; }
interface CrowdMember { id: string; sex: string; population: string; age_years: number | null; beyond_2sd: number; beyond_3sd: number; }
interface CrowdSummary { name: string; members: CrowdMember[]; }

const $ = <T extends HTMLElement>(sel: string): T => document.querySelector(sel) as T;
// The status line says what the studio is doing, and says it plainly when something failed.
const status = (msg: string, kind: "info" | "busy" | "error" = "info") => {
  const el = $("#status");
  const words = document.createElement("span"); // an error's red runs under its words only
  words.textContent = msg;
  el.replaceChildren(words);
  el.className = kind;
  el.title = msg;
};
window.addEventListener("unhandledrejection", (e) => {
  status(String((e.reason as Error)?.message ?? e.reason), "error");
  e.preventDefault();
});

// Test and diagnostics hooks (read by the browser tests).
const hooks = {
  meshVersion: 0, lastUpdateMs: NaN, lastRenderMs: NaN, positionsSum: 0, ready: false, blendShapes: 0,
  galleryMembers: [] as string[], galleryLoads: 0,
  unsaved: (): boolean => false,
  // Where a member's bust appears on the page (client pixels), so a test can click it.
  galleryPoint: (_name: string): { x: number; y: number } | null => null,
  // Where a landmark's dot is on the page (client pixels), so a test can point at it.
  landmarkPoint: (_id: string): { x: number; y: number } | null => null,
  // The app's own work per slider input event and per redrawn frame (ms): the page stays
  // responsive when both stay well under a frame (16 ms).
  inputMs: [] as number[], frameMs: [] as number[],
  // Wait for each blend-shape frame to be drawn (reads a pixel back) to time input to pixels.
  measureLatency: new URLSearchParams(location.search).has("debug"),
};
(window as unknown as { __crowdface: typeof hooks }).__crowdface = hooks;

async function api<T>(path: string, init?: RequestInit): Promise<T> {
  let res: Response;
  try {
    res = await fetch(path, { headers: { "Content-Type": "application/json" }, ...init });
  } catch {
    throw new Error("the studio server did not answer: is it still running? Nothing was saved.");
  }
  if (!res.ok) {
    const body = await res.json().catch(() => ({ error: res.statusText }));
    throw Object.assign(new Error(body.error ?? "request failed"), { body, status: res.status });
  }
  return res.json() as Promise<T>;
}

// ------------------------------------------------------------------ tabs and crowd choice
let currentCrowd = "";
function showTab(name: string) {
  document.querySelectorAll<HTMLButtonElement>("nav .tab").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  for (const t of ["new", "browser", "overview", "gallery"]) $(`#tab-${t}`).hidden = t !== name;
  if (name !== "new" && !currentCrowd) status("there is no crowd yet: make one in New crowd");
  if (name === "browser") resizeViewer();
  if (name === "overview") void showOverview();
  if (name === "gallery") void showGallery();
}
document.querySelectorAll<HTMLButtonElement>("nav .tab").forEach((b) => b.addEventListener("click", () => showTab(b.dataset.tab!)));

// The crowd and member last open come back after a reload (this browser's storage).
const LAST_OPEN = "crowdface-last-open";
const lastOpen = (): { crowd?: string; member?: string } => {
  try { return JSON.parse(localStorage.getItem(LAST_OPEN) ?? "{}"); } catch { return {}; }
};
let crowdNames: string[] = [];
async function refreshCrowds(select?: string) {
  const state = await api<{ crowds: string[] }>("/api/state");
  crowdNames = state.crowds;
  const sel = $<HTMLSelectElement>("#crowd-select");
  sel.innerHTML = state.crowds.map((c) => `<option>${c}</option>`).join("");
  if (!state.crowds.length) sel.innerHTML = '<option value="">none yet</option>';
  const last = lastOpen().crowd;
  if (select) sel.value = select;
  else if (last && state.crowds.includes(last)) sel.value = last;
  suggestName();
  if (sel.value) await openCrowd(sel.value);
}
$<HTMLSelectElement>("#crowd-select").addEventListener("change", (e) => openCrowd((e.target as HTMLSelectElement).value));

// ------------------------------------------------------------------ new crowd form
const form = $<HTMLFormElement>("#new-form");
let populations: Population[] = [];
function mixTotal(): number {
  let total = 0;
  form.querySelectorAll<HTMLInputElement>("#mix-table input[data-pop]").forEach((i) => { total += Number(i.value) || 0; });
  $("#mix-total").textContent = String(Math.round(total * 100) / 100);
  $("#mix-total").style.color = Math.abs(total - 100) < 1e-6 ? "green" : "#b3261e";
  return total;
}
function ageCoverage(p: Population): string {
  const span = (sex: string) => (p.ages[sex] ? `${p.ages[sex][0]}-${p.ages[sex][1]}` : "-");
  return Object.keys(p.ages).length ? `${span("female")} / ${span("male")}` : p.age_range;
}
// Skin tones per population: a range of the default palette's tones (the Monk scale, light to
// dark). No source here gives their frequencies by population, so the artist chooses.
let skinTones: string[] = [];
function skinRange(pid: string): [number, number] {
  const end = (which: string) => Number(form.querySelector<HTMLInputElement>(`input[data-skin-${which}="${pid}"]`)!.value);
  return [end("from"), end("to")];
}
function showSwatches(pid: string) {
  const [from, to] = skinRange(pid);
  form.querySelector<HTMLElement>(`.swatches[data-pop="${pid}"]`)!.innerHTML = skinTones
    .map((c, k) => `<span style="background:${c}" class="${k + 1 >= from && k + 1 <= to ? "on" : "off"}" title="Monk ${k + 1}: ${c}"></span>`).join("");
}
async function buildForm() {
  [populations, { skin: skinTones }] = await Promise.all([api<Population[]>("/api/populations"), api<{ skin: string[] }>("/api/palette")]);
  const body = form.querySelector("#mix-table tbody")!;
  const tones = skinTones.length;
  body.innerHTML = populations.map((p, k) => `<tr><td title="${p.id}">${p.label}</td>
      <td><input data-pop="${p.id}" type="number" min="0" max="100" step="1" value="${k === 0 ? 100 : 0}" aria-label="${p.id} share (%)" /></td>
      <td class="skin"><input data-skin-from="${p.id}" type="number" min="1" max="${tones}" step="1" value="1" aria-label="${p.id} lightest skin tone" />–<input data-skin-to="${p.id}" type="number" min="1" max="${tones}" step="1" value="${tones}" aria-label="${p.id} darkest skin tone" /><span class="swatches" data-pop="${p.id}"></span></td>
      <td title="${p.citation}">${p.citation.split("(")[0].slice(0, 40)}</td><td class="ages" title="ages its records cover: women / men">${ageCoverage(p)}</td>
      <td>${p.sample_sizes.female ?? "-"} / ${p.sample_sizes.male ?? "-"}</td></tr>`).join("");
  body.querySelectorAll("input[data-pop]").forEach((i) => i.addEventListener("input", mixTotal));
  body.querySelectorAll<HTMLInputElement>("td.skin input").forEach((i) => i.addEventListener("input", () => showSwatches(i.dataset.skinFrom ?? i.dataset.skinTo!)));
  populations.forEach((p) => showSwatches(p.id));
  mixTotal();
  const range = form.elements.namedItem("female-range") as HTMLInputElement;
  const number = form.elements.namedItem("female") as HTMLInputElement;
  range.addEventListener("input", () => { number.value = range.value; });
  number.addEventListener("input", () => { range.value = number.value; });
}
// A field's error goes when the user changes that field: a corrected value must not stand
// beside the complaint about the old one until the next Generate.
form.addEventListener("input", (e) => {
  const input = e.target as HTMLInputElement;
  const field = input.dataset.pop ? "mix" : input.dataset.skinFrom || input.dataset.skinTo ? "palette" : input.name === "female-range" ? "female" : input.name;
  const el = form.querySelector<HTMLElement>(`.error[data-field="${field}"]`);
  if (el) el.textContent = "";
});
form.addEventListener("submit", async (e) => {
  e.preventDefault();
  form.querySelectorAll<HTMLElement>(".error").forEach((el) => { el.textContent = ""; });
  const value = (n: string) => (form.elements.namedItem(n) as HTMLInputElement).value;
  const mix: Record<string, number> = {};
  form.querySelectorAll<HTMLInputElement>("#mix-table input[data-pop]").forEach((i) => { if (Number(i.value)) mix[i.dataset.pop!] = Number(i.value); });
  // Every field is checked by the server, by the same rules as the command line, all at once.
  const request = { name: value("name").trim(), size: Number(value("size")), female: Number(value("female")), mix, sampler: value("sampler"),
    truncate: Number(value("truncate")), asymmetry: Number(value("asymmetry")), nuance: Number(value("nuance")), ages: value("ages"), solver: value("solver"), seed: Number(value("seed")),
    randomize_faces: (form.elements.namedItem("randomize_faces") as HTMLInputElement).checked, palette: paletteRequest(Object.keys(mix)) };
  const generate = $<HTMLButtonElement>("#generate");
  generate.disabled = true;
  try {
    const { job } = await api<{ job: string }>("/api/crowds", { method: "POST", body: JSON.stringify(request) });
    const s = await followJob(job, $<HTMLProgressElement>("#generate-progress"), $<HTMLButtonElement>("#cancel-generate"),
      (m) => { $("#generate-message").textContent = m ?? "sampling…"; });
    if (s.state !== "done") {
      throw Object.assign(new Error(s.error), { body: { errors: { name: `not generated: ${s.error}` } } });
    }
    $("#generate-message").textContent = `generated ${request.name}`;
    await refreshCrowds(request.name);
    showTab("browser");
  } catch (err) {
    const errors = (err as { body?: { errors?: Record<string, string> } }).body?.errors ?? { name: String(err) };
    for (const [field, message] of Object.entries(errors)) {
      const el = form.querySelector<HTMLElement>(`.error[data-field="${field}"]`) ?? form.querySelector<HTMLElement>('.error[data-field="name"]')!;
      el.textContent = message;
    }
    if (!(err as { body?: unknown }).body) status(String((err as Error).message ?? err), "error");
  } finally {
    generate.disabled = false;
  }
});

// The populations of the mix whose skin-tone range is not the whole scale, as the palette's
// own lists (the server checks them: an empty range is refused there, by name).
function paletteRequest(pids: string[]): { populations: Record<string, { skin: string[] }> } | null {
  const own: Record<string, { skin: string[] }> = {};
  for (const pid of pids) {
    const [from, to] = skinRange(pid);
    if (from !== 1 || to !== skinTones.length) own[pid] = { skin: skinTones.slice(Math.max(from, 1) - 1, Math.max(to, 0)) };
  }
  return Object.keys(own).length ? { populations: own } : null;
}

// A job on the server (a generation, a crowd's zip): its progress shown in `bar`, `cancel`
// offered while it runs; resolves with its last state (done, error or cancelled).
interface Job { state: string; messages: string[]; error?: string; download?: string; filename?: string; bytes?: number; }
async function followJob(job: string, bar: HTMLProgressElement, cancel: HTMLButtonElement, say: (m: string | undefined) => void): Promise<Job> {
  bar.hidden = false;
  bar.removeAttribute("value");
  cancel.hidden = false;
  cancel.disabled = false;
  cancel.onclick = async () => {
    cancel.disabled = true;
    say("cancelling at the next batch…");
    await api(`/api/jobs/${job}`, { method: "DELETE" });
  };
  try {
    for (;;) {
      const s = await api<Job>(`/api/jobs/${job}`);
      const last = s.messages.at(-1);
      say(s.state === "running" ? last : s.error ?? last);
      const done = fraction(last);
      if (done !== null) bar.value = done;
      if (s.state !== "running") return s;
      await new Promise((r) => setTimeout(r, JOB_POLL_MS));
    }
  } finally {
    bar.hidden = true;
    cancel.hidden = true;
  }
}
const JOB_POLL_MS = 250;
const COMMIT_IDLE_MS = 250; // a slider or typed value is saved once its control is idle this long // a job's progress lines come per 128-member batch, about a second apart

// ------------------------------------------------------------------ 3D viewer
const viewport = $("#viewport");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
viewport.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xddd6cf);
const camera = new THREE.PerspectiveCamera(30, 1, 1, 5000);
const controls = new OrbitControls(camera, renderer.domElement);
scene.add(new THREE.HemisphereLight(0xffffff, 0x886655, 1.4));
const key = new THREE.DirectionalLight(0xffffff, 1.6);
key.position.set(-200, 300, 500);
scene.add(key);
const geometry = new THREE.BufferGeometry();
const material = new THREE.MeshStandardMaterial({ color: 0xd8b6a0, roughness: 0.65, side: THREE.DoubleSide });
const mesh = new THREE.Mesh(geometry, material);
scene.add(mesh);
const landmarkGroup = new THREE.Group();
landmarkGroup.visible = false;
scene.add(landmarkGroup);
let target = new THREE.Vector3(0, 720, 60);

function resizeViewer() {
  const w = viewport.clientWidth || 600, h = viewport.clientHeight || 400;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  render();
}
window.addEventListener("resize", resizeViewer);
function render() {
  const t = performance.now();
  renderer.render(scene, camera);
  hooks.lastRenderMs = performance.now() - t;
}
controls.addEventListener("change", render);
const VIEW_DISTANCE_MM = 650; // a head fills the view at the viewer's 30 degree field
const COMPARE_ZOOM_OUT = 1.5; // two heads side by side, a bust width apart, fill it too
function viewFrom(yawDeg: number) {
  const r = VIEW_DISTANCE_MM * (compareMesh.visible ? COMPARE_ZOOM_OUT : 1), a = (yawDeg * Math.PI) / 180;
  camera.position.set(target.x + r * Math.sin(a), target.y, target.z + r * Math.cos(a));
  controls.target.copy(target);
  controls.update();
  render();
}
$("#view-front").addEventListener("click", () => viewFrom(0));
$("#view-profile").addEventListener("click", () => viewFrom(90));
$<HTMLInputElement>("#toggle-wire").addEventListener("change", (e) => { material.wireframe = (e.target as HTMLInputElement).checked; render(); });
$<HTMLInputElement>("#toggle-landmarks").addEventListener("change", (e) => { landmarkGroup.visible = (e.target as HTMLInputElement).checked; render(); });

// Each crowd has its own base mesh, so its own bust topology.
async function loadTopology(name: string) {
  const topo = await api<{ vertex_count: number; indices: number[] }>(`/api/crowds/${name}/topology`);
  geometry.setIndex(topo.indices);
  geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(topo.vertex_count * 3), 3));
}
let committed = new Float32Array(0); // the saved face's positions: blend shapes start from here
function setPositions(buffer: ArrayBuffer | Float32Array, isCommitted = false) {
  const attr = geometry.getAttribute("position") as THREE.BufferAttribute;
  const data = buffer instanceof Float32Array ? buffer : new Float32Array(buffer);
  if (isCommitted) committed = data.slice();
  (attr.array as Float32Array).set(data);
  attr.needsUpdate = true;
  geometry.computeVertexNormals();
  geometry.computeBoundingSphere();
  hooks.meshVersion += 1;
  let sum = 0;
  for (let i = 0; i < data.length; i += 7) sum += data[i];
  hooks.positionsSum = sum;
  render();
}

// ------------------------------------------------------------------ crowd browser
let crowd: CrowdSummary | null = null;
let member: MemberView | null = null;
let edited: Record<string, number> = {};
const undoStack: Record<string, number>[] = [];
const redoStack: Record<string, number>[] = [];
// Each member's undo history lives in the browser's storage, so it survives a reload; the
// steps are whole sets of requested values (mm), so an undo is one save like any other.
const HISTORY_STEPS = 50; // a session's worth of edits; older steps are dropped
const historyKey = () => `crowdface-history:${currentCrowd}:${member?.id}`;
function restoreHistory() {
  undoStack.length = 0;
  redoStack.length = 0;
  try {
    const kept = JSON.parse(localStorage.getItem(historyKey()) ?? "null");
    // Only steps of ids this member has (a crowd made again under the same name, without
    // bodies or with other measurements, would otherwise block the stack at a step it refuses).
    const known = new Set([...(member?.measurements ?? []).map((r) => r.id),
      ...(member?.body?.measures ?? []).map((b) => BODY_STEP + b.id)]);
    const usable = (entry: unknown): entry is Record<string, number> => !!entry && typeof entry === "object"
      && Object.keys(entry).length > 0 && Object.entries(entry).every(([k, v]) => known.has(k) && Number.isFinite(v));
    if (kept && Array.isArray(kept.undo) && Array.isArray(kept.redo)) {
      undoStack.push(...kept.undo.filter(usable));
      redoStack.push(...kept.redo.filter(usable));
    }
  } catch { /* a history this page cannot read is no history */ }
}
function keepHistory() {
  if (!member) return;
  undoStack.splice(0, Math.max(0, undoStack.length - HISTORY_STEPS));
  redoStack.splice(0, Math.max(0, redoStack.length - HISTORY_STEPS));
  try {
    localStorage.setItem(historyKey(), JSON.stringify({ undo: undoStack, redo: redoStack }));
  } catch { /* storage full or refused: the history still works until the page is left */ }
}

let crowdRandomized = true; // false: the crowd's faces sit at their populations' means
async function openCrowd(name: string) {
  const unlock = lockPanels();
  try {
    await settle();
    const summary = await api<CrowdSummary & { spec: { randomize_faces?: boolean } }>(`/api/crowds/${name}`);
    currentCrowd = name;
    crowd = summary;
    crowdRandomized = summary.spec.randomize_faces !== false;
    await loadTopology(name);
    renderMemberList();
    const last = lastOpen();
    const first = last.crowd === name && crowd.members.some((m) => m.id === last.member) ? last.member! : crowd.members[0]?.id;
    if (first) await openMember(first);
  } finally {
    unlock();
  }
}
// While another crowd or member opens, the open member's rows take no input: a value typed
// there would belong to a member on its way out (and with two crowds sharing member ids, to
// the wrong crowd). A value half typed is committed first (blurring fires its change).
let panelLocks = 0;
// Undo, redo, resets, re-rolls and landmark drags wait too: they act on the member shown.
function opensNow(): boolean {
  if (panelLocks > 0) status("wait a moment: another member is opening", "busy");
  return panelLocks > 0;
}
function lockPanels(): () => void {
  const panels = ["#measure-panel", "#body-panel"].map((sel) => $<HTMLElement>(sel));
  const active = document.activeElement as HTMLElement | null;
  if (active && panels.some((p) => p.contains(active))) active.blur();
  panelLocks++;
  panels.forEach((p) => { p.inert = true; });
  let released = false;
  return () => {
    if (released) return;
    released = true;
    if (--panelLocks === 0) panels.forEach((p) => { p.inert = false; });
  };
}
// The form offers a name no crowd has yet (plaza, plaza-2, …), so Generate works twice running.
function suggestName() {
  const input = form.elements.namedItem("name") as HTMLInputElement;
  if (!crowdNames.includes(input.value.trim())) return;
  const stem = input.value.trim().replace(/-\d+$/, "") || "plaza";
  let k = 2;
  while (crowdNames.includes(`${stem}-${k}`)) k += 1;
  input.value = `${stem}-${k}`;
}
function renderMemberList() {
  if (!crowd) return;
  // Words must match whole words: "male" finds the men, not every "female" too.
  const words = $<HTMLInputElement>("#member-filter").value.toLowerCase().split(/\s+/).filter(Boolean);
  // The open member's counts are its own, fresh from its last save.
  const counts = (m: CrowdMember) => {
    if (m.id !== member?.id) return [m.beyond_2sd, m.beyond_3sd];
    const z = member.measurements.map((r) => Math.abs(zOf(r, r.requested)));
    return [z.filter((v) => v > 2).length, z.filter((v) => v > 3).length];
  };
  const matches = (m: CrowdMember) => {
    const own = [m.id, m.sex, m.sex[0], m.population, ...m.population.split("-"), ...(counts(m)[0] ? ["outlier"] : [])];
    return words.every((w) => own.some((t) => t === w || (w.length > 2 && t.startsWith(w) && !(w === "male" && t === "female"))));
  };
  const list = $("#member-list");
  const shown = crowd.members.filter(matches);
  // One tab stop for the list (the open member, else the first): arrows move within it.
  const focusId = shown.some((m) => m.id === member?.id) ? member!.id : shown[0]?.id;
  list.innerHTML = shown
    .map((m) => {
      // How far out a member is, before opening it: its measurements beyond 3 SD (red) or 2 SD.
      const [two, three] = counts(m);
      const flag = three ? `<span class="flag z3" title="${three} measurements beyond ±3 SD of the norm (${two} beyond ±2 SD)">${three} &gt; 3 SD</span>`
        : two ? `<span class="flag z2" title="${two} measurements beyond ±2 SD of the norm">${two} &gt; 2 SD</span>` : "";
      return `<li data-id="${m.id}" role="option" aria-selected="${member?.id === m.id}" tabindex="${m.id === focusId ? 0 : -1}" class="${member?.id === m.id ? "selected" : ""}">${m.id} · ${m.sex[0].toUpperCase()} ·${m.age_years === null ? "" : ` ${m.age_years} y ·`} ${m.population} ${flag}</li>`;
    })
    .join("");
  // A click on the member already open keeps it as it is (and what was typed into it).
  const choose = (li: HTMLLIElement) => { if (li.dataset.id !== member?.id || opening) void openMember(li.dataset.id!); };
  list.querySelectorAll<HTMLLIElement>("li").forEach((li) => li.addEventListener("click", () => choose(li)));
  fillCompareChoices();
}
$("#member-filter").addEventListener("input", renderMemberList);
$("#member-list").addEventListener("keydown", (e) => {
  const li = (e.target as HTMLElement).closest("li");
  if (!li) return;
  const step = { ArrowDown: 1, ArrowUp: -1 }[e.key];
  if (step) {
    e.preventDefault();
    const next = (step > 0 ? li.nextElementSibling : li.previousElementSibling) as HTMLLIElement | null;
    if (!next) return;
    li.tabIndex = -1;
    next.tabIndex = 0;
    next.focus();
    void openMember(next.dataset.id!).then(() => (document.querySelector(`#member-list li[data-id="${next.dataset.id}"]`) as HTMLElement | null)?.focus());
  } else if (e.key === "Enter" || e.key === " ") {
    e.preventDefault();
    if (li.dataset.id !== member?.id) void openMember(li.dataset.id!);
  }
});

// Opening a member waits on two requests; a member opened meanwhile (a click while the page
// was still opening the first one) wins, and the older answer is dropped: it would otherwise
// replace the member shown and throw away the edits typed since.
let openRequest = 0;
let opening: { id: string; done: Promise<void> } | null = null;
function openMember(id: string): Promise<void> {
  // The same member asked for again while it opens (the page's own first open, then a click):
  // one open, not two whose second would reset what was typed after the first.
  if (opening && opening.id === id) return opening.done;
  const done = openMemberNow(id).finally(() => { if (opening?.done === done) opening = null; });
  opening = { id, done };
  return done;
}
async function openMemberNow(id: string) {
  const unlock = lockPanels();
  try {
    await showMember(id);
  } finally {
    unlock();
  }
}
async function showMember(id: string) {
  const mine = ++openRequest;
  await settle();
  const view = await api<MemberView>(`/api/crowds/${currentCrowd}/members/${id}`);
  const res = await fetch(`/api/crowds/${currentCrowd}/members/${id}/mesh`);
  const positions = await res.arrayBuffer();
  if (mine !== openRequest) return;
  member = view;
  edited = {};
  try { localStorage.setItem(LAST_OPEN, JSON.stringify({ crowd: currentCrowd, member: view.id })); } catch { /* not kept: fine */ }
  restoreHistory();
  refreshUndo();
  $<HTMLInputElement>("#show-sampled").checked = false;
  setPositions(positions, true);
  directions.clear();
  const lm = member.landmarks;
  target = new THREE.Vector3(0, (lm.v[1] + lm.gn[1]) / 2, lm.t_l[2]);
  if (hooks.meshVersion === 1) viewFrom(0);
  renderLandmarks();
  renderMeasurements();
  renderBody();
  renderMemberList();
  void refreshCompare();
  status(`${member.id}: ${member.sex}, ${member.population}${member.age_years === null ? "" : `, ${member.age_years} years`}`);
  hooks.ready = true;
}

const REGION_LABEL: Record<string, string> = { head: "Head", ears: "Ear", face: "Face", orbits: "Eyes", nose: "Nose", mouth: "Mouth" };
const GROUPS = ["Head", "Ear", "Jaw", "Face", "Eyes", "Nose", "Mouth"];
function groupOf(r: Row): string {
  const jaw = r.landmarks.some((l) => l.startsWith("go")) || (r.landmarks.includes("gn") && r.id.startsWith("t-"));
  return jaw ? "Jaw" : REGION_LABEL[r.region] ?? "Face";
}
const locks = new Set<string>();

// Where a value stands against its norm, in words an artist reads at a glance (all in mm).
const zOf = (r: Row, value: number) => (value - r.norm.mean) / r.norm.sd;
function statsText(r: Row, value: number): string {
  const z = zOf(r, value);
  const achieved = r.achieved === null ? "" : ` · on the mesh ${r.achieved.toFixed(1)} mm`;
  return `${value.toFixed(1)} mm · norm ${r.norm.mean.toFixed(1)} ± ${r.norm.sd.toFixed(1)} mm · z ${z >= 0 ? "+" : ""}${z.toFixed(1)}${achieved}`;
}
// Rows within 2 SD carry no band class: only the flagged ones are coloured.
const zClass = (z: number) => (zBand(z) === "z1" ? "" : zBand(z));
$<HTMLInputElement>("#out-of-range").addEventListener("change", () => { renderMeasurements(); renderBody(); });
$<HTMLInputElement>("#measure-search").addEventListener("input", () => { renderMeasurements(); renderBody(); });
// Search: every word must be found in the measurement's name, id, landmarks or group.
const searchWords = () => $<HTMLInputElement>("#measure-search").value.toLowerCase().split(/\s+/).filter(Boolean);
function matchesSearch(r: Row): boolean {
  const text = `${r.name} ${r.id} ${r.landmarks.join(" ")} ${groupOf(r)}`.toLowerCase();
  return searchWords().every((w) => text.includes(w));
}

// The rows' numbers (value, z, on the mesh) from the member as saved, without rebuilding the
// panel (a slider being dragged keeps its grip); a row with an unsaved value keeps it.
function restateRows() {
  if (!member) return;
  for (const r of member.measurements) {
    const row = document.querySelector<HTMLDivElement>(`#measure-panel .mrow[data-id="${r.id}"]`);
    if (row) restateRow(row, r, edited[r.id] ?? r.requested);
  }
}
// One row's words and colour for `value` (mm) against its norm.
function restateRow(row: HTMLElement, r: Row, value: number) {
  row.querySelector<HTMLSpanElement>(".stats")!.textContent = statsText(r, value);
  row.classList.remove("z2", "z3");
  if (zClass(zOf(r, value))) row.classList.add(zClass(zOf(r, value)));
}
function renderMeasurements() {
  if (!member) return;
  const panel = $("#measure-panel");
  const onlyOut = $<HTMLInputElement>("#out-of-range").checked;
  const byGroup = new Map<string, Row[]>();
  for (const r of member.measurements) {
    if (onlyOut && Math.abs(zOf(r, edited[r.id] ?? r.requested)) <= 2) continue;
    if (!matchesSearch(r)) continue;
    byGroup.set(groupOf(r), [...(byGroup.get(groupOf(r)) ?? []), r]);
  }
  if (byGroup.size === 0) {
    const search = $<HTMLInputElement>("#measure-search").value.trim();
    panel.innerHTML = `<p class="hint">${search ? `No measurement${onlyOut ? " beyond ±2 SD" : ""} matches “${search.replace(/[<&"]/g, "")}”.`
      : `Every measurement of ${member.id} is within ±2 SD of its norm.`}</p>`;
    return;
  }
  panel.innerHTML = GROUPS.filter((g) => byGroup.has(g)).map((g) => `<h3>${g}</h3>` + byGroup.get(g)!.map((r) => {
    const lo = r.norm.mean - 4 * r.norm.sd, hi = r.norm.mean + 4 * r.norm.sd;
    const pos = (v: number) => `${(100 * (v - lo)) / (hi - lo)}%`;
    const ticks = [-3, -2, -1, 0, 1, 2, 3].map((k) => `<span class="tick ${k === 0 ? "mean" : ""}" style="left:${pos(r.norm.mean + k * r.norm.sd)}" title="${k === 0 ? "mean" : `${k > 0 ? "+" : ""}${k} SD`}"></span>`).join("");
    const value = edited[r.id] ?? r.requested;
    return `<div class="mrow ${zClass(zOf(r, value))}" data-id="${r.id}" title="${r.norm.source.replace(/"/g, "'")}">
      <span class="name">${r.name} <span class="badge ${r.derived ? "derived" : "measured"}">${r.derived ? "derived" : "measured"}</span></span>
      <span class="slider"><input type="range" min="${lo.toFixed(2)}" max="${hi.toFixed(2)}" step="0.1" value="${value}" aria-label="${r.id}" />${ticks}</span>
      <input type="number" step="0.1" value="${value.toFixed(1)}" aria-label="${r.id} mm" />
      <input type="checkbox" class="lock" title="keep this value when re-rolling" aria-label="lock ${r.id} when re-rolling" ${locks.has(r.id) ? "checked" : ""} />
      <button class="reset" title="reset to the sampled value" aria-label="reset ${r.id} to the sampled value">↺</button>
      <span class="stats">${statsText(r, value)}</span></div>`;
  }).join("")).join("");
  panel.querySelectorAll<HTMLDivElement>(".mrow").forEach((row) => {
    const id = row.dataset.id!;
    const slider = row.querySelector<HTMLInputElement>('input[type="range"]')!;
    const number = row.querySelector<HTMLInputElement>('input[type="number"]')!;
    // The blend shape is fetched as soon as the pointer or the focus reaches the row, so it is
    // there by the time the slider is grabbed.
    row.addEventListener("pointerenter", () => { void direction(id); });
    slider.addEventListener("pointerdown", () => { void direction(id); });
    slider.addEventListener("focus", () => { void direction(id); });
    // The member as saved now (a save without rebuilding the panel replaces it).
    const restate = (value: number) => restateRow(row, member!.measurements.find((m) => m.id === id)!, value);
    slider.addEventListener("input", () => {
      const t0 = performance.now();
      number.value = Number(slider.value).toFixed(1);
      restate(Number(slider.value));
      void change(id, Number(slider.value), false);
      hooks.inputMs.push(performance.now() - t0);
    });
    slider.addEventListener("change", () => change(id, Number(slider.value), true));
    number.addEventListener("change", () => {
      slider.value = number.value;
      restate(Number(number.value));
      change(id, Number(number.value), true);
    });
    row.querySelector<HTMLInputElement>(".lock")!.addEventListener("change", (e) => {
      if ((e.target as HTMLInputElement).checked) locks.add(id); else locks.delete(id);
    });
    row.querySelector<HTMLButtonElement>(".reset")!.addEventListener("click", () => {
      // One step of the history like the member's own Reset, in the chain of stored changes.
      void changeMember("reset", { ids: [id] }, () => `reset ${id} of ${member!.id} to its sampled value`);
    });
  });
}

// The body: one row per body measure (mm, weight kg), saved when a slider is let go (the
// server solves MakeHuman's body targets to meet it, ~0.2 s), with the body's picture.
function renderBody() {
  const panel = $("#body-panel");
  if (!member) { panel.innerHTML = ""; return; }
  // Said, not just left out: a first-time user on a custom head looked for the body rows.
  if (!member.body) {
    panel.innerHTML = `<h3>Body</h3><p class="hint">No body measures in this crowd: a custom base mesh keeps its own body (MakeHuman's body targets fit MakeHuman's mesh only), and crowds made before bodies have none.</p>`;
    return;
  }
  const rows = member.body.measures;
  const text = (r: BodyRow, v: number) => {
    const z = (v - r.norm.mean) / r.norm.sd;
    const on = r.achieved === null ? "" : ` · on the mesh ${r.achieved.toFixed(1)} ${r.unit}${missedBy(r) ? ` (misses by more than ${r.tolerance.toFixed(1)} ${r.unit})` : ""}`;
    return `${v.toFixed(1)} ${r.unit} · norm ${r.norm.mean.toFixed(1)} ± ${r.norm.sd.toFixed(1)} ${r.unit} · z ${z >= 0 ? "+" : ""}${z.toFixed(1)}${on}`;
  };
  panel.innerHTML = `<h3>Body</h3><img id="body-picture" alt="${member.id}'s body, front and side" src="/api/crowds/${currentCrowd}/members/${member.id}/body.png?v=${encodeURIComponent(rows.map((r) => r.requested).join(","))}" />` +
    // The search and the ±2 SD filter choose body rows as they choose the face's.
    rows.filter((r) => searchWords().every((w) => `${r.name} ${r.id} body`.toLowerCase().includes(w))
      && (!$<HTMLInputElement>("#out-of-range").checked || Math.abs((r.requested - r.norm.mean) / r.norm.sd) > 2 || missedBy(r)))
    .map((r) => {
      const lo = Math.max(r.norm.mean - 4 * r.norm.sd, 0.1), hi = r.norm.mean + 4 * r.norm.sd;
      const z = (r.requested - r.norm.mean) / r.norm.sd;
      return `<div class="mrow ${zClass(z)}" data-body="${r.id}" title="${(r.how + " — " + r.norm.source).replace(/"/g, "'")}">
        <span class="name">${r.name} <span class="badge ${r.derived ? "derived" : "measured"}">${r.derived ? "derived" : "measured"}</span></span>
        <span class="slider"><input type="range" min="${lo.toFixed(1)}" max="${hi.toFixed(1)}" step="0.1" value="${r.requested}" aria-label="${r.id}" /></span>
        <input type="number" step="0.1" value="${r.requested.toFixed(1)}" aria-label="${r.id} ${r.unit}" />
        <span class="stats">${text(r, r.requested)}</span></div>`;
    }).join("");
  panel.querySelectorAll<HTMLDivElement>(".mrow").forEach((row) => {
    const id = row.dataset.body!;
    const r = rows.find((b) => b.id === id)!;
    const slider = row.querySelector<HTMLInputElement>('input[type="range"]')!;
    const number = row.querySelector<HTMLInputElement>('input[type="number"]')!;
    const stats = row.querySelector<HTMLSpanElement>(".stats")!;
    // In the one chain of stored changes, named by the crowd and member it was made on: a face
    // save queued before it, or another member opened meanwhile, cannot interleave with it.
    const commit = (value: number) => {
      if (!Number.isFinite(value) || value <= 0) {
        // Refused on the spot: the row shows what is kept, as a face row does.
        slider.value = String(r.requested);
        number.value = r.requested.toFixed(1);
        stats.textContent = text(r, r.requested);
        status(`${r.name} must be a positive number of ${r.unit}; kept ${r.requested.toFixed(1)} ${r.unit}`, "error");
        return;
      }
      const crowd = currentCrowd, memberId = member!.id;
      status(`shaping ${memberId}'s body…`, "busy");
      startPendingSave();
      return serial(async () => {
        const before = currentBodyValues();
        if (await saveBody(crowd, memberId, { [id]: value })) recordStep(before, currentBodyValues());
      });
    };
    slider.addEventListener("input", () => { number.value = Number(slider.value).toFixed(1); stats.textContent = text(r, Number(slider.value)); });
    slider.addEventListener("change", () => { void commit(Number(slider.value)); });
    number.addEventListener("change", () => { void commit(Number(number.value)); });
  });
}

// A body step of the history keeps the body's values under "body:<id>" (body and face ids
// are apart: stature, weight, ... against n-gn, ...), so one stack holds both in order.
const BODY_STEP = "body:";
function currentBodyValues(): Record<string, number> {
  const out: Record<string, number> = {};
  for (const b of member?.body?.measures ?? []) out[BODY_STEP + b.id] = b.requested;
  return out;
}
// Body values (mm; weight kg) of one member of one crowd, saved in the chain (the caller's
// serial()); the page follows when that member is still open. True once stored.
async function saveBody(crowd: string, memberId: string, values: Record<string, number>): Promise<boolean> {
  const stillOpen = () => currentCrowd === crowd && member?.id === memberId;
  let answer: MemberView & { limited?: Record<string, string> };
  try {
    answer = await api(`/api/crowds/${crowd}/members/${memberId}/body`, { method: "PUT", body: JSON.stringify({ values }) });
  } catch (err) {
    if (stillOpen()) {
      renderBody();
      status(notSaved(err as Error), "error");
    } else {
      status(`${memberId}'s body not saved: ${(err as Error).message.replace(/ Nothing was saved\.$/, "")}`, "error");
    }
    return false;
  }
  if (!stillOpen()) return true;
  member = answer;
  renderBody();
  const limited = Object.values(answer.limited ?? {});
  // A body the targets cannot reach is saved as near as they get, and the status says so.
  const missed = (answer.body?.measures ?? []).filter(missedBy).map((b) => `${b.name} reached ${b.achieved!.toFixed(1)} ${b.unit} of ${b.requested.toFixed(1)} asked`);
  const notes = [...limited, ...missed];
  status(notes.length ? `saved ${memberId}'s body; ${notes.join("; ")}` : `saved ${memberId}'s body to crowd.json`, missed.length ? "error" : "info");
  return true;
}
function currentValues(): Record<string, number> {
  const out: Record<string, number> = {};
  for (const r of member!.measurements) out[r.id] = r.requested;
  return out;
}
let previewInFlight = false;
let commitTimer: ReturnType<typeof setTimeout> | null = null;
let saveChain: Promise<void> = Promise.resolve();
let pendingCommit: (() => void) | null = null; // the save a commit timer waits to start
// Every change the server stores (saves, undo, reset, re-roll, landmark moves) runs one at a
// time, in order; a failure puts the saved member back on the page and never ends the chain
// (every later change would be skipped with it).
let storing = 0; // changes queued or on their way to the server
function serial(work: () => Promise<void>): Promise<void> {
  storing++;
  saveChain = saveChain.then(work).catch((err) => {
    // Putting the page back must not end the chain either (every later change would be skipped).
    try { failedSave(err as Error); } catch (again) { status(`not saved: ${(err as Error).message}`, "error"); console.error(again); }
  }).finally(() => { storing--; });
  return saveChain;
}
// Before another member or crowd opens: a save still waiting starts now, and every queued
// change finishes, against the member it was made on.
async function settle() {
  startPendingSave();
  await saveChain;
}
// A typed value still waiting for the control to go idle is queued now, before a change made
// after it (a reset, an undo, another member): the chain then stores them in the order made.
function startPendingSave() {
  if (pendingCommit) { clearTimeout(commitTimer!); pendingCommit(); }
}
let pendingPreview: { values: Record<string, number>; t0: number } | null = null;
// Unsaved edits: a value typed but not yet stored, or a change still on its way to the server.
// Leaving the page then asks first.
const unsaved = () => Object.keys(edited).length > 0 || commitTimer !== null || storing > 0;
hooks.unsaved = unsaved;
window.addEventListener("beforeunload", (e) => {
  if (unsaved()) { e.preventDefault(); e.returnValue = ""; }
});

async function change(id: string, value: number, commit: boolean) {
  if (!member) return;
  if (!(value > 0) || !Number.isFinite(value)) {
    const row = member.measurements.find((r) => r.id === id)!;
    const kept = edited[id] ?? row.requested;
    status(`${row.name}: a length must be a positive number of millimetres; kept ${kept.toFixed(1)} mm`, "error");
    const rowEl = document.querySelector<HTMLDivElement>(`.mrow[data-id="${id}"]`);
    rowEl?.querySelectorAll<HTMLInputElement>("input[type=range], input[type=number]").forEach((i) => { i.value = kept.toFixed(1); });
    if (rowEl) restateRow(rowEl, row, kept); // its words too, not the refused value's
    return;
  }
  const t0 = performance.now();
  const values: Record<string, number> = { [id]: value };
  const row = member.measurements.find((r) => r.id === id)!;
  if ($<HTMLInputElement>("#link-sides").checked && row.pair) {
    values[row.pair] = value;
    const other = document.querySelector<HTMLDivElement>(`.mrow[data-id="${row.pair}"]`);
    other?.querySelectorAll<HTMLInputElement>("input[type=range], input[type=number]").forEach((i) => { i.value = value.toFixed(1); });
  }
  Object.assign(edited, values);
  if (commit) {
    // Keyboard and drag fire many commits: save once the control is idle, one save at a time.
    // The status stops saying "saved" at once: the last save's word is not this edit's.
    status(`saving ${member.id}…`, "busy");
    if (commitTimer) clearTimeout(commitTimer);
    const target = { crowd: currentCrowd, id: member.id }; // the member it was typed on
    pendingCommit = () => {
      commitTimer = null;
      pendingCommit = null;
      void serial(async () => {
        if (currentCrowd !== target.crowd || member?.id !== target.id) {
          throw new Error(`${target.id} of ${target.crowd} is no longer open; the value typed there was not saved`);
        }
        const before = currentValues();
        await save({ ...before, ...edited }, false);
        undoStack.push(before);
        redoStack.length = 0;
        refreshUndo();
      });
    };
    commitTimer = setTimeout(pendingCommit, COMMIT_IDLE_MS);
  }
  // While a slider moves, it acts as a blend shape (the face's motion per mm, fetched when the
  // slider is grabbed): instant, client-side. The exact solve runs when the value is saved.
  const dir = directions.get(directionKey(id));
  if (dir && dir.length === committed.length) {
    // Input events come faster than frames: the face is redrawn once per frame, with the
    // latest value, so no input waits on a redraw.
    blend = { dir, delta: value - row.requested, t0: blend?.t0 ?? t0 };
    if (blendFrame === null) blendFrame = requestAnimationFrame(drawBlend);
    return;
  }
  pendingPreview = { values: { ...edited }, t0 };
  if (!previewInFlight) await flushPreview();
}

let blend: { dir: Float32Array; delta: number; t0: number } | null = null;
let blendFrame: number | null = null;
const blended = { positions: new Float32Array(0) };
function drawBlend() {
  blendFrame = null;
  if (!blend) return;
  const { dir, delta, t0 } = blend;
  blend = null;
  const start = performance.now();
  if (blended.positions.length !== committed.length) blended.positions = new Float32Array(committed.length);
  const out = blended.positions;
  for (let i = 0; i < out.length; i++) out[i] = committed[i] + dir[i] * delta;
  setPositions(out);
  hooks.frameMs.push(performance.now() - start);
  reportLatency(t0);
}

// Input-to-pixels latency. With measureLatency, reading one pixel back waits until the frame
// is really drawn (it stalls the page on a software renderer, so only when asked).
const pixel = new Uint8Array(4);
function reportLatency(t0: number) {
  if (hooks.measureLatency) {
    const gl = renderer.getContext();
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
  }
  hooks.lastUpdateMs = performance.now() - t0;
  // The latency readout is a developer's tool: shown only with ?debug in the address.
  if (new URLSearchParams(location.search).has("debug")) $("#update-ms").textContent = `update ${hooks.lastUpdateMs.toFixed(0)} ms`;
}

const directions = new Map<string, Float32Array>();
function directionKey(id: string): string {
  const row = member!.measurements.find((r) => r.id === id)!;
  return $<HTMLInputElement>("#link-sides").checked && row.pair ? [id, row.pair].sort().join("+") : id;
}
async function direction(id: string) {
  if (!member) return;
  const key = directionKey(id);
  if (directions.has(key)) return;
  const asked = committed;
  const res = await fetch(`/api/crowds/${currentCrowd}/members/${member.id}/direction`, {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ measures: key.split("+") }),
  });
  // Only for the face it was asked at: another member, or a save since, makes it stale.
  if (res.ok && asked === committed) {
    directions.set(key, new Float32Array(await res.arrayBuffer()));
    hooks.blendShapes = directions.size;
  }
}
async function flushPreview() {
  while (pendingPreview) {
    const { values, t0 } = pendingPreview;
    pendingPreview = null;
    previewInFlight = true;
    const asked = committed;
    const res = await fetch(`/api/crowds/${currentCrowd}/members/${member!.id}/preview`, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ values }) }).catch(() => null);
    if (res?.ok && asked === committed) { // not for a member opened or saved since
      setPositions(await res.arrayBuffer());
      reportLatency(t0);
    }
    previewInFlight = false;
  }
}
// What the server did not store goes back to what it has: the rows and the face show the
// saved member again, and the status says why.
const notSaved = (err: Error) => `not saved: ${err.message.replace(/ Nothing was saved\.$/, "")}; the values shown are the saved ones`;
function failedSave(err: Error) {
  edited = {};
  renderMeasurements();
  renderLandmarks();
  if (committed.length) setPositions(committed);
  status(notSaved(err), "error");
}
async function save(values: Record<string, number>, rebuildPanel = true) {
  const sent = { ...edited };
  status(`saving ${member!.id}…`, "busy");
  const answer = await api<MemberView & { limited?: Record<string, string> }>(`/api/crowds/${currentCrowd}/members/${member!.id}`, { method: "PUT", body: JSON.stringify({ values }) });
  member = answer;
  const limited = Object.values(answer.limited ?? {});
  // Keep edits made while this save was on its way; drop the ones it stored.
  for (const [k, v] of Object.entries(sent)) if (edited[k] === v) delete edited[k];
  for (const k of Object.keys(answer.limited ?? {})) delete edited[k];  // show what was stored
  await refreshMesh(rebuildPanel || limited.length > 0);
  if (!(rebuildPanel || limited.length > 0)) restateRows();
  renderMemberList();
  status(limited.length ? `saved ${member.id}; ${limited.join("; ")}` : `saved ${member.id} to crowd.json`);
}
async function refreshMesh(rebuildPanel = true) {
  const res = await fetch(`/api/crowds/${currentCrowd}/members/${member!.id}/mesh`);
  setPositions(await res.arrayBuffer(), true);
  directions.clear();
  renderLandmarks();
  if (rebuildPanel) { renderMeasurements(); renderBody(); }
  refreshUndo();
  $<HTMLInputElement>("#show-sampled").checked = false;
  void refreshCompare();
}
// A stored change as one step of the history (its values `before`), unless it changed nothing
// (a row reset twice, a value typed again).
function recordStep(before: Record<string, number>, now: Record<string, number>) {
  if (JSON.stringify(now) === JSON.stringify(before)) return;
  undoStack.push(before);
  redoStack.length = 0;
  refreshUndo();
}
// Undo and Redo are enabled only when there is something to undo or redo.
function refreshUndo() {
  $<HTMLButtonElement>("#undo").disabled = undoStack.length === 0;
  $<HTMLButtonElement>("#redo").disabled = redoStack.length === 0;
  keepHistory();
}
// Ctrl+Z / Ctrl+Shift+Z (and Ctrl+Y), except where a text field has its own undo.
document.addEventListener("keydown", (e) => {
  if (!(e.ctrlKey || e.metaKey)) return;
  const target = e.target as HTMLElement;
  if (target instanceof HTMLInputElement && ["text", "number", "search"].includes(target.type)) return;
  const key = e.key.toLowerCase();
  if (key !== "z" && key !== "y") return;
  e.preventDefault();
  $<HTMLButtonElement>(key === "y" || e.shiftKey ? "#redo" : "#undo").click();
});
// One step of the history: `from` gives it, `to` takes the current values; a failed save
// puts both back as they were.
function step(from: Record<string, number>[], to: Record<string, number>[]) {
  if (opensNow()) return;
  startPendingSave();
  return serial(async () => {
    const values = from.pop();
    if (!values || !member) return;
    // A step holds the face's values, the body's ("body:<id>"), or both (a reset, a re-roll).
    const face = Object.fromEntries(Object.entries(values).filter(([k]) => !k.startsWith(BODY_STEP)));
    const body = Object.fromEntries(Object.entries(values).filter(([k]) => k.startsWith(BODY_STEP))
      .map(([k, v]) => [k.slice(BODY_STEP.length), v]));
    const hasFace = Object.keys(face).length > 0, hasBody = Object.keys(body).length > 0;
    to.push({ ...(hasFace ? currentValues() : {}), ...(hasBody ? currentBodyValues() : {}) });
    try {
      if (hasFace) await save(face);
      if (hasBody && !await saveBody(currentCrowd, member.id, body)) {
        to.pop(); // not stored (the status says why): the step stays where it was
        from.push(values);
        return;
      }
    } catch (err) {
      to.pop();
      from.push(values);
      throw err;
    } finally {
      refreshUndo();
    }
  });
}
$("#undo").addEventListener("click", () => step(undoStack, redoStack));
$("#redo").addEventListener("click", () => step(redoStack, undoStack));
// A change the server makes to the whole member: one step of its history once it is stored.
function changeMember(path: string, body: unknown, said: () => string) {
  if (opensNow()) return;
  startPendingSave();
  return serial(async () => {
    if (!member) return;
    status(`saving ${member.id}…`, "busy");
    // A reset or a re-roll draws the body again too: the step holds both.
    const both = () => ({ ...currentValues(), ...currentBodyValues() });
    const before = both();
    member = await api<MemberView>(`/api/crowds/${currentCrowd}/members/${member.id}/${path}`, { method: "POST", body: JSON.stringify(body) });
    recordStep(before, both());
    await refreshMesh();
    status(said());
  });
}
$("#reset-member").addEventListener("click", () => changeMember("reset", {}, () => `reset ${member!.id} to its sampled values`));
$("#reroll").addEventListener("click", () => changeMember("reroll", { locked: [...locks] },
  () => `re-rolled ${member!.id}${crowdRandomized ? `, ${locks.size} measurements locked` : " to its population's mean (this crowd's faces are not randomized)"}`));
// ------------------------------------------------------------------ downloads
// The member as the command line's export writes it (the crowd's solver, region, rig), as a
// file in the browser's downloads.
$("#download-member").addEventListener("click", async () => {
  if (!member) { status("open or generate a crowd first: there is nothing to download", "error"); return; }
  const format = $<HTMLSelectElement>("#member-format").value;
  const button = $<HTMLButtonElement>("#download-member");
  button.disabled = true;
  status(`making ${member.id}'s ${format.toUpperCase()}…`, "busy");
  try {
    const bytes = await download(`/api/crowds/${currentCrowd}/members/${member.id}/download?format=${format}`, `${currentCrowd}-${member.id}.${format === "glb" ? "glb" : "zip"}`);
    status(`downloaded ${member.id} as ${format.toUpperCase()} (${(bytes / 1024).toFixed(0)} KB)`);
  } catch (err) {
    status(`download failed: ${(err as Error).message}`, "error");
  } finally {
    button.disabled = false;
  }
});
// The whole crowd as one zip, made by a job on the server (with progress, and a cancel).
$("#download-crowd").addEventListener("click", async () => {
  if (!currentCrowd) { status("open or generate a crowd first: there is nothing to download", "error"); return; }
  const button = $<HTMLButtonElement>("#download-crowd");
  const formats = $<HTMLSelectElement>("#crowd-formats").value.split(",");
  button.disabled = true;
  try {
    const { job } = await api<{ job: string }>(`/api/crowds/${currentCrowd}/download`, { method: "POST", body: JSON.stringify({ formats }) });
    const s = await followJob(job, $<HTMLProgressElement>("#download-progress"), $<HTMLButtonElement>("#cancel-download"),
      (m) => status(`zipping ${currentCrowd}: ${m ?? "starting…"}`, "busy"));
    if (s.state !== "done") throw new Error(s.error ?? s.state);
    // Fetched, not linked: a zip that is gone (served once already) says so instead of
    // landing in the downloads as an error page named .zip.
    status(`downloading ${s.filename} (${(s.bytes! / 2 ** 20).toFixed(1)} MB)…`, "busy");
    await download(s.download!, s.filename!);
    status(`downloaded ${s.filename} (${(s.bytes! / 2 ** 20).toFixed(1)} MB)`);
  } catch (err) {
    status(`crowd download failed: ${(err as Error).message}`, "error");
  } finally {
    button.disabled = false;
  }
});

// ------------------------------------------------------------------ compare
// Before and after: the face as sampled, before any edit, while the box is ticked.
$<HTMLInputElement>("#show-sampled").addEventListener("change", async (e) => {
  if (!member) return;
  if (!(e.target as HTMLInputElement).checked) { setPositions(committed); status(`${member.id} as edited`); return; }
  const asked = committed;
  const res = await fetch(`/api/crowds/${currentCrowd}/members/${member.id}/mesh?sampled=true`);
  if (!res.ok) { status(`the sampled face could not be shown (${res.status})`, "error"); return; }
  const positions = await res.arrayBuffer();
  if (asked !== committed || !$<HTMLInputElement>("#show-sampled").checked) return; // another face since
  setPositions(positions);
  status(`the face of ${member.id} as sampled, before any edit (the rows keep the edited values): untick "before edits" to return`);
});
// Two members side by side: the other one to the right, the measures that differ listed.
const compareGeometry = new THREE.BufferGeometry();
const compareMesh = new THREE.Mesh(compareGeometry, new THREE.MeshStandardMaterial({ color: 0xc9a791, roughness: 0.65, side: THREE.DoubleSide }));
compareMesh.visible = false;
scene.add(compareMesh);
function fillCompareChoices() {
  const sel = $<HTMLSelectElement>("#compare-with");
  const kept = sel.value;
  sel.innerHTML = '<option value="">nobody</option>' + (crowd?.members ?? []).filter((m) => m.id !== member?.id)
    .map((m) => `<option value="${m.id}">${m.id} · ${m.sex[0].toUpperCase()} · ${m.population}</option>`).join("");
  sel.value = crowd?.members.some((m) => m.id === kept && m.id !== member?.id) ? kept : "";
}
$<HTMLSelectElement>("#compare-with").addEventListener("change", () => { void refreshCompare(true); });
let compareRequest = 0;
let compared: { key: string; view: MemberView } | null = null; // the other member shown, by crowd/id
async function refreshCompare(announce = false) {
  const other = $<HTMLSelectElement>("#compare-with").value;
  const panel = $("#compare-panel");
  const mine = ++compareRequest;
  if (!other || !member || other === member.id) {
    panel.hidden = true;
    compared = null; // the other member may be edited while it is the open one
    if (compareMesh.visible) {
      compareMesh.visible = false;
      target.x = 0;
      viewFrom(0);
    }
    return;
  }
  // The other member is fetched once per choice: a save of this one changes only the table.
  const key = `${currentCrowd}/${other}`;
  if (compared?.key !== key) {
    const [view, res] = await Promise.all([api<MemberView>(`/api/crowds/${currentCrowd}/members/${other}`),
      fetch(`/api/crowds/${currentCrowd}/members/${other}/mesh`)]);
    const positions = new Float32Array(await res.arrayBuffer());
    if (mine !== compareRequest || !member) return;
    compared = { key, view };
    compareGeometry.setIndex(geometry.getIndex());
    compareGeometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    compareGeometry.computeVertexNormals();
  }
  const view = compared.view;
  // The other bust's own width: this one's geometry may be between crowds (zeros) just now.
  compareGeometry.computeBoundingBox();
  compareGeometry.computeBoundingSphere();
  const width = compareGeometry.boundingBox!.max.x - compareGeometry.boundingBox!.min.x;
  compareMesh.position.x = width * COMPARE_GAP;
  // The camera moves only when the pair's centre does (not after every save of this member).
  if (!compareMesh.visible || target.x !== compareMesh.position.x / 2) {
    compareMesh.visible = true;
    target.x = compareMesh.position.x / 2;
    viewFrom(0);
  }
  const theirs = new Map(view.measurements.map((r) => [r.id, r.requested]));
  const rows = member.measurements.map((r) => ({ r, d: (theirs.get(r.id) ?? r.requested) - r.requested }))
    .filter(({ d }) => Math.abs(d) >= COMPARE_MIN_MM).sort((a, b) => Math.abs(b.d) / b.r.norm.sd - Math.abs(a.d) / a.r.norm.sd);
  panel.hidden = false;
  panel.innerHTML = `<h3>${member.id} (left) and ${other} (right): ${rows.length} of ${member.measurements.length} measurements differ by ${COMPARE_MIN_MM} mm or more</h3>
    <table><thead><tr><th>measurement</th><th>${member.id}</th><th>${other}</th><th>difference</th></tr></thead><tbody>` +
    rows.map(({ r, d }) => `<tr data-id="${r.id}"><td>${r.name}</td><td>${r.requested.toFixed(1)}</td><td>${(r.requested + d).toFixed(1)}</td>
      <td>${d > 0 ? "+" : ""}${d.toFixed(1)} mm (${d > 0 ? "+" : ""}${(d / r.norm.sd).toFixed(1)} SD)</td></tr>`).join("") + "</tbody></table>";
  if (announce) status(`comparing ${member.id} with ${other}: ${rows.length} measurements differ`);
}
const COMPARE_GAP = 1.15; // the other bust stands this many bust widths to the right
const COMPARE_MIN_MM = 0.1; // below the slider's step, two values read the same

// ------------------------------------------------------------------ direct landmark editing (thesis 3.2)
const raycaster = new THREE.Raycaster();
const pointer = new THREE.Vector2();
let dragging: THREE.Mesh | null = null;
function renderLandmarks() {
  landmarkGroup.clear();
  if (!member) return;
  const sphere = new THREE.SphereGeometry(1.6, 12, 8);
  for (const [id, p] of Object.entries(member.landmarks)) {
    const dot = new THREE.Mesh(sphere, new THREE.MeshBasicMaterial({ color: 0xd02020 }));
    dot.position.set(p[0], p[1], p[2]);
    dot.name = id;
    landmarkGroup.add(dot);
  }
  render();
}
function setPointer(e: PointerEvent) {
  const rect = renderer.domElement.getBoundingClientRect();
  pointer.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
  raycaster.setFromCamera(pointer, camera);
}
renderer.domElement.addEventListener("pointerdown", (e) => {
  if (!landmarkGroup.visible || panelLocks > 0) return;
  setPointer(e);
  const hit = raycaster.intersectObjects(landmarkGroup.children)[0];
  if (hit) { dragging = hit.object as THREE.Mesh; controls.enabled = false; }
});
// A landmark's name shows under the pointer (its Farkas name and id).
const landmarkNames = new Map<string, string>();
void api<{ id: string; name: string }[]>("/api/landmarks").then((all) => all.forEach((lm) => landmarkNames.set(lm.id, lm.name)));
const landmarkTip = document.createElement("div");
landmarkTip.className = "landmark-tip";
landmarkTip.hidden = true;
viewport.append(landmarkTip);
renderer.domElement.addEventListener("pointerleave", () => { landmarkTip.hidden = true; });
hooks.landmarkPoint = (id: string) => {
  const dot = landmarkGroup.getObjectByName(id);
  if (!dot) return null;
  const p = dot.getWorldPosition(new THREE.Vector3()).project(camera);
  const rect = renderer.domElement.getBoundingClientRect();
  return { x: rect.left + ((p.x + 1) / 2) * rect.width, y: rect.top + ((1 - p.y) / 2) * rect.height };
};
renderer.domElement.addEventListener("pointermove", (e) => {
  if (!dragging && landmarkGroup.visible) {
    setPointer(e);
    const hit = raycaster.intersectObjects(landmarkGroup.children)[0];
    landmarkTip.hidden = !hit;
    if (hit) {
      const rect = viewport.getBoundingClientRect();
      landmarkTip.textContent = `${landmarkNames.get(hit.object.name) ?? hit.object.name} (${hit.object.name}): drag to move`;
      landmarkTip.style.left = `${e.clientX - rect.left + 12}px`;
      landmarkTip.style.top = `${e.clientY - rect.top + 12}px`;
    }
  }
  if (!dragging) return;
  setPointer(e);
  const hit = raycaster.intersectObject(mesh)[0];
  if (hit) { dragging.position.copy(hit.point); render(); }
});
renderer.domElement.addEventListener("pointerup", async () => {
  if (!dragging || !member) return;
  const p = dragging.position;
  const name = dragging.name;
  dragging = null;
  controls.enabled = true;
  await changeMember("landmark", { landmark: name, position: [p.x, p.y, p.z] }, () => `moved ${name}; the measurements that use it followed`);
});

// ------------------------------------------------------------------ overview
// One measurement across the crowd: every member a dot against its norm; click one to open it.
let overviewRequest = 0;
async function showOverview() {
  const host = $("#overview-plot");
  if (!currentCrowd || !member) { host.innerHTML = '<p class="hint">Open or generate a crowd first.</p>'; return; }
  const sel = $<HTMLSelectElement>("#overview-measure");
  const choices = [...member.measurements.map((r) => [r.id, `${r.name} (mm)`]), ...(member.body?.measures ?? []).map((r) => [r.id, `body: ${r.name} (${r.unit})`])];
  const kept = sel.value;
  sel.innerHTML = choices.map(([id, label]) => `<option value="${id}">${label}</option>`).join("");
  sel.value = choices.some(([id]) => id === kept) ? kept : choices[0][0];
  const mine = ++overviewRequest;
  const data = await api<Overview>(`/api/crowds/${currentCrowd}/overview?measure=${encodeURIComponent(sel.value)}`);
  if (mine !== overviewRequest) return; // another measure or crowd asked for since
  renderOverview(host, data, (id) => { showTab("browser"); void openMember(id); });
  const beyond = data.members.filter((m) => Math.abs(m.z) > 2).length;
  status(`${data.measure.name}: ${data.members.length} members, ${beyond} beyond ±2 SD of their norm`);
}
$<HTMLSelectElement>("#overview-measure").addEventListener("change", () => { void showOverview(); });

// ------------------------------------------------------------------ gallery (the thesis's museum of busts)
let gallery: Gallery | null = null;
let galleryRequest = 0;
async function showGallery() {
  if (!currentCrowd || !crowd) { $("#gallery-count").textContent = "no crowd yet: make one in New crowd"; return; }
  gallery ??= new Gallery($("#gallery-view"), (id) => { showTab("browser"); void openMember(id); });
  const popSel = $<HTMLSelectElement>("#gallery-population");
  const pops = [...new Set(crowd.members.map((m) => m.population))].sort();
  const keptPop = popSel.value;
  popSel.innerHTML = '<option value="">all</option>' + pops.map((p) => `<option>${p}</option>`).join("");
  popSel.value = pops.includes(keptPop) ? keptPop : "";
  status(`loading ${currentCrowd}'s gallery…`, "busy");
  const mine = ++galleryRequest;
  try {
    await gallery.show(currentCrowd, crowd.members, { population: popSel.value, sex: $<HTMLSelectElement>("#gallery-sex").value });
  } catch (err) {
    if (mine === galleryRequest) status(String((err as Error).message), "error");
    return;
  }
  if (mine !== galleryRequest) return; // a newer filter or crowd is on its way
  hooks.galleryMembers = gallery.visible();
  hooks.galleryLoads = gallery.loads;
  hooks.galleryPoint = (id: string) => gallery!.pointOf(id);
  $("#gallery-count").textContent = `${hooks.galleryMembers.length} of ${crowd.members.length} members`;
  status(`${currentCrowd}'s gallery: ${hooks.galleryMembers.length} members`);
}
for (const id of ["#gallery-population", "#gallery-sex"]) $(id).addEventListener("change", () => { void showGallery(); });
window.addEventListener("resize", () => gallery?.resize());

// ------------------------------------------------------------------ start
(async () => {
  await buildForm();
  resizeViewer();
  viewFrom(0);
  await refreshCrowds();
  if (crowd) showTab("browser");
})().catch((e) => status(String(e)));
