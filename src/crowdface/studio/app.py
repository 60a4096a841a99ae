"""crowdface studio: the thesis's user interface (Figures E.1, E.2) as a local web app.

A thin FastAPI shell over the typed crowd (`crowdface.crowd.Crowd`) and the engine
functions the CLI uses (`crowdface.pipeline`, `crowdface.edit`): no rule is implemented
twice. Request bodies are pydantic models (`studio.models`). The front end (TypeScript +
three.js, built by Vite from studio/web/) is served from crowdface/studio/static/. Crowds
live in the studio's root directory, one folder each; every edit is saved to that crowd's
crowd.json atomically. Reads never change a crowd. Geometry crosses the wire in mm.
"""

from __future__ import annotations

import fcntl
import io
import math
import os
import re
import shutil
import threading
import time
import zipfile
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field as dataclass_field
import uuid
from pathlib import Path
from typing import Callable

import numpy as np

from crowdface.anthropometry.body import BODY_IDS, BODY_MEASURES
from crowdface.atomic import LOCK_FILE, folder_lock
from crowdface.crowd import (CROWD_FILE, GALLERY_FILE, Crowd, CrowdSpec, FaceSettings, check_output_dir, group_key,
                             recover_interrupted_runs, valid_asymmetry, valid_truncation)
from crowdface.errors import CrowdfaceError, NotFound
from crowdface.progress import Progress, Step
from crowdface.exchange.render import lineup_image
from crowdface.anthropometry.ages import parse_ages
from crowdface.appearance import Palette
from crowdface.geometry.nuance import valid_strength
# At module level: FastAPI reads the (postponed) annotations of the routes from these globals.
from starlette.requests import Request

from crowdface.studio.guard import LOOPBACK_NAMES, StudioGuard
from crowdface.studio.models import (CrowdRequest, DirectionRequest, ExportRequest, ImportRequest, LandmarkRequest,
                                     GalleryLevel, MemberFormat, RerollRequest, ResetRequest, ValuesRequest, field_errors)

STATIC_DIR = Path(__file__).parent / "static"
# Members per crowd generated from the page, in one process: about a minute here (README:
# 1,000 members with the gallery in 11.3 s on one core, bodies solved).
STUDIO_MAX_SIZE = 5000
# A job still running after this long is stuck, not slow (ten times the largest crowd's time): it is stopped.
STUDIO_JOB_TIMEOUT_S = 600
# Ended jobs the studio remembers (their state, messages and error, for a page that polls
# late); older ones are forgotten as new jobs start, so a studio left running for days does
# not keep every job's progress lines.
JOBS_KEPT = 50
# The slider's blend shape is a finite difference of the exact solve: 0.5 mm is well inside
# the solver's linear range (faces stay within 0.05 mm of the exact solve per 1 mm step) and
# far above its 1e-4 mm convergence, so the difference is not noise.
DIRECTION_STEP_MM = 0.5
# The member panel's body picture: 360 px high, enough to judge build beside the sliders.
BODY_PICTURE_SIZE = 360
CROWD_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
# Downloads are staged and zipped, and galleries at other levels of detail than a crowd's own
# made, in this folder of the studio's root (not the system's temporary folder): on the
# crowds' own file system, a crowd-sized zip cannot fill a RAM-backed /tmp. No
# crowd can be named so (CROWD_NAME), and no crowd.json lies one level below the root in it,
# so Studio.crowds() never lists it. Each studio holds a subfolder of its own, locked while it
# runs: two studios may serve one root, and each removes only dead studios' leftovers.
WORK_DIR = ".crowdface-studio"
# A crowd's own stale gallery is rebuilt in a folder so named inside the crowd's folder, and
# renamed into place from there: one file system, even where the crowd folder links elsewhere.
# One left by a killed studio is removed by the next writer of that folder (folder_lock: a
# hidden name ending .tmp).
GALLERY_STAGING = (".crowdface-gallery-", ".tmp")
# A zip's text (OBJ, JSON, CSV, USDA, MTL) deflates to about a third at zlib's fastest level,
# 90 MB/s here; GLB, USDC, PNG and NPZ shrink by a fifth at most at under half that speed,
# so they are stored as they are.
ZIP_DEFLATED_SUFFIXES = (".obj", ".mtl", ".json", ".csv", ".usda")
ZIP_DEFLATE_LEVEL = 1
# A zip's progress lines: enough for a bar, few enough that a crowd of 15,000 files does not
# flood the job's messages; the job can be cancelled at each.
ZIP_PROGRESS_LINES = 50
JOB_KINDS = {"generate": "generated", "download": "zipped for download"}  # kind -> what is done to its crowd


class JobStopped(Exception):
    """A job was cancelled or ran out of time."""


@dataclass
class Job:
    """A background job of one crowd (JOB_KINDS) and, for a download, its zip once done."""

    kind: str
    crowd: str
    folder: Path  # its temporary files (a download's staging folder and zip), removed with the job's end
    state: str = "running"  # running, done, error or cancelled
    messages: list[str] = dataclass_field(default_factory=list)
    error: str | None = None
    cancel: bool = False
    zip_path: Path | None = None  # a done download's zip until it is fetched or replaced
    zip_bytes: int = 0
    zip_name: str | None = None  # the zip's file name, kept once the zip itself is gone
    expired: str | None = None  # why a done download's zip is gone
    ended: float = math.inf  # time.monotonic() when it stopped running

    def as_json(self, job_id: str) -> dict:
        out = {"kind": self.kind, "crowd": self.crowd, "state": self.state, "messages": self.messages}
        if self.error is not None:
            out["error"] = self.error
        if self.cancel:
            out["cancel"] = True
        if self.kind == "download" and self.state == "done":
            out.update(filename=self.zip_name, bytes=self.zip_bytes)
            if self.zip_path is not None:
                out["download"] = f"/api/jobs/{job_id}/download"
            else:
                out["expired"] = self.expired
        return out


class Studio:
    """State of one studio: its root directory, background jobs, and a lock per crowd."""

    def __init__(self, root: Path):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CrowdfaceError(f"the studio's crowds folder {self.root} cannot be used: {exc.strerror or exc}") from None
        self.jobs: dict[str, Job] = {}
        self.lock = threading.Lock()  # the studio's own state: its jobs, the crowds' locks
        self._crowd_locks: dict[str, threading.Lock] = {}
        for folder in self.root.iterdir():  # a generation killed while swapping its crowd in is finished
            if folder.is_dir() and any(folder.glob(".crowdface-staging-*")):
                with folder_lock(folder):
                    recover_interrupted_runs(folder)
        self._crowds: dict[str, tuple[tuple[int, int] | None, Crowd]] = {}
        self.work_dir = self._claim_work_dir()

    def _claim_work_dir(self) -> Path:
        """This studio's folder for temporary files (WORK_DIR), locked for as long as the
        studio lives; first the folders of studios that no longer run (their lock is free:
        a process's locks end with it, however it died) are removed with all they hold."""
        base = self.root / WORK_DIR
        with folder_lock(base):  # two studios starting at once: neither removes the other's new folder
            for folder in base.iterdir():
                if folder.is_dir():
                    with open(folder / LOCK_FILE, "a") as probe:
                        try:
                            fcntl.flock(probe.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                        except BlockingIOError:
                            continue  # a running studio's
                    shutil.rmtree(folder, ignore_errors=True)
            mine = base / uuid.uuid4().hex[:12]
            mine.mkdir()
            self._work_lock = open(mine / LOCK_FILE, "a")  # held open: closed (released) with this studio
            fcntl.flock(self._work_lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        return mine

    def crowd_dir(self, name: str) -> Path:
        if not CROWD_NAME.fullmatch(name or ""):
            raise CrowdfaceError(f"'{name[:80]}{'…' if len(name or '') > 80 else ''}' is not a crowd name "
                                 "(1 to 64 letters, digits, - and _, starting with a letter or digit)")
        return self.root / name

    @contextmanager
    def writing(self, name: str):
        """Held while this studio writes crowd `name` (edits, gallery rebuilds, exports): the
        crowd's own thread lock orders this studio's requests (one per crowd, so a long rebuild
        of one crowd's gallery holds back no other crowd's edits), its folder lock orders them
        against other processes writing it, and load() re-reads crowd.json if one of them did.
        Only for a crowd name (crowd_dir's rule)."""
        folder = self.crowd_dir(name)
        with self.lock:
            lock = self._crowd_locks.setdefault(name, threading.Lock())
        with lock, folder_lock(folder):
            yield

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

    def start_job(self, kind: str, crowd: str, work: Callable[[Job, Progress], None],
                  admit: Callable[[], None] = lambda: None) -> str:
        """Run `work(job, progress)` in a background thread as a job of `kind` (JOB_KINDS) on
        crowd `crowd`; its id. `progress(step)` adds a progress line, and stops the work there
        (JobStopped) once the job is cancelled or has run STUDIO_JOB_TIMEOUT_S. `admit` may
        refuse the job (under the studio's lock, so two requests cannot both pass it); one
        job of a kind runs per crowd. A job that fails or stops leaves no temporary file."""
        job_id = uuid.uuid4().hex[:12]
        with self.lock:  # two requests for one crowd: the second is refused, not silently lost
            admit()
            if any(j.state == "running" and j.crowd == crowd and j.kind == kind for j in self.jobs.values()):
                raise CrowdfaceError(f"crowd '{crowd}' is already being {JOB_KINDS[kind]}")
            self._forget_old_jobs()
            job = self.jobs[job_id] = Job(kind, crowd, self.work_dir / job_id)

        started = time.monotonic()

        def progress(step: Step) -> None:
            # The work reports between steps (a generation between batches); a cancel or a timeout stops it there.
            if job.cancel:
                raise JobStopped("cancelled")
            if time.monotonic() - started > STUDIO_JOB_TIMEOUT_S:
                raise JobStopped(f"stopped after {STUDIO_JOB_TIMEOUT_S} s")
            job.messages.append(str(step))

        def run() -> None:
            try:
                work(job, progress)
            except JobStopped as stop:
                ended = ("cancelled", str(stop))
            except Exception as exc:  # reported to the page, which shows it next to the form
                ended = ("error", str(exc))
            else:
                with self.lock:
                    job.ended, job.state = time.monotonic(), "done"
                    if job.zip_path is not None:
                        self._expire_older_downloads(job)
                return
            # Cleared before the state says the job ended: whoever reads that finds nothing left.
            shutil.rmtree(job.folder, ignore_errors=True)
            job.error, job.ended = ended[1], time.monotonic()  # first: an ended state always has them
            job.state = ended[0]

        threading.Thread(target=run, daemon=True).start()
        return job_id

    def _forget_old_jobs(self) -> None:
        """All but the JOBS_KEPT ended last are forgotten, a download's zip with its job
        (studio lock held); running jobs are kept."""
        ended = sorted((job.ended, job_id) for job_id, job in self.jobs.items() if job.state != "running")
        for _ended, job_id in ended[:max(len(ended) - JOBS_KEPT, 0)]:
            shutil.rmtree(self.jobs.pop(job_id).folder, ignore_errors=True)

    def _expire_older_downloads(self, newest: Job) -> None:
        """Only the newest zip of a crowd is kept: the earlier ones are removed (studio lock held)."""
        for job in self.jobs.values():
            if job is not newest and job.kind == "download" and job.crowd == newest.crowd and job.zip_path:
                shutil.rmtree(job.folder, ignore_errors=True)
                job.zip_path, job.expired = None, "a newer download of this crowd replaced it"

    def start_generation(self, spec: CrowdSpec, faces: FaceSettings = FaceSettings()) -> str:
        from crowdface.anthropometry.populations import load_populations
        from crowdface.anthropometry.sampling import validate_request
        from crowdface.pipeline import generate_crowd

        out = self.crowd_dir(spec.name)
        validate_request(spec.size, spec.female_percent, spec.mix, load_populations(), max_size=STUDIO_MAX_SIZE)

        def generate(_job: Job, progress: Progress) -> None:
            generate_crowd(spec, out, formats=[], solver=faces.solver, gallery=True, contact_sheet=False,
                           progress=progress)

        return self.start_job("generate", spec.name, generate, admit=lambda: check_output_dir(out, force=False))

    def start_download(self, name: str, formats: list[str]) -> str:
        """A job that exports crowd `name` as it is now (its folder untouched) in `formats`, with
        crowd.json and measurements.csv, into its own folder and zips it: <name>.zip, whose
        top folder is <name>/, the zip <name>-<formats>.zip."""
        from crowdface.pipeline import export_meshes, save_with_exports

        crowd = self.load(name)

        def download(job: Job, progress: Progress) -> None:
            staging = job.folder / name
            # As the crowd was last exported (rig, morphs, levels, gallery), else the defaults.
            options = crowd.export_options()
            exported, _written = export_meshes(crowd, staging, formats=formats, gallery=True, contact_sheet=True,
                                               progress=progress, **options)
            save_with_exports(exported, staging)
            # Named for its formats too: a GLB zip and an OBJ zip of one crowd do not overwrite
            # each other in a downloads folder.
            path = job.folder / f"{name}-{'-'.join(formats)}.zip"
            with zipfile.ZipFile(path, "w") as archive:
                files = sorted(p for p in staging.rglob("*") if p.is_file())
                every = max(1, len(files) // ZIP_PROGRESS_LINES)
                for k, file in enumerate(files, 1):
                    add_to_zip(archive, file, f"{name}/{file.relative_to(staging).as_posix()}")
                    if k % every == 0 or k == len(files):
                        progress(Step("zip", k, len(files), f"zipped {k}/{len(files)} files"))
            shutil.rmtree(staging)
            job.zip_path, job.zip_bytes, job.zip_name = path, path.stat().st_size, path.name

        return self.start_job("download", name, download)

    def take_download(self, job_id: str) -> tuple[Job, Path]:
        """A done download's job and zip, handed out once: the zip is the caller's to remove."""
        with self.lock:
            job = self.jobs.get(job_id)
            if job is None or job.kind != "download":
                raise NotFound(f"no download job '{job_id}'")
            if job.state != "done":
                raise NotFound(f"download job '{job_id}' is {job.state}: its zip is not there")
            if job.zip_path is None:
                raise NotFound(f"the zip of download job '{job_id}' is gone: {job.expired}")
            path, job.zip_path, job.expired = job.zip_path, None, "downloaded already (a zip is served once)"
        return job, path


def add_to_zip(archive: zipfile.ZipFile, path: Path, name: str) -> None:
    """`path` into `archive` as `name`: text deflated, the rest stored (ZIP_DEFLATED_SUFFIXES)."""
    if path.suffix in ZIP_DEFLATED_SUFFIXES:
        archive.write(path, name, compress_type=zipfile.ZIP_DEFLATED, compresslevel=ZIP_DEFLATE_LEVEL)
    else:
        archive.write(path, name, compress_type=zipfile.ZIP_STORED)


def crowd_overview(crowd: Crowd, measure_id: str) -> dict:
    """One measure across the crowd (a face measurement, mm, or a body measure, mm or kg): per
    member its requested value, the value on its mesh (None where none was measured) and its
    own norm at its age, with the z-score; each (population, sex) group at once."""
    if measure_id in crowd.measurement_ids:
        k = crowd.column(measure_id)
        measure = {"id": measure_id, "name": crowd.mset.get(measure_id).name, "unit": "mm"}
        values, achieved, tables = crowd.requested[:, k], crowd.achieved[:, k], crowd.norms
    elif measure_id in BODY_IDS:
        if not crowd.has_bodies:
            raise NotFound(f"crowd '{crowd.name}' has no bodies (an older crowd file or a custom base mesh): "
                           f"no '{measure_id}'")
        k = BODY_IDS.index(measure_id)
        measure = {"id": measure_id, "name": BODY_MEASURES[k].name, "unit": BODY_MEASURES[k].unit}
        values, achieved, tables = crowd.body_requested[:, k], crowd.body_achieved[:, k], crowd.body_norms
    else:
        raise NotFound(f"no measure '{measure_id}': give a face measurement id (see /api/measurements) or a body "
                       f"measure ({', '.join(BODY_IDS)})")
    means, sds = norms_at_ages(crowd, tables)
    mean, sd = means[:, k], sds[:, k]
    columns = zip(crowd.ids, crowd.sexes, crowd.member_populations, *(finite_or_none(a) for a in
                  (crowd.ages, values, achieved, (values - mean) / sd, mean, sd)))
    keys = ("id", "sex", "population", "age_years", "value", "achieved", "z", "norm_mean", "norm_sd")
    return {"measure": measure, "members": [dict(zip(keys, row)) for row in columns]}


def norms_at_ages(crowd: Crowd, tables) -> tuple[np.ndarray, np.ndarray]:
    """(N, M) means and SDs of each member's own norm at its age, from `tables` (the crowd's
    face norms or body norms, by group): as Crowd.norms_of(i), each (population, sex) at once."""
    groups = np.array([group_key(p, s) for p, s in crowd.groups])
    first = next(iter(tables.values()))
    mean, sd = np.zeros((len(crowd), len(first.sd))), np.zeros((len(crowd), len(first.sd)))
    for key in np.unique(groups):
        rows = np.flatnonzero(groups == key)
        mean[rows], sd[rows] = tables[key].means_at(crowd.ages[rows]), tables[key].sd
    return mean, sd


def face_z_scores(crowd: Crowd) -> np.ndarray:
    """(N, M) each member's requested face measurements against its own norm at its age, in SD."""
    mean, sd = norms_at_ages(crowd, crowd.norms)
    return (crowd.requested - mean) / sd


def finite_or_none(values: np.ndarray) -> list[float | None]:
    """Floats for JSON, None for NaN (nothing measured, an unknown age)."""
    return [v if math.isfinite(v) else None for v in values.tolist()]


def create_app(root: Path, host: str = "127.0.0.1", token: str | None = None):
    """The studio over `root`; it answers requests addressed to loopback names or to `host`,
    or, with a `token`, whoever presents it."""
    import tempfile

    from fastapi import FastAPI, HTTPException
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse, Response
    from fastapi.staticfiles import StaticFiles
    from starlette.background import BackgroundTask
    from starlette.exceptions import HTTPException as StarletteHTTPException
    from starlette.staticfiles import NotModifiedResponse

    from crowdface import edit
    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import request_errors
    from crowdface.exchange.topology import bust_topology
    from crowdface.pipeline import UNIT_MM, export_member, export_meshes, save_with_exports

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

    @app.get("/api/palette")
    def default_palette():
        """The default skin and iris colours (sRGB hex) and where they come from."""
        return Palette().as_json()

    @app.get("/api/landmarks")
    def landmarks():
        """Each landmark's id and name (Farkas's), for the page's labels."""
        return [{"id": lm.id, "name": lm.name, "region": lm.region} for lm in load_measurement_set().landmarks]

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
        palette = Palette()
        try:
            palette = Palette.from_json(body.palette)
            palette.check_populations(load_populations())
        except CrowdfaceError as exc:
            errors["palette"] = str(exc)
        if errors:
            return JSONResponse(status_code=422, content={"error": "; ".join(f"{k}: {v}" for k, v in errors.items()),
                                                          "errors": errors})
        spec = CrowdSpec(name=name, size=size, female_percent=float(body.female), mix=mix, seed=body.seed,
                         sampler=body.sampler, truncate_sd=float(body.truncate), asymmetry=float(body.asymmetry),
                         nuance=float(body.nuance), ages=ages, randomize_faces=body.randomize_faces, palette=palette)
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
        found = studio.jobs.get(job)  # one look: an old ended job may be forgotten meanwhile
        if found is None:
            raise HTTPException(404, "no such job (an ended job is forgotten once newer jobs have ended)")
        return found.as_json(job)

    @app.delete("/api/jobs/{job}")
    def cancel_job(job: str):
        """Stop a job at its next step (a generation's batch, a download's batch or zip lines);
        nothing of it stays on disk."""
        found = studio.jobs.get(job)
        if found is None:
            raise HTTPException(404, "no such job")
        found.cancel = True
        return found.as_json(job)

    @app.get("/api/jobs/{job}/download")
    def job_download(job: str):
        """A done download's zip, once: it is removed when sent."""
        done, path = studio.take_download(job)
        return FileResponse(path, media_type="application/zip", filename=path.name,
                            headers={"Cache-Control": "no-store"},
                            background=BackgroundTask(shutil.rmtree, done.folder, ignore_errors=True))

    @app.post("/api/crowds/{name}/download")
    def download_crowd(name: str, body: ExportRequest = ExportRequest()):
        """Start zipping the crowd in the chosen formats (GET /api/jobs/{job} shows its progress)."""
        return {"job": studio.start_download(name, list(body.formats))}

    @app.get("/api/crowds/{name}")
    def crowd_summary(name: str):
        crowd = studio.load(name)
        # How implausible each member is at a glance: its face measurements beyond 2 and 3 SD.
        z = np.abs(face_z_scores(crowd))
        beyond_2, beyond_3 = (z > 2).sum(axis=1).tolist(), (z > 3).sum(axis=1).tolist()
        return {"name": crowd.name, "spec": crowd.spec.as_json(),
                "populations": {pid: asdict(record) for pid, record in crowd.populations.items()},
                "faces": crowd.faces_json(),
                "base_mesh": crowd.base_mesh.name,
                "members": [{"id": mid, "sex": sex, "population": pop,
                             "age_years": float(age) if np.isfinite(age) else None,
                             "beyond_2sd": two, "beyond_3sd": three}
                            for mid, sex, pop, age, two, three in zip(crowd.ids, crowd.sexes, crowd.member_populations,
                                                                      crowd.ages, beyond_2, beyond_3)]}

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
    def member_mesh(name: str, member_id: str, sampled: bool = False):
        """The member's bust (float32 mm); `sampled`: its face as it was drawn, before any edit
        (on its body as it is now). Nothing is saved."""
        crowd = studio.load(name)
        i = crowd.index_of(member_id)
        if sampled:
            # The face reset_member draws again, not a solve from the edited face toward the sampled
            # values: that keeps what no measure fixes where the edits left it (mm off, here).
            crowd = crowd.with_member(i, landmarks=edit.reset_member(crowd, member_id).landmarks[i])
        return mesh_response(bust(crowd, crowd.geometry(i).positions))

    @app.get("/api/crowds/{name}/members/{member_id}/download")
    def member_download(name: str, member_id: str, format: MemberFormat = "glb"):
        """The member's files as the crowd's export writes them (the GLB alone; OBJ and USD
        zipped with their textures and landmark file), the crowd's folder untouched."""
        crowd = studio.load(name)
        i = crowd.index_of(member_id)
        # The rig and morphs the crowd was last exported with, else the export's defaults.
        options = crowd.export_options()
        headers = {"X-Units": "mm" if UNIT_MM[format] == 1.0 else "m", "Cache-Control": "no-store"}
        with tempfile.TemporaryDirectory(dir=studio.work_dir) as folder:
            files = export_member(crowd, i, Path(folder), format, rig=options.get("rig"), morphs=options.get("morphs"))
            if format == "glb":
                [glb] = [f for f in files if f.suffix == ".glb"]
                return Response(glb.read_bytes(), media_type="model/gltf-binary", headers={
                    **headers, "Content-Disposition": f'attachment; filename="{name}-{member_id}.glb"'})
            buffer = io.BytesIO()
            with zipfile.ZipFile(buffer, "w") as archive:
                for file in files:  # as they lie in the crowd's folder, so the landmark file's paths hold
                    add_to_zip(archive, file, file.relative_to(folder).as_posix())
        return Response(buffer.getvalue(), media_type="application/zip", headers={
            **headers, "Content-Disposition": f'attachment; filename="{name}-{member_id}-{format}.zip"'})

    @app.get("/api/crowds/{name}/overview")
    def overview(name: str, measure: str):
        """One measure across the crowd (crowd_overview): values in the measure's unit."""
        # JSONResponse at once: FastAPI's generic encoder would take longer than the numbers for thousands.
        return JSONResponse(crowd_overview(studio.load(name), measure))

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
        with studio.writing(name):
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
    def gallery(name: str, request: Request, lod: GalleryLevel | None = None):
        """The crowd's gallery; rebuilt (a derived file, never the crowd's data) when crowd.json is
        newer, as the export writes it. Revalidated on every visit (ETag): 304 while unchanged.
        At another level of detail `lod` than the crowd's own, the same gallery with coarser
        busts, kept in the studio's own folder (the crowd's file stays as exported): the page
        asks for it in large crowds, whose full-detail busts a software renderer draws in seconds."""
        folder = studio.crowd_dir(name)
        with studio.writing(name):  # one rebuild at a time, never beside an edit
            crowd = studio.load(name)
            level = crowd.exports.gallery_lod if crowd.exports else 0
            own = lod is None or lod == level
            path = folder / GALLERY_FILE if own else studio.work_dir / f"{name}-{GALLERY_FILE}-lod{lod}"
            if not path.exists() or path.stat().st_mtime < (folder / CROWD_FILE).stat().st_mtime:
                rebuild_gallery(crowd, path, level if own else lod)
            # The file is sent after the lock is let go: a hard link made under it keeps these
            # bytes, whatever rebuild renames a new gallery into place meanwhile (where the
            # crowd's folder is on another file system than the studio's, the file itself).
            served = studio.work_dir / f"sending-{uuid.uuid4().hex[:12]}.glb"
            try:
                os.link(path, served)
            except OSError:  # another file system (a crowd folder linked elsewhere): a copy, made under the lock
                shutil.copyfile(path, served)
        done = BackgroundTask(served.unlink, missing_ok=True) if served != path else None
        response = FileResponse(served, media_type="model/gltf-binary", stat_result=served.stat(),
                                headers={"Cache-Control": "no-cache"}, background=done)
        # The ETag alone decides: Last-Modified counts whole seconds, and a gallery rebuilt
        # after an edit in the same second would pass If-Modified-Since.
        offered = [tag.strip().removeprefix("W/") for tag in request.headers.get("if-none-match", "").split(",")]
        if response.headers["etag"] in offered:
            if done:
                served.unlink(missing_ok=True)
            return NotModifiedResponse(response.headers)
        return response

    def rebuild_gallery(crowd: Crowd, path: Path, level: int) -> None:
        """The gallery export_meshes writes (clustered as the crowd was last exported) at level
        of detail `level`, staged beside `path` and renamed over it: a crowd folder that is a
        link to another file system than the studio's cannot take a rename from the studio's
        own folder (EXDEV)."""
        options = {**crowd.export_options(), "gallery_lod": level}
        prefix, suffix = GALLERY_STAGING
        with tempfile.TemporaryDirectory(dir=path.parent, prefix=prefix, suffix=suffix) as staging:
            export_meshes(crowd, Path(staging), formats=[], gallery=True, contact_sheet=False, **options)
            (Path(staging) / GALLERY_FILE).replace(path)

    @app.post("/api/crowds/{name}/export")
    def export(name: str, body: ExportRequest = ExportRequest()):
        """Every member in the chosen formats, with the crowd's own solver, region and base mesh."""
        with studio.writing(name):
            crowd = studio.load(name)
            # As the crowd was last exported (rig, morphs, levels), else the defaults.
            options = crowd.export_options()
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
