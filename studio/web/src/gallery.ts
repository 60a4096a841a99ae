// The gallery (the thesis's museum of busts): the crowd's gallery.glb, laid out in the page as
// a flat grid facing the camera, every member labelled, filtered by population and sex.
// The file is the export's own (its materials, its shared busts past 1,000 members); only the
// busts' places change here, so what the page shows is what an engine loading the file shows.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { GLTFLoader, type GLTF } from "three/examples/jsm/loaders/GLTFLoader.js";

export interface GalleryMember { id: string; sex: string; population: string; age_years: number | null; }
export interface GalleryFilter { population: string; sex: string; }

// Cells a little larger than a bust (0.27 m across): room between faces, and for a label below.
const CELL_WIDTH_FACTOR = 1.2;
const CELL_HEIGHT_FACTOR = 1.35;
// Labels are drawn only where a cell is at least this wide on screen: "crowd_0001 · F 24" at
// the smallest legible size (LABEL_MIN_PX) takes about 70 px; narrower, labels would overlap
// (zoom in to read them).
const LABEL_MIN_CELL_PX = 72;
const LABEL_MAX_PX = 13;
const LABEL_MIN_PX = 8; // smaller text is not read; the cell-width rule above hides it first
const LABEL_FILL = 0.95; // of a cell's width, so neighbouring labels keep a gap
const CLICK_SLOP_PX = 4; // a pointer that moved further between press and release panned
const GALLERY_FULL_DETAIL_MEMBERS = 200; // about two million triangles: a frame under a second on a software renderer
const GALLERY_COARSE_LEVEL = 2; // the coarsest of exchange.topology.LOD_RATIOS: 10 % of the triangles

interface Placed { id: string; home: THREE.Vector3; }

export class Gallery {
  loads = 0; // how many times a gallery.glb was parsed: a revisit with nothing changed parses none
  private renderer: THREE.WebGLRenderer;
  private labels: HTMLCanvasElement;
  private scene = new THREE.Scene();
  private camera = new THREE.PerspectiveCamera(35, 1, 0.01, 200);
  private controls: OrbitControls;
  private gltf: GLTF | null = null;
  private etag: string | null = null;
  private crowdName = "";
  private members: GalleryMember[] = [];
  private shown: Placed[] = [];
  private cellWidth = 0.3;
  private cellHeight = 0.4;
  private busts: THREE.Object3D[] = [];
  // Each instanced part's matrices as the file has them, so a new layout starts from the file.
  private fileMatrices = new Map<THREE.InstancedMesh, Float32Array>();
  private fileNodePositions = new Map<THREE.Object3D, THREE.Vector3>();
  private homes = new Map<string, THREE.Vector3>();
  private cells = new Map<string, THREE.Vector3>(); // each shown member's grid place (m)
  private pressedAt: { x: number; y: number } | null = null;
  private request = 0; // the latest show(): an older one's answer is dropped

  constructor(private host: HTMLElement, private open: (id: string) => void) {
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    host.appendChild(this.renderer.domElement);
    this.labels = document.createElement("canvas");
    this.labels.className = "gallery-labels";
    host.appendChild(this.labels);
    this.scene.background = new THREE.Color(0xddd6cf);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x886655, 1.4));
    const sun = new THREE.DirectionalLight(0xffffff, 1.4);
    sun.position.set(-2, 4, 5);
    this.scene.add(sun);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    // A flat grid is read like a page: drag pans, the wheel zooms, nothing turns it away.
    this.controls.enableRotate = false;
    this.controls.mouseButtons.LEFT = THREE.MOUSE.PAN;
    this.controls.screenSpacePanning = true;
    this.controls.addEventListener("change", () => this.draw());
    // A drag pans; only a press released where it began is a click on a face.
    this.renderer.domElement.addEventListener("pointerdown", (e) => { this.pressedAt = { x: e.clientX, y: e.clientY }; });
    this.renderer.domElement.addEventListener("click", (e) => {
      const moved = this.pressedAt ? Math.hypot(e.clientX - this.pressedAt.x, e.clientY - this.pressedAt.y) : 0;
      if (moved <= CLICK_SLOP_PX) this.click(e);
    });
  }

  /** Show `crowdName`'s gallery with `filter`; the file is parsed again only when it changed. */
  async show(crowdName: string, members: GalleryMember[], filter: GalleryFilter): Promise<void> {
    // Past GALLERY_FULL_DETAIL_MEMBERS, the busts at the coarsest level: 1,000 full busts are
    // ten million triangles, a frame of about 9 s on a software renderer (0.9 s at 10 %).
    const url = `/api/crowds/${crowdName}/gallery.glb${members.length > GALLERY_FULL_DETAIL_MEMBERS ? `?lod=${GALLERY_COARSE_LEVEL}` : ""}`;
    // The server answers 304 when the file is unchanged (ETag), so this costs no download.
    const mine = ++this.request;
    const res = await fetch(url, { cache: "no-cache" });
    if (!res.ok) {
      const body = await res.json().catch(() => ({ error: res.statusText }));
      throw new Error(`the gallery could not be made: ${body.error ?? res.statusText}`);
    }
    const etag = res.headers.get("etag");
    if (!this.gltf || crowdName !== this.crowdName || etag === null || etag !== this.etag) {
      const gltf = await new GLTFLoader().parseAsync(await res.arrayBuffer(), "");
      if (mine !== this.request) return; // a newer crowd or filter was asked for meanwhile
      this.loads += 1;
      if (this.gltf) this.scene.remove(this.gltf.scene);
      this.gltf = gltf;
      this.scene.add(gltf.scene);
      gltf.scene.updateMatrixWorld(true);
      this.index(gltf);
    }
    this.crowdName = crowdName;
    this.etag = etag;
    this.members = members;
    this.layout(filter);
  }

  /** The members shown now, in grid order. */
  visible(): string[] { return this.shown.map((p) => p.id); }

  /** Where a member's face is on the page (client pixels), for a test to click it. */
  pointOf(id: string): { x: number; y: number } | null {
    const place = this.cellCentre(id);
    if (!place) return null;
    const p = place.clone().project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return { x: rect.left + ((p.x + 1) / 2) * rect.width, y: rect.top + ((1 - p.y) / 2) * rect.height };
  }

  resize(): void {
    const w = this.host.clientWidth || 800, h = this.host.clientHeight || 500;
    this.renderer.setSize(w, h);
    this.labels.width = w * devicePixelRatio;
    this.labels.height = h * devicePixelRatio;
    this.labels.style.width = `${w}px`;
    this.labels.style.height = `${h}px`;
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.draw();
  }

  // One top-level node per member, named by its id; or, in a large crowd's gallery, one per
  // cluster of similar members, its shared bust instanced at each (extras.members, in instance
  // order: GLTFLoader makes each part an InstancedMesh). A member's home is its bust's centre
  // where the file places it.
  private index(gltf: GLTF): void {
    this.busts = [...gltf.scene.children];
    this.fileMatrices.clear();
    this.fileNodePositions.clear();
    this.homes.clear();
    const size = new THREE.Vector3();
    let widest = 0, tallest = 0;
    for (const node of this.busts) {
      this.fileNodePositions.set(node, node.position.clone());
      const ids: string[] | undefined = node.userData.members;
      if (!ids) {
        const box = new THREE.Box3().setFromObject(node);
        this.homes.set(node.name, box.getCenter(new THREE.Vector3()));
        box.getSize(size);
        widest = Math.max(widest, size.x);
        tallest = Math.max(tallest, size.y);
        continue;
      }
      const boxes = ids.map(() => new THREE.Box3());
      node.traverse((o) => {
        if (!(o instanceof THREE.InstancedMesh)) return;
        this.fileMatrices.set(o, (o.instanceMatrix.array as Float32Array).slice());
        o.geometry.computeBoundingBox();
        const m = new THREE.Matrix4();
        ids.forEach((_, k) => {
          o.getMatrixAt(k, m);
          boxes[k].union(o.geometry.boundingBox!.clone().applyMatrix4(m).applyMatrix4(o.matrixWorld));
        });
      });
      ids.forEach((id, k) => {
        this.homes.set(id, boxes[k].getCenter(new THREE.Vector3()));
        boxes[k].getSize(size);
        widest = Math.max(widest, size.x);
        tallest = Math.max(tallest, size.y);
      });
    }
    this.cellWidth = widest * CELL_WIDTH_FACTOR;
    this.cellHeight = tallest * CELL_HEIGHT_FACTOR;
  }

  private layout(filter: GalleryFilter): void {
    const wanted = this.members.filter((m) => (!filter.population || m.population === filter.population)
      && (!filter.sex || m.sex === filter.sex) && this.homes.has(m.id));
    const aspect = (this.host.clientWidth || 800) / (this.host.clientHeight || 500);
    const columns = Math.max(1, Math.ceil(Math.sqrt((wanted.length * aspect * this.cellHeight) / this.cellWidth)));
    const rows = Math.ceil(wanted.length / columns);
    this.shown = wanted.map((m) => ({ id: m.id, home: this.homes.get(m.id)! }));
    const cellOf = new Map<string, THREE.Vector3>();
    wanted.forEach((m, k) => {
      const c = k % columns, r = Math.floor(k / columns);
      cellOf.set(m.id, new THREE.Vector3((c - (columns - 1) / 2) * this.cellWidth, ((rows - 1) / 2 - r) * this.cellHeight, 0));
    });
    this.cells = cellOf;
    const hidden = new THREE.Matrix4().makeScale(0, 0, 0);
    for (const node of this.busts) {
      const ids: string[] | undefined = node.userData.members;
      if (!ids) {
        const cell = cellOf.get(node.name);
        node.visible = cell !== undefined;
        if (cell) node.position.copy(this.fileNodePositions.get(node)!).add(cell.clone().sub(this.homes.get(node.name)!));
        continue;
      }
      node.traverse((o) => {
        if (!(o instanceof THREE.InstancedMesh)) return;
        const file = this.fileMatrices.get(o)!;
        const toLocal = o.matrixWorld.clone().invert();
        const m = new THREE.Matrix4(), move = new THREE.Matrix4();
        ids.forEach((id, k) => {
          const cell = cellOf.get(id);
          if (!cell) { o.setMatrixAt(k, hidden); return; }
          // The instance moved in the world by (cell - home), expressed in the part's own frame.
          const shift = cell.clone().sub(this.homes.get(id)!);
          move.copy(toLocal).multiply(new THREE.Matrix4().makeTranslation(shift.x, shift.y, shift.z)).multiply(o.matrixWorld);
          m.fromArray(file, 16 * k);
          o.setMatrixAt(k, move.clone().multiply(m));
        });
        o.instanceMatrix.needsUpdate = true;
        o.computeBoundingSphere(); // culling and picking read it: it must follow the new places
        o.computeBoundingBox();
      });
    }
    this.gltf!.scene.updateMatrixWorld(true);
    this.frame(columns, rows);
  }
  private cellCentre(id: string): THREE.Vector3 | null { return this.cells.get(id)?.clone() ?? null; }

  // The camera straight in front of the grid, far enough back to see all of it.
  private frame(columns: number, rows: number): void {
    this.resize();
    const gridW = Math.max(columns, 1) * this.cellWidth, gridH = Math.max(rows, 1) * this.cellHeight;
    const fov = THREE.MathUtils.degToRad(this.camera.fov);
    const distance = Math.max(gridH / 2 / Math.tan(fov / 2), gridW / 2 / (Math.tan(fov / 2) * this.camera.aspect)) * 1.05;
    this.camera.position.set(0, 0, distance + this.cellWidth);
    this.camera.far = distance * 4 + 10;
    this.camera.updateProjectionMatrix();
    this.controls.target.set(0, 0, 0);
    this.controls.update();
    this.draw();
  }

  // A large crowd's frame can take seconds on a software renderer: draws wait for the next
  // animation frame and merge, so a drag does not queue one frame per pointer event.
  private drawPending = false;
  private draw(): void {
    if (this.drawPending) return;
    this.drawPending = true;
    requestAnimationFrame(() => {
      this.drawPending = false;
      this.drawNow();
    });
  }

  private drawNow(): void {
    this.renderer.render(this.scene, this.camera);
    const ctx = this.labels.getContext("2d")!;
    ctx.setTransform(devicePixelRatio, 0, 0, devicePixelRatio, 0, 0);
    ctx.clearRect(0, 0, this.labels.width, this.labels.height);
    const w = this.labels.width / devicePixelRatio, h = this.labels.height / devicePixelRatio;
    const a = new THREE.Vector3(0, 0, 0).project(this.camera), b = new THREE.Vector3(this.cellWidth, 0, 0).project(this.camera);
    const cellPx = Math.abs(b.x - a.x) * w / 2;
    if (cellPx < LABEL_MIN_CELL_PX) return;
    const byId = new Map(this.members.map((m) => [m.id, m]));
    const full = (m: GalleryMember) => [`${m.id} · ${m.sex[0].toUpperCase()}${m.age_years === null ? "" : ` ${m.age_years}`}`, m.population];
    const idOnly = (m: GalleryMember) => [m.id, ""];
    // One font size for every label, the largest at which the widest fits its cell (text
    // widths scale with the font size); where even the smallest does not, the id alone, and
    // where that does not fit either, no label.
    ctx.font = `${LABEL_MAX_PX}px system-ui, sans-serif`;
    const sizeFor = (of: (m: GalleryMember) => string[]) => {
      const widest = Math.max(...this.shown.flatMap(({ id }) => of(byId.get(id)!)).map((t) => ctx.measureText(t).width));
      return LABEL_MAX_PX * Math.min(1, (cellPx * LABEL_FILL) / widest);
    };
    let label = full, size = sizeFor(full);
    if (size < LABEL_MIN_PX) [label, size] = [idOnly, sizeFor(idOnly)];
    if (size < LABEL_MIN_PX) return;
    ctx.font = `${size}px system-ui, sans-serif`;
    ctx.textAlign = "center";
    ctx.fillStyle = "#222";
    for (const { id } of this.shown) {
      const cell = this.cells.get(id)!;
      const p = new THREE.Vector3(cell.x, cell.y - this.cellHeight * 0.43, 0).project(this.camera);
      const sx = ((p.x + 1) / 2) * w, sy = ((1 - p.y) / 2) * h;
      if (sx < -cellPx || sx > w + cellPx || sy < 0 || sy > h + 2 * size) continue;
      const [first, second] = label(byId.get(id)!);
      if (!second) { ctx.fillText(first, sx, sy); continue; }
      ctx.fillText(first, sx, sy);
      ctx.fillText(second, sx, sy + size * 1.15);
    }
  }

  private click(e: MouseEvent): void {
    if (!this.gltf) return;
    const rect = this.renderer.domElement.getBoundingClientRect();
    const ray = new THREE.Raycaster();
    ray.setFromCamera(new THREE.Vector2(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1), this.camera);
    // Up to the member's own node (a bust's parts are child meshes of it, named after it);
    // the nearest hit on a bust the filter shows.
    const bustOf = (o: THREE.Object3D | null) => { while (o && !this.busts.includes(o)) o = o.parent; return o; };
    for (const hit of ray.intersectObject(this.gltf.scene, true)) {
      const node = bustOf(hit.object);
      if (!node?.visible) continue;
      const id = node.userData.members ? node.userData.members[hit.instanceId ?? 0] : node.name;
      if (this.cells.has(id)) { this.open(id); return; }
    }
  }
}
