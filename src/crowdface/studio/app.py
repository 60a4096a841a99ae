"""crowdface studio: the thesis's user interface (Figures E.1, E.2) as a local web app.

A small FastAPI app over the same engine functions as the CLI (crowdface.pipeline,
crowdface.edit, crowdface.exchange.gltf): no rule is implemented twice. The front end
(TypeScript + three.js, built by Vite from studio/web/) is served from
crowdface/studio_static/. Crowds live in the studio's root directory, one folder each;
every edit is written to that crowd's crowd.json atomically.
"""

from __future__ import annotations

import copy
import re
import threading
import uuid
from pathlib import Path

import numpy as np

from crowdface.crowd import CROWD_FILE, CrowdSpec, read_crowd, write_crowd
from crowdface.errors import CrowdfaceError

STATIC_DIR = Path(__file__).parent / "static"
STUDIO_MAX_SIZE = 5000  # members per crowd generated from the page


class Studio:
    """State of one studio: its root directory, generation jobs and one lock for crowd files."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.jobs: dict[str, dict] = {}
        self.lock = threading.Lock()
        self._docs: dict[str, tuple[int | None, dict]] = {}

    def crowd_dir(self, name: str) -> Path:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}", name or ""):
            raise CrowdfaceError(f"'{name}' is not a crowd name (letters, digits, - and _)")
        return self.root / name

    def crowds(self) -> list[str]:
        return sorted(p.parent.name for p in self.root.glob(f"*/{CROWD_FILE}"))

    def load(self, name: str) -> dict:
        """The crowd's document, re-read only when crowd.json changed on disk."""
        path = self.crowd_dir(name) / CROWD_FILE
        stamp = path.stat().st_mtime_ns if path.exists() else None
        cached = self._docs.get(name)
        if cached is None or cached[0] != stamp:
            cached = (stamp, read_crowd(self.crowd_dir(name)))
            self._docs[name] = cached
        return cached[1]

    def save(self, name: str, doc: dict) -> None:
        write_crowd(self.crowd_dir(name), doc)
        self._docs.pop(name, None)

    def start_generation(self, spec: CrowdSpec) -> str:
        from crowdface.pipeline import generate_crowd

        out = self.crowd_dir(spec.name)
        from crowdface.crowd import check_output_dir
        from crowdface.anthropometry.populations import load_populations
        from crowdface.anthropometry.sampling import SAMPLERS, validate_request

        check_output_dir(out, force=False)
        validate_request(spec.size, spec.female_percent, spec.mix, load_populations(), max_size=STUDIO_MAX_SIZE)
        if spec.sampler not in SAMPLERS:
            raise CrowdfaceError(f"unknown sampler '{spec.sampler}'")
        job = uuid.uuid4().hex[:12]
        self.jobs[job] = {"state": "running", "messages": [], "crowd": spec.name}

        def work() -> None:
            try:
                generate_crowd(spec, out, formats=[], gallery=True, contact_sheet=False,
                               progress=lambda msg: self.jobs[job]["messages"].append(msg))
                self.jobs[job]["state"] = "done"
            except Exception as exc:  # reported to the page, which shows it next to the form
                self.jobs[job].update(state="error", error=str(exc))

        threading.Thread(target=work, daemon=True).start()
        return job


def create_app(root: Path):
    from fastapi import Body, FastAPI, HTTPException, Request
    from fastapi.responses import FileResponse, JSONResponse, Response
    from fastapi.staticfiles import StaticFiles

    from crowdface import edit
    from crowdface.crowd import parse_mix
    from crowdface.exchange.gltf import gallery_glb
    from crowdface.geometry.engine import face_engine
    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import request_errors

    studio = Studio(root)
    app = FastAPI(title="crowdface studio")
    app.state.studio = studio

    @app.exception_handler(CrowdfaceError)
    async def crowdface_error(_request: Request, exc: CrowdfaceError):
        return JSONResponse(status_code=400, content={"error": str(exc)})

    def bust():
        engine = face_engine()
        return engine, engine.bust_topology

    @app.get("/api/state")
    def state():
        return {"root": str(studio.root), "crowds": studio.crowds()}

    @app.get("/api/populations")
    def populations():
        return [p.summary() for p in load_populations().values()]

    @app.get("/api/measurements")
    def measurements():
        return load_measurement_set().as_json()

    @app.get("/api/topology")
    def topology():
        """The bust every member shares: triangles over its vertices (mm positions come per member)."""
        engine, top = bust()
        return {"vertex_count": int(len(top.vertices)), "indices": top.triangles.ravel().tolist(), "units": "mm"}

    @app.post("/api/crowds")
    def new_crowd(body: dict = Body(...)):
        errors = {}
        name = str(body.get("name", "")).strip()
        try:
            studio.crowd_dir(name)
        except CrowdfaceError as exc:
            errors["name"] = str(exc)
        try:
            size = int(body.get("size", 0))
        except (TypeError, ValueError):
            errors["size"] = "size must be a whole number"
            size = 0
        try:
            female = float(body.get("female", 50))
        except (TypeError, ValueError):
            errors["female"] = "the share of women must be a number"
            female = 50.0
        mix = body.get("mix") or {}
        try:
            mix = {str(k): float(v) for k, v in mix.items() if float(v) != 0} if isinstance(mix, dict) else parse_mix(mix)
        except (TypeError, ValueError, CrowdfaceError):
            errors["mix"] = "each population share must be a number"
            mix = {}
        # The same rules as the command line, reported per field.
        for field, message in request_errors(size, female, mix, load_populations(), STUDIO_MAX_SIZE).items():
            errors.setdefault(field, message)
        sampler = str(body.get("sampler", "gaussian"))
        try:
            seed = int(body.get("seed", 0))
        except (TypeError, ValueError):
            errors["seed"] = "the seed must be a whole number"
            seed = 0
        if errors:
            return JSONResponse(status_code=422, content={"errors": errors})
        spec = CrowdSpec(name=name, size=size, female_percent=female, mix=mix, seed=seed, sampler=sampler)
        try:
            job = studio.start_generation(spec)
        except CrowdfaceError as exc:
            message = str(exc)
            field = "name" if "exists" in message else "mix" if "population" in message else "size"
            return JSONResponse(status_code=422, content={"errors": {field: message}})
        return {"job": job}

    @app.get("/api/jobs/{job}")
    def job_state(job: str):
        if job not in studio.jobs:
            raise HTTPException(404, "no such job")
        return studio.jobs[job]

    @app.get("/api/crowds/{name}")
    def crowd(name: str):
        doc = studio.load(name)
        return {"name": doc["name"], "spec": doc["spec"], "populations": doc["populations"],
                "members": [{"id": m["id"], "sex": m["sex"], "population": m["population"]} for m in doc["members"]],
                "faces": doc.get("faces", {})}

    @app.get("/api/crowds/{name}/members/{member_id}")
    def member(name: str, member_id: str):
        return edit.member_view(studio.load(name), member_id)

    def mesh_response(doc: dict, member_record: dict) -> Response:
        engine, top = bust()
        positions = edit.member_mesh(doc, member_record, measure=False)[top.vertices].astype(np.float32)
        return Response(positions.tobytes(), media_type="application/octet-stream",
                        headers={"X-Units": "mm", "Cache-Control": "no-store"})

    @app.get("/api/crowds/{name}/members/{member_id}/mesh")
    def member_mesh(name: str, member_id: str):
        doc = studio.load(name)
        return mesh_response(doc, edit.find_member(doc, member_id)[1])

    @app.post("/api/crowds/{name}/members/{member_id}/preview")
    def preview(name: str, member_id: str, body: dict = Body(...)):
        """The mesh for unsaved slider values (mm): nothing is written."""
        doc = studio.load(name)
        record = copy.deepcopy(edit.find_member(doc, member_id)[1])
        values = body.get("values", {})
        for mid, value in values.items():
            load_measurement_set().get(mid)
            if not float(value) > 0:
                raise CrowdfaceError(f"{mid}: {value} is not a positive length in mm")
            record["measurements"][mid]["requested"] = float(value)
        return mesh_response(doc, record)

    @app.post("/api/crowds/{name}/members/{member_id}/direction")
    def direction(name: str, member_id: str, body: dict = Body(...)):
        """A slider as a blend shape: the bust's vertex motion per mm of the given measures
        (finite difference of the full solve + rig at the current values), float32 mm/mm."""
        engine, top = bust()
        doc = studio.load(name)
        record = copy.deepcopy(edit.find_member(doc, member_id)[1])
        measures = [str(m) for m in body.get("measures", [])]
        for mid in measures:
            load_measurement_set().get(mid)
        for mid, value in body.get("values", {}).items():
            record["measurements"][load_measurement_set().get(mid).id]["requested"] = float(value)
        base = edit.member_mesh(doc, record, measure=False)[top.vertices]
        step = 0.5
        for mid in measures:
            record["measurements"][mid]["requested"] += step
        moved = edit.member_mesh(doc, record, measure=False)[top.vertices]
        return Response(((moved - base) / step).astype(np.float32).tobytes(), media_type="application/octet-stream",
                        headers={"X-Units": "mm per mm", "Cache-Control": "no-store"})

    def saved(name: str, fn) -> dict:
        with studio.lock:
            doc = copy.deepcopy(studio.load(name))
            member_id = fn(doc)
            studio.save(name, doc)
        return edit.member_view(doc, member_id)

    @app.put("/api/crowds/{name}/members/{member_id}")
    def save_member(name: str, member_id: str, body: dict = Body(...)):
        return saved(name, lambda doc: edit.set_requested(doc, member_id, body.get("values", {}))["id"])

    @app.post("/api/crowds/{name}/members/{member_id}/reset")
    def reset(name: str, member_id: str, body: dict = Body(default={})):
        return saved(name, lambda doc: edit.reset_member(doc, member_id, body.get("ids"))["id"])

    @app.post("/api/crowds/{name}/members/{member_id}/reroll")
    def reroll(name: str, member_id: str, body: dict = Body(default={})):
        return saved(name, lambda doc: edit.reroll_member(doc, member_id, list(body.get("locked", [])))["id"])

    @app.post("/api/crowds/{name}/members/{member_id}/landmark")
    def landmark(name: str, member_id: str, body: dict = Body(...)):
        return saved(name, lambda doc: edit.move_landmark(doc, member_id, body["landmark"], body["position"])["id"])

    @app.get("/api/crowds/{name}/gallery.glb")
    def gallery(name: str):
        path = studio.crowd_dir(name) / "gallery.glb"
        doc = studio.load(name)
        if not path.exists() or path.stat().st_mtime < (studio.crowd_dir(name) / CROWD_FILE).stat().st_mtime:
            engine, top = bust()
            members = [(m["id"], edit.member_mesh(doc, m)[top.vertices]) for m in doc["members"]]
            from crowdface.exchange.atomic import atomic_write_bytes

            atomic_write_bytes(path, gallery_glb(top, members, float(engine.base.positions[:, 1].min())))
        return FileResponse(path, media_type="model/gltf-binary")

    @app.post("/api/crowds/{name}/export")
    def export(name: str, body: dict = Body(default={})):
        from crowdface.geometry.engine import build_meshes

        formats = [f for f in body.get("formats", ["obj", "glb"]) if f in ("obj", "glb")]
        if not formats:
            raise CrowdfaceError("choose at least one format: obj, glb")
        with studio.lock:
            doc = studio.load(name)
            written = build_meshes(doc, studio.crowd_dir(name), formats=formats, gallery=True, contact_sheet=True)
            studio.save(name, doc)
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
    import uvicorn

    app = create_app(root)
    print(f"crowdface studio: http://{host}:{port}/  (crowds in {Path(root).resolve()})", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning")
