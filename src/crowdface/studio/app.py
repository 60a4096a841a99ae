"""crowdface studio: the thesis's user interface (Figures E.1, E.2) as a local web app.

A thin FastAPI shell over the typed crowd (`crowdface.crowd.Crowd`) and the engine
functions the CLI uses (`crowdface.pipeline`, `crowdface.edit`): no rule is implemented
twice. Request bodies are pydantic models (`studio.models`). The front end (TypeScript +
three.js, built by Vite from studio/web/) is served from crowdface/studio/static/. Crowds
live in the studio's root directory, one folder each; every edit is saved to that crowd's
crowd.json atomically. Reads never change a crowd. Geometry crosses the wire in mm.
"""

from __future__ import annotations

import io
import re
import threading
import time
from dataclasses import asdict
import uuid
from pathlib import Path

import numpy as np

from crowdface.atomic import folder_lock
from crowdface.crowd import (CROWD_FILE, GALLERY_FILE, Crowd, CrowdSpec, FaceSettings, check_output_dir,
                             recover_interrupted_runs, valid_asymmetry, valid_truncation)
from crowdface.errors import CrowdfaceError, NotFound
from crowdface.exchange.render import lineup_image
from crowdface.anthropometry.ages import parse_ages
from crowdface.geometry.nuance import valid_strength
# At module level: FastAPI reads the (postponed) annotations of the routes from these globals.
from crowdface.studio.guard import LOOPBACK_NAMES, StudioGuard
from crowdface.studio.models import (CrowdRequest, DirectionRequest, ExportRequest, ImportRequest, LandmarkRequest,
                                     RerollRequest, ResetRequest, ValuesRequest, field_errors)

STATIC_DIR = Path(__file__).parent / "static"
STUDIO_MAX_SIZE = 5000  # members per crowd generated from the page: about 25 s on 2 cores (README: 10,000 in 48 s)
# A job still running after this long is stuck, not slow (20 times the largest crowd's time): it is stopped.
STUDIO_JOB_TIMEOUT_S = 600
# The slider's blend shape is a finite difference of the exact solve: 0.5 mm is well inside
# the solver's linear range (faces stay within 0.05 mm of the exact solve per 1 mm step) and
# far above its 1e-4 mm convergence, so the difference is not noise.
DIRECTION_STEP_MM = 0.5
# The member panel's body picture: 360 px high, enough to judge build beside the sliders.
BODY_PICTURE_SIZE = 360
CROWD_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


class JobStopped(Exception):
    """A generation job was cancelled or ran out of time."""


class Studio:
    """State of one studio: its root directory, generation jobs and one lock for crowd files."""

    def __init__(self, root: Path):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CrowdfaceError(f"the studio's crowds folder {self.root} cannot be used: {exc.strerror or exc}") from None
        self.jobs: dict[str, dict] = {}
        self.lock = threading.Lock()
        for folder in self.root.iterdir():  # a generation killed while swapping its crowd in is finished
            if folder.is_dir() and any(folder.glob(".crowdface-staging-*")):
                with folder_lock(folder):
                    recover_interrupted_runs(folder)
        self._crowds: dict[str, tuple[tuple[int, int] | None, Crowd]] = {}

    def crowd_dir(self, name: str) -> Path:
        if not CROWD_NAME.fullmatch(name or ""):
            raise CrowdfaceError(f"'{name}' is not a crowd name (letters, digits, - and _)")
        return self.root / name

    def crowds(self) -> list[str]:
        return sorted(p.parent.name for p in self.root.glob(f"*/{CROWD_FILE}"))

    def _stamp(self, name: str) -> tuple[int, int] | None:
        """Which crowd.json is on disk: every save renames a new file into place, so its inode
        changes even where the file system's clock is too coarse to tell two saves apart."""
        path = self.crowd_dir(name) / CROWD_FILE
        try:
            stat = path.stat()
        except FileNotFoundError:
            return None
        return stat.st_ino, stat.st_mtime_ns

    def load(self, name: str) -> Crowd:
        """The crowd, re-read only when crowd.json changed on disk."""
        stamp = self._stamp(name)
        cached = self._crowds.get(name)
        if cached is None or cached[0] != stamp:
            cached = (stamp, Crowd.load(self.crowd_dir(name)))
            self._crowds[name] = cached
        return cached[1]

    def save(self, name: str, crowd: Crowd) -> None:
        crowd.save(self.crowd_dir(name))
        self.remember(name, crowd)

    def remember(self, name: str, crowd: Crowd) -> None:
        """The crowd just written to crowd.json, kept so the next read need not parse it."""
        self._crowds[name] = (self._stamp(name), crowd)

    def start_generation(self, spec: CrowdSpec, faces: FaceSettings = FaceSettings()) -> str:
        from crowdface.anthropometry.populations import load_populations
        from crowdface.anthropometry.sampling import validate_request
        from crowdface.pipeline import generate_crowd

        out = self.crowd_dir(spec.name)
        validate_request(spec.size, spec.female_percent, spec.mix, load_populations(), max_size=STUDIO_MAX_SIZE)
        job = uuid.uuid4().hex[:12]
        with self.lock:  # two requests for one name: the second is refused, not silently lost
            check_output_dir(out, force=False)
            if any(j["state"] == "running" and j["crowd"] == spec.name for j in self.jobs.values()):
                raise CrowdfaceError(f"crowd '{spec.name}' is already being generated")
            self.jobs[job] = {"state": "running", "messages": [], "crowd": spec.name}

        started = time.monotonic()

        def progress(step) -> None:
            # The generation reports between batches; a cancel or a timeout stops it there.
            if self.jobs[job].get("cancel"):
                raise JobStopped("cancelled")
            if time.monotonic() - started > STUDIO_JOB_TIMEOUT_S:
                raise JobStopped(f"stopped after {STUDIO_JOB_TIMEOUT_S} s")
            self.jobs[job]["messages"].append(str(step))

        def work() -> None:
            try:
                generate_crowd(spec, out, formats=[], solver=faces.solver, gallery=True, contact_sheet=False,
                               progress=progress)
                self.jobs[job]["state"] = "done"
            except JobStopped as stop:
                self.jobs[job].update(state="cancelled", error=str(stop))
            except Exception as exc:  # reported to the page, which shows it next to the form
                self.jobs[job].update(state="error", error=str(exc))

        threading.Thread(target=work, daemon=True).start()
        return job


def create_app(root: Path, host: str = "127.0.0.1", token: str | None = None):
    """The studio over `root`; it answers requests addressed to loopback names or to `host`,
    or, with a `token`, whoever presents it."""
    from fastapi import FastAPI, HTTPException, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse, Response
    from fastapi.staticfiles import StaticFiles
    from starlette.exceptions import HTTPException as StarletteHTTPException

    from crowdface import edit
    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import request_errors
    from crowdface.atomic import atomic_write_bytes
    from crowdface.exchange.gltf import DEFAULT_GALLERY_ENCODING, gallery_glb
    from crowdface.exchange.topology import bust_topology, lod_topology
    from crowdface.pipeline import export_meshes, save_with_exports

    studio = Studio(root)
    app = FastAPI(title="crowdface studio")
    served = tuple(LOOPBACK_NAMES) + (() if host in ("0.0.0.0", "::", "") else (host,))
    app.add_middleware(StudioGuard, allowed_hosts=served, token=token)
    app.state.studio = studio

    @app.exception_handler(CrowdfaceError)
    async def crowdface_error(_request: Request, exc: CrowdfaceError):
        return JSONResponse(status_code=404 if isinstance(exc, NotFound) else 400, content={"error": str(exc)})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_request: Request, exc: StarletteHTTPException):
        return JSONResponse(status_code=exc.status_code, content={"error": str(exc.detail)}, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def invalid_body(_request: Request, exc: RequestValidationError):
        errors = field_errors(exc.errors())
        return JSONResponse(status_code=422, content={"error": "; ".join(f"{k}: {v}" for k, v in errors.items()),
                                                      "errors": errors})

    def mesh_response(positions_mm: np.ndarray, units: str = "mm") -> Response:
        return Response(np.ascontiguousarray(positions_mm, dtype=np.float32).tobytes(),
                        media_type="application/octet-stream", headers={"X-Units": units, "Cache-Control": "no-store"})

    @app.get("/api/state")
    def state():
        return {"root": str(studio.root), "crowds": studio.crowds()}

    @app.get("/api/populations")
    def populations():
        return [p.summary() for p in load_populations().values()]

    @app.get("/api/measurements")
    def measurements():
        return load_measurement_set().as_json()

    @app.post("/api/crowds")
    def new_crowd(body: CrowdRequest):
        errors = {}
        name = body.name.strip()
        try:
            if (studio.crowd_dir(name) / CROWD_FILE).exists():
                errors["name"] = f"a crowd named '{name}' already exists: choose another name"
        except CrowdfaceError as exc:
            errors["name"] = str(exc)
        mix = {pid: float(v) for pid, v in body.mix.items() if v != 0}
        size = body.size
        if isinstance(size, float):
            if not size.is_integer():
                errors["size"] = f"the size must be a whole number of members, got {size:g}"
            size = int(size) if np.isfinite(size) else 0
        ages = None
        if body.ages.strip():
            try:
                ages = parse_ages(body.ages)
            except CrowdfaceError as exc:
                errors["ages"] = str(exc).replace("--ages", "the ages")
        # The same rules as the command line, reported per field.
        for field, message in request_errors(size, float(body.female), mix, load_populations(),
                                             STUDIO_MAX_SIZE, ages).items():
            errors.setdefault(field, message)
        if not valid_truncation(body.truncate):
            errors["truncate"] = f"the truncation must be a positive number of SDs (3 keeps 99.7 %), got {body.truncate:g}"
        if not valid_asymmetry(body.asymmetry):
            errors["asymmetry"] = f"the asymmetry must be from 0 (none) to 1 (the thesis's +/- 5 %), got {body.asymmetry:g}"
        if not valid_strength(body.nuance):
            errors["nuance"] = f"the nuance must be from 0 (none) to 1 (the default), got {body.nuance:g}"
        if errors:
            return JSONResponse(status_code=422, content={"error": "; ".join(f"{k}: {v}" for k, v in errors.items()),
                                                          "errors": errors})
        spec = CrowdSpec(name=name, size=size, female_percent=float(body.female), mix=mix, seed=body.seed,
                         sampler=body.sampler, truncate_sd=float(body.truncate), asymmetry=float(body.asymmetry),
                         nuance=float(body.nuance), ages=ages)
        try:
            job = studio.start_generation(spec, FaceSettings(solver=body.solver))
        except CrowdfaceError as exc:
            message = str(exc)
            field = "name" if "exists" in message or "being generated" in message else \
                "mix" if "population" in message else "size"
            return JSONResponse(status_code=422, content={"error": f"{field}: {message}", "errors": {field: message}})
        return {"job": job}

    @app.get("/api/jobs/{job}")
    def job_state(job: str):
        if job not in studio.jobs:
            raise HTTPException(404, "no such job")
        return studio.jobs[job]

    @app.delete("/api/jobs/{job}")
    def cancel_job(job: str):
        """Stop a generation at its next batch; nothing of it stays on disk."""
        if job not in studio.jobs:
            raise HTTPException(404, "no such job")
        studio.jobs[job]["cancel"] = True
        return studio.jobs[job]

    @app.get("/api/crowds/{name}")
    def crowd_summary(name: str):
        crowd = studio.load(name)
        return {"name": crowd.name, "spec": crowd.spec.as_json(),
                "populations": {pid: asdict(record) for pid, record in crowd.populations.items()},
                "faces": crowd.faces_json(),
                "base_mesh": crowd.base_mesh.name,
                "members": [{"id": mid, "sex": sex, "population": pop,
                             "age_years": float(age) if np.isfinite(age) else None}
                            for mid, sex, pop, age in zip(crowd.ids, crowd.sexes, crowd.member_populations, crowd.ages)]}

    @app.get("/api/crowds/{name}/topology")
    def topology(name: str):
        """The bust every member of this crowd shares: triangles over its vertices (mm positions come per member)."""
        top = bust_topology(studio.load(name).engine)
        return {"vertex_count": int(len(top.vertices)), "indices": top.triangles.ravel().tolist(), "units": "mm"}

    def bust(crowd: Crowd, positions: np.ndarray) -> np.ndarray:
        return positions[bust_topology(crowd.engine).vertices]

    @app.get("/api/crowds/{name}/members/{member_id}")
    def member(name: str, member_id: str):
        return edit.member_view(studio.load(name), member_id)

    @app.get("/api/crowds/{name}/members/{member_id}/mesh")
    def member_mesh(name: str, member_id: str):
        crowd = studio.load(name)
        return mesh_response(bust(crowd, crowd.geometry(crowd.index_of(member_id)).positions))

    @app.post("/api/crowds/{name}/members/{member_id}/preview")
    def preview(name: str, member_id: str, body: ValuesRequest):
        """The mesh for unsaved slider values (mm): nothing is written."""
        crowd = studio.load(name)
        i = crowd.index_of(member_id)
        return mesh_response(bust(crowd, crowd.geometry(i, edit.requested_row(crowd, i, body.values)).positions))

    @app.post("/api/crowds/{name}/members/{member_id}/direction")
    def direction(name: str, member_id: str, body: DirectionRequest):
        """A slider as a blend shape: the bust's vertex motion per mm of the given measures
        (finite difference of the full solve + rig at the current values), float32 mm/mm."""
        crowd = studio.load(name)
        i = crowd.index_of(member_id)
        at = edit.requested_row(crowd, i, body.values)
        moved = np.array(at)
        for mid in body.measures:
            moved[crowd.column(mid)] += DIRECTION_STEP_MM
        base = crowd.geometry(i, at).positions
        shifted = crowd.geometry(i, moved).positions
        return mesh_response(bust(crowd, (shifted - base) / DIRECTION_STEP_MM), units="mm per mm")

    def saved(name: str, member_id: str, change) -> dict:
        # The thread lock orders this studio's requests; the folder lock orders them against other
        # processes writing the same crowd, and load() re-reads crowd.json if one of them did.
        with studio.lock, folder_lock(studio.crowd_dir(name)):
            crowd = change(studio.load(name))
            studio.save(name, crowd)
        return edit.member_view(crowd, member_id)

    def saved_within_norms(name: str, member_id: str, body: ValuesRequest, within, setter) -> dict:
        """Values saved with `setter`, limited by `within` to the plausible range unless the
        request allows the extreme; the answer says which were limited."""
        notes: dict[str, str] = {}

        def change(crowd: Crowd) -> Crowd:
            values = body.values
            if not body.allow_extreme:
                values, found = within(crowd, member_id, body.values)
                notes.update(found)
            return setter(crowd, member_id, values)

        return {**saved(name, member_id, change), "limited": notes}

    @app.put("/api/crowds/{name}/members/{member_id}")
    def save_member(name: str, member_id: str, body: ValuesRequest):
        return saved_within_norms(name, member_id, body, edit.within_norms, edit.set_requested)

    @app.get("/api/crowds/{name}/members/{member_id}/body.png")
    def body_picture(name: str, member_id: str):
        """The member's whole body, front and side (a PNG rendered here, about 0.3 s)."""
        crowd = studio.load(name)
        if not crowd.has_bodies:
            raise NotFound(f"crowd '{name}' has no bodies (an older crowd file or a custom base mesh)")
        i = crowd.index_of(member_id)
        buffer = io.BytesIO()
        lineup_image(crowd.engine, [(f"{member_id}", crowd.meshes(i, i + 1)[0])], BODY_PICTURE_SIZE).save(buffer, "PNG")
        return Response(buffer.getvalue(), media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.put("/api/crowds/{name}/members/{member_id}/body")
    def save_body(name: str, member_id: str, body: ValuesRequest):
        """Body values (mm; weight in kg): the member's body is solved again to meet them."""
        return saved_within_norms(name, member_id, body, edit.body_within_norms, edit.set_body)

    @app.post("/api/crowds/{name}/members/{member_id}/reset")
    def reset(name: str, member_id: str, body: ResetRequest = ResetRequest()):
        return saved(name, member_id, lambda crowd: edit.reset_member(crowd, member_id, body.ids))

    @app.post("/api/crowds/{name}/members/{member_id}/reroll")
    def reroll(name: str, member_id: str, body: RerollRequest = RerollRequest()):
        return saved(name, member_id, lambda crowd: edit.reroll_member(crowd, member_id, body.locked))

    @app.post("/api/crowds/{name}/members/{member_id}/import")
    def import_member(name: str, member_id: str, body: ImportRequest):
        notes: dict[str, str] = {}

        def change(crowd: Crowd) -> Crowd:
            crowd, found = edit.import_member(crowd, member_id, **body.model_dump())
            notes.update(found)
            return crowd

        return {**saved(name, member_id, change), "limited": notes}

    @app.post("/api/crowds/{name}/members/{member_id}/landmark")
    def landmark(name: str, member_id: str, body: LandmarkRequest):
        return saved(name, member_id, lambda crowd: edit.move_landmark(crowd, member_id, body.landmark, body.position))

    @app.get("/api/crowds/{name}/gallery.glb")
    def gallery(name: str):
        """The crowd's gallery; rebuilt (a derived file, never the crowd's data) when crowd.json is newer."""
        path = studio.crowd_dir(name) / GALLERY_FILE
        with studio.lock, folder_lock(studio.crowd_dir(name)):  # one rebuild at a time, never beside an edit
            crowd = studio.load(name)
            if not path.exists() or path.stat().st_mtime < (studio.crowd_dir(name) / CROWD_FILE).stat().st_mtime:
                members = [(crowd.ids[start + k], bust(crowd, positions))
                           for start, batch in crowd.mesh_batches() for k, positions in enumerate(batch)]
                encoding = crowd.exports.gallery_encoding if crowd.exports else DEFAULT_GALLERY_ENCODING
                level = crowd.exports.gallery_lod if crowd.exports else 0
                atomic_write_bytes(path, gallery_glb(lod_topology(crowd.engine, True, level), members,
                                                     crowd.engine.ground_mm,
                                                     looks=[crowd.look(i) for i in range(len(crowd))],
                                                     globe_radius_mm=crowd.engine.globe_radius_mm, encoding=encoding))
        return FileResponse(path, media_type="model/gltf-binary")

    @app.post("/api/crowds/{name}/export")
    def export(name: str, body: ExportRequest = ExportRequest()):
        """Every member in the chosen formats, with the crowd's own solver, region and base mesh."""
        with studio.lock, folder_lock(studio.crowd_dir(name)):
            crowd = studio.load(name)
            # As the crowd was last exported (rig, morphs, levels), else the defaults.
            options = crowd.exports.options() if crowd.exports else {}
            crowd, written = export_meshes(crowd, studio.crowd_dir(name), formats=list(body.formats),
                                           gallery=True, contact_sheet=True, **options)
            save_with_exports(crowd, studio.crowd_dir(name))
            studio.remember(name, crowd)
        return {"written": [str(p.relative_to(studio.root)) for p in written]}

    if STATIC_DIR.is_dir():
        app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    else:
        @app.get("/")
        def no_front_end():
            return JSONResponse(status_code=503, content={
                "error": "the studio's front end is not built: run 'make demo' or 'make test' (npm run build in studio/web)"})
    return app


def serve(root: Path, host: str = "127.0.0.1", port: int = 8765) -> None:
    import secrets

    import uvicorn

    local = host in LOOPBACK_NAMES
    # Beyond loopback anyone on the network could edit the crowds: a random token, printed in
    # the URL, admits only who was given it.
    token = None if local else secrets.token_urlsafe(24)
    app = create_app(root, host, token)
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{port}/" + ("" if local else f"?token={token}")
    if not local:
        print(f"crowdface studio: warning: serving beyond this machine ({host}); only browsers that open the "
              "URL below (it carries a token) are answered", flush=True)
    print(f"crowdface studio: {url}  (crowds in {Path(root).resolve()})", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning")
