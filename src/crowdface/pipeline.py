"""The whole job, in pipeline order: request -> members' measurements (anthropometry) ->
landmarks and meshes (geometry) -> files (exchange). The CLI and the studio call these.
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from crowdface.anthropometry.body import BODY_IDS, body_norms, draw_bodies
from crowdface.anthropometry.measurements import load_measurement_set
from crowdface.anthropometry.populations import load_populations
from crowdface.anthropometry.sampling import CrowdSampler
from crowdface import __version__
from crowdface.crowd import (CONTACT_SHEET_FILE, CROWD_FILE, LINEUP_FILE, GALLERY_FILE, GALLERY_LANDMARK_FILE, MESH_DIR,
                             STAGING_PREFIX, SWAP_MANIFEST, BaseMeshRef, recover_interrupted_runs_one, swap_in, Crowd, CrowdSpec, ExportedFiles, ExportRecord, FaceSettings,
                             PopulationRecord, check_output_dir, group_key, member_id, norm_tables, stored_array)
from crowdface.errors import CrowdfaceError
from crowdface.geometry.engine import BATCH
from crowdface.atomic import atomic_write_bytes, atomic_write_text, folder_lock
from crowdface.exchange.clusters import GALLERY_CLUSTERS, Clusters, cluster_members
from crowdface.exchange.fbx import blender_python, convert_to_fbx
from crowdface.exchange.gltf import DEFAULT_GALLERY_ENCODING, GALLERY_ENCODINGS, GalleryWriter, bust_centre_m, member_glb
from crowdface.exchange.materials import eye_texture_png
from crowdface.exchange.obj import MTL_NAME, eye_texture_name, mtl_text, obj_text
from crowdface.exchange.render import render_contact_sheet, render_lineup
from crowdface.exchange.usd import write_crowd_usd, write_member_usd
from crowdface.exchange.topology import LOD_RATIOS, bust_topology, full_topology, landmark_file_for, lod_topology
from crowdface.geometry.faceshapes import member_shapes
from crowdface.geometry.nuance import draw_nuance
from crowdface.geometry.body import CONTROLS
from crowdface.geometry.morphs import measure_morphs
from crowdface.geometry.skeleton import RIG_NAMES, load_skeleton
from crowdface.numerics import numeric_build, one_blas_thread, undo_dask_malloc_trim, use_one_blas_thread
from crowdface.progress import Progress, Step, quiet

FORMATS = ("obj", "glb", "usd", "fbx")
DEFAULT_FORMATS = ("obj", "glb")
# Formats that carry the rig and morph targets (FBX is converted from the GLB, by Blender).
RIGGED_FORMATS = ("glb", "usd", "fbx")
CONTACT_SHEET_MEMBERS = 16  # a 4 x 4 sheet: enough faces to judge variety at a glance
LINEUP_MEMBERS = 12  # two rows of six full bodies: builds and heights side by side
# mm per file unit: OBJ in millimetres; glTF, USD (metersPerUnit 1) and FBX in metres
UNIT_MM = {"obj": 1.0, "glb": 1000.0, "usd": 1000.0, "fbx": 1000.0}
USD_CROWD_FILE = "crowd.usda"
# Member GLBs carry MakeHuman's game-engine rig by default: 53 bones named as Unreal's
# mannequin names them (pelvis, spine_01, upperarm_l, calf_l), light enough for a crowd, with
# crowdface's jaw and eyes (geometry.skeleton.FACE_JOINTS); `default` (163 bones) adds fingers,
# face muscles and tongue.
DEFAULT_RIG = "game_engine"
# Morph target groups of member GLBs: ARKit's 52 face shapes (on by default on MakeHuman's
# mesh: what face capture drives) and one morph per measurement (opt-in: 74 more targets,
# about 0.7 s and 5 MB more per member).
MORPH_GROUPS = ("arkit", "measures")
DEFAULT_MORPHS = ("arkit",)



@one_blas_thread  # the thesis solver's landmarks came out otherwise on two BLAS threads
def sample_crowd(spec: CrowdSpec, faces: FaceSettings = FaceSettings(),
                 base_mesh: BaseMeshRef = BaseMeshRef(), progress: Progress = quiet,
                 shape_bodies: bool = True) -> Crowd:
    """Every member's sex, population and face (mm): a landmark configuration and its
    measurements. The gaussian sampler draws configurations, so what a member requests is what
    its face measures; the thesis sampler draws numbers, which the solver turns into a face.
    Bodies are drawn too; without `shape_bodies` their target weights are left for the
    export's batches to solve (NaN until then: `generate_crowd` does so, in parallel and
    resumably), since the solve is most of a member's time."""
    pops = load_populations()
    spec.palette.check_populations(pops)
    mset = load_measurement_set()
    base_values = base_mesh.values(mset)
    engine = base_mesh.engine()
    sampler = CrowdSampler(spec.size, spec.female_percent, spec.mix, spec.seed, spec.sampler, base_values, pops,
                           spec.truncate_sd, structure=engine.landmark_structure if spec.sampler == "gaussian" else None,
                           asymmetry=spec.asymmetry, ages=spec.ages, randomize_faces=spec.randomize_faces)
    draws = sampler.members()
    groups = [(d.population, d.sex) for d in draws]
    norms = norm_tables(groups, base_values, mset, pops)
    for p, s in set(groups):  # each group's change with age, as its model makes it
        model = sampler.model(p, s)
        norms[group_key(p, s)] = norms[group_key(p, s)].with_ages(model.age_response, model.reference_age)
    sampled = np.array([d.values for d in draws]).reshape(len(draws), len(mset.ids))
    if spec.sampler == "gaussian":
        landmarks = np.array([d.landmarks for d in draws])
    else:
        landmarks = np.zeros((len(draws), len(mset.landmark_ids), 3))
        for key, table in norms.items():
            rows = np.array([i for i, (p, s) in enumerate(groups) if group_key(p, s) == key])
            landmarks[rows] = engine.solve(sampled[rows], table.weights, faces.solver, table.mset)
    sampled = stored_array(sampled)
    crowd = Crowd(spec=spec, faces=faces, base_mesh=base_mesh, measurement_ids=tuple(mset.ids),
                  base_values=base_values, populations={pid: PopulationRecord.of(pops[pid]) for pid in spec.mix},
                  norms=norms,
                  ids=tuple(member_id(d.index, spec.size) for d in draws), sexes=tuple(d.sex for d in draws),
                  member_populations=tuple(d.population for d in draws), rerolls=np.zeros(len(draws), int),
                  landmarks=stored_array(landmarks), sampled=sampled, requested=sampled,
                  achieved=np.full(sampled.shape, np.nan), ages=np.array([d.age for d in draws]))
    return with_bodies(crowd, pops, progress, shape_bodies) if base_mesh.default else crowd


def with_bodies(crowd: Crowd, pops, progress: Progress = quiet, shape: bool = True) -> Crowd:
    """Every member's body: its measures drawn given its head (anthropometry.body), its nuance
    (geometry.nuance), then (with `shape`) the MakeHuman target weights that shape the mesh
    to them (geometry.body), faces on top."""
    norms = {group_key(p, s): body_norms(pops[p], s, crowd.measurement_ids, pops) for p, s in sorted(set(crowd.groups))}
    requested = np.zeros((len(crowd), len(BODY_IDS)))
    for key, table in norms.items():
        rows = np.array([i for i, g in enumerate(crowd.groups) if group_key(*g) == key])
        head = crowd.norms[key]
        requested[rows] = draw_bodies(table, crowd.sampled[rows], head.means_at(crowd.ages[rows]), head.sd,
                                      crowd.measurement_ids, crowd.spec.seed, rows, crowd.rerolls[rows],
                                      crowd.spec.truncate_sd, crowd.ages[rows])
    nuance = draw_nuance(crowd.spec.seed, range(len(crowd)), crowd.rerolls, crowd.spec.nuance)
    crowd = replace(crowd, body_norms=norms, body_requested=stored_array(requested), nuance=stored_array(nuance),
                    body_controls=np.full((len(crowd), len(CONTROLS)), np.nan))
    if not shape:
        return crowd
    done, started = 0, time.perf_counter()

    def solved(count: int) -> None:
        nonlocal done
        done += count
        progress(Step("sampling", done, len(crowd), f"bodies {done}/{len(crowd)} shaped "
                                                  f"({(time.perf_counter() - started) / done * 1000:.0f} ms per member)"))

    controls = crowd.solve_bodies(np.arange(len(crowd)), crowd.body_requested, progress=solved)
    return replace(crowd, body_controls=stored_array(controls))


def resolve_rig(base_mesh: BaseMeshRef, rig: str | None) -> str:
    """The rig member GLBs carry: `rig` as asked (checked), or by default MakeHuman's
    game-engine rig on MakeHuman's mesh and none on a custom mesh (whose OBJ has no joint
    helpers to place a rig by)."""
    if rig is None:
        return DEFAULT_RIG if base_mesh.default else "none"
    if rig != "none" and rig not in RIG_NAMES:
        raise CrowdfaceError(f"--rig: unknown rig '{rig}' (use {', '.join(RIG_NAMES)} or none)")
    if rig != "none" and not base_mesh.default:
        raise CrowdfaceError(f"--rig {rig}: MakeHuman's rigs fit MakeHuman's base mesh only; use --rig none "
                             "with a custom base mesh")
    return rig


def resolve_morphs(base_mesh: BaseMeshRef, morphs: list[str] | None) -> tuple[str, ...]:
    """The morph groups member GLBs carry: `morphs` as asked (checked; "none" or [] for none),
    or by default ARKit's shapes on MakeHuman's mesh and none on a custom mesh."""
    if morphs is None:
        return DEFAULT_MORPHS if base_mesh.default else ()
    groups = tuple(dict.fromkeys(m for m in morphs if m != "none"))
    unknown = [m for m in groups if m not in MORPH_GROUPS]
    if unknown:
        raise CrowdfaceError(f"--morphs: unknown group(s) {', '.join(unknown)} (use {', '.join(MORPH_GROUPS)} or none)")
    if "arkit" in groups and not base_mesh.default:
        raise CrowdfaceError("--morphs arkit: the ARKit face shapes are modelled on MakeHuman's base mesh; "
                             "use --morphs measures or none with a custom base mesh")
    return groups


def check_export_options(gallery_encoding: str, lods: int, gallery_lod: int, gallery_clusters: int | None = None) -> None:
    if gallery_encoding not in GALLERY_ENCODINGS:
        raise CrowdfaceError(f"--gallery-encoding must be {' or '.join(GALLERY_ENCODINGS)}, got {gallery_encoding!r}")
    if not (isinstance(lods, int) and 1 <= lods <= len(LOD_RATIOS)):
        raise CrowdfaceError(f"--lods must be 1 to {len(LOD_RATIOS)} (levels of {', '.join(f'{r:.0%}' for r in LOD_RATIOS)} "
                             f"of the triangles), got {lods}")
    if not (isinstance(gallery_lod, int) and 0 <= gallery_lod < len(LOD_RATIOS)):
        raise CrowdfaceError(f"--gallery-lod must be 0 to {len(LOD_RATIOS) - 1}, got {gallery_lod}")
    if gallery_clusters is not None and not (isinstance(gallery_clusters, int) and gallery_clusters >= 0):
        raise CrowdfaceError(f"--gallery-clusters must be a whole number of busts, 0 for one per member, "
                             f"got {gallery_clusters}")


def gallery_clusters_for(crowd: Crowd, looks, count: int | None) -> Clusters | None:
    """The gallery's clusters (exchange.clusters): `count` shared busts, by default
    GALLERY_CLUSTERS past that many members; None (one bust per member) for 0 or a crowd no
    larger than `count`."""
    count = GALLERY_CLUSTERS if count is None else count
    if count == 0 or len(crowd) <= count:
        return None
    return cluster_members(crowd.landmarks, crowd.sexes, [look.skin for look in looks], count, crowd.spec.seed)


def check_parallel_options(workers: int, scheduler: str | None) -> None:
    if not (isinstance(workers, int) and 1 <= workers <= MAX_WORKERS):
        raise CrowdfaceError(f"--workers must be 1 to {MAX_WORKERS} processes, got {workers}")
    if scheduler is None:
        return
    if workers != 1:
        raise CrowdfaceError("--workers and --scheduler: a cluster's workers are its own; give one or the other")
    if importlib.util.find_spec("distributed") is None:
        raise CrowdfaceError("--scheduler sends batches to a Dask cluster: pip install 'crowdface[cluster]' "
                             "(dask.distributed)")


def member_morphs(crowd: Crowd, i: int, positions_mm: np.ndarray, groups: tuple[str, ...]) -> list:
    """Member i's morph targets of the chosen groups, in MORPH_GROUPS order."""
    shapes = []
    if "arkit" in groups:
        shapes += member_shapes(crowd.engine, positions_mm)
    if "measures" in groups:
        shapes += measure_morphs(crowd, i, positions_mm)
    return shapes


# More worker processes than this is a typo, not a machine (the batches are BATCH members).
MAX_WORKERS = 256
# A scheduler that does not answer in this long is not there (Dask's own default is 30 s).
CLUSTER_CONNECT_S = 10


@dataclass(frozen=True)
class WrittenBatch:
    """What one batch of members left: their measured values, their files, their busts."""

    start: int
    achieved: np.ndarray  # (B, M) mm, re-measured on the meshes (NaN when only shaping bodies)
    body_achieved: np.ndarray  # (B, body measures) mm (weight kg), re-measured on the meshes; (B, 0) without bodies
    written: list[Path]
    # For the gallery, (id, bust positions float32 mm, None), or (id, None, its centre m) for a
    # member whose bust a clustered gallery does not store (MemberWriter.stored_busts).
    busts: list[tuple[str, np.ndarray | None, np.ndarray | None]]
    sheet: list[tuple[str, np.ndarray]]  # (label, positions) of the first CONTACT_SHEET_MEMBERS
    lineup: list[tuple[str, np.ndarray]]  # (label, positions) of the first LINEUP_MEMBERS, full bodies
    body_controls: np.ndarray  # (B, C) the target weights the bodies were shaped with; (B, 0) without bodies


@dataclass(frozen=True)
class MemberWriter:
    """Everything a batch of members needs to be deformed and written, built once per export:
    each batch depends on the crowd and its member indices alone, so batches run in any
    order, on any number of processes, and write the same bytes."""

    crowd: Crowd
    formats: tuple[str, ...]
    topology: object  # exchange.topology.Topology of the exported region
    levels: tuple  # its levels of detail (GLB)
    bust: object  # the gallery's region
    skeleton: object
    morphs: tuple[str, ...]
    looks: tuple
    globe_radius_mm: float
    mesh_dir: Path
    gallery: bool
    contact_sheet: bool
    rig: str = "none"  # the skeleton's name (resolve_rig); "none" where the formats carry no rig
    # The members whose busts the gallery stores (a clustered gallery's representatives); the
    # others send only their bust's centre (a thousandth of the bytes). None: every member's.
    stored_busts: frozenset[int] | None = None

    @classmethod
    def shaping_only(cls, crowd: Crowd) -> "MemberWriter":
        """A writer that only solves the members' bodies (`generate --no-meshes`)."""
        return cls(crowd, (), None, (), None, None, (), (), 0.0, Path(), False, False)

    @classmethod
    def for_export(cls, crowd: Crowd, out_dir: Path, formats: list[str], *, rig: str | None = None,
                   morphs: list[str] | None = None, lods: int = len(LOD_RATIOS), gallery: bool = False,
                   contact_sheet: bool = False, absolute: bool = False) -> "MemberWriter":
        """The writer of `formats` (FBX is export_meshes's: converted from the GLB) into out_dir/meshes,
        with the crowd's own region and base mesh, `rig` and `morphs` resolved (resolve_rig,
        resolve_morphs) and `lods` levels of detail: export_meshes's, and a one-member
        download's, so both write a member's files alike. `absolute`: the folder's absolute
        path, for a cluster's workers, which run elsewhere."""
        engine = crowd.engine
        rig = resolve_rig(crowd.base_mesh, rig)
        rigged = any(f in formats for f in RIGGED_FORMATS)
        morphs = resolve_morphs(crowd.base_mesh, morphs) if rigged else ()
        skeleton = load_skeleton(engine, rig) if rig != "none" and rigged else None
        bust = bust_topology(engine)
        topology = bust if crowd.faces.head_only else full_topology(engine)
        levels = [lod_topology(engine, crowd.faces.head_only, level) for level in range(lods)] if "glb" in formats else []
        looks = tuple(crowd.look(i) for i in range(len(crowd)))
        return cls(crowd, tuple(formats), topology, tuple(levels), bust, skeleton, tuple(morphs), looks,
                   engine.globe_radius_mm, (Path(out_dir).resolve() if absolute else Path(out_dir)) / MESH_DIR,
                   gallery, contact_sheet, rig if rigged else "none")

    def write_shared_files(self, looks) -> dict[str, ExportedFiles]:
        """What the members' files need beside them in the mesh folder: the MTL of `looks`
        (OBJ), their eye textures (OBJ and USD name them) and each format's landmark file (FBX
        has none: Blender's importer orders the vertices its own way); the landmark files'
        records for crowd.json's exports."""
        engine = self.crowd.engine
        if "obj" in self.formats:
            atomic_write_text(self.mesh_dir / MTL_NAME, mtl_text(self.topology, looks))
        if ("obj" in self.formats or "usd" in self.formats) and "eye" in engine.base.part_names:
            for look in {look.iris: look for look in looks}.values():
                atomic_write_bytes(self.mesh_dir / eye_texture_name(look), eye_texture_png(look.iris,
                                                                                          self.globe_radius_mm))
        files = {}
        for fmt in ("obj", "glb", "usd"):
            if fmt in self.formats:
                name = f"landmarks_{fmt}.json"
                extension = {"usd": "usdc"}.get(fmt, fmt)
                doc = landmark_file_for(engine.base, self.topology, UNIT_MM[fmt], f"{MESH_DIR}/<member>.{extension}",
                                        gltf=fmt == "glb")
                atomic_write_text(self.mesh_dir / name, json.dumps(doc, indent=1) + "\n")
                files[fmt] = ExportedFiles("millimetres" if fmt == "obj" else "metres", UNIT_MM[fmt],
                                           f"{MESH_DIR}/{name}", -engine.ground_mm)
        return files

    def prepare(self) -> None:
        """Build here what every batch reads (the body targets and their Jacobians), so that
        forked workers inherit it instead of each building its own."""
        if self.crowd.has_bodies:
            self.crowd.body.prepare(set(self.crowd.sexes))

    def batches(self) -> list[tuple[int, int]]:
        return [(start, min(start + BATCH, len(self.crowd))) for start in range(0, len(self.crowd), BATCH)]

    def run(self, workers: int, scheduler: str | None = None, done: dict[int, np.ndarray] | None = None):
        """Each batch's WrittenBatch, in member order: here, on `workers` local processes, or
        on the Dask cluster whose scheduler is at `scheduler` (its workers must see this
        crowd's folder at the same path: a shared file system). Batches in `done` (first
        member -> its bodies' target weights) already wrote their files in a run that was
        killed: they are only deformed and measured again, here (about a millisecond a member)."""
        done = done or {}
        self.prepare()
        todo = [b for b in self.batches() if b[0] not in done]
        fresh = iter(self._write_all(todo, workers, scheduler))
        for start, stop in self.batches():
            yield self.write(start, stop, files=False, controls=done[start]) if start in done else next(fresh)

    def _write_all(self, batches: list[tuple[int, int]], workers: int, scheduler: str | None):
        if scheduler:
            yield from self._run_on_cluster(scheduler, batches)
            return
        if workers == 1 or len(batches) <= 1:
            for start, stop in batches:
                yield self.write(start, stop)
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # fork on Linux: the workers inherit the engine, rig and topologies already built here
        # (macOS's system libraries are not fork-safe: spawn there).
        context = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_adopt_writer,
                                 initargs=(self, os.getpid())) as pool:
            yield from pool.map(_write_in_worker, batches)

    def _run_on_cluster(self, scheduler: str, batches: list[tuple[int, int]]):
        try:
            from distributed import Client
        except ImportError:
            raise CrowdfaceError("--scheduler sends batches to a Dask cluster: pip install 'crowdface[cluster]' "
                                 "(dask.distributed)") from None
        try:
            client = Client(scheduler, timeout=CLUSTER_CONNECT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise CrowdfaceError(f"--scheduler: no Dask scheduler answers at {scheduler} ({exc})") from None
        with client:
            here = numeric_build()
            _check_cluster_numerics(client.run(numeric_build), here)
            # The writer goes to every worker once; each task then names only its batch.
            [remote] = client.scatter([self], broadcast=True)
            futures = client.map(_write_batch, [remote] * len(batches), batches, [here] * len(batches), pure=False)
            for future in futures:
                yield future.result()

    # One BLAS thread wherever a batch runs, as in the workers (_adopt_writer): OpenBLAS 0.3.31
    # (numpy 2.4) on an AMD EPYC rounded a 7-member batch's deformation otherwise with two
    # threads than with one, so one process and two workers wrote different files.
    @one_blas_thread
    def write(self, start: int, stop: int, files: bool = True, controls: np.ndarray | None = None) -> WrittenBatch:
        """Shape the bodies of members start..stop-1 (unless their target weights, `controls`
        or the crowd's, are known), deform and measure them and (with `files`) write their files."""
        crowd, engine = self.crowd, self.crowd.engine
        rows = np.arange(start, stop)
        controls = self._controls(rows) if controls is None else controls
        if self.topology is None:
            return WrittenBatch(start, np.full((len(rows), len(crowd.measurement_ids)), np.nan),
                                np.full(crowd.body_requested[rows].shape, np.nan), [], [], [], [], controls)
        bodies, heads = self._deformed(start, stop, controls)
        achieved = crowd.measure(engine.landmarks_on(bodies), rows)
        body_achieved = crowd.measure_bodies(bodies)
        # Head-only files, like the gallery's busts, keep the head where the face put it.
        positions = heads if crowd.faces.head_only else bodies
        written, busts, sheet, lineup = [], [], [], []
        for k, pos in enumerate(positions):
            i = start + k
            member = crowd.member(i)
            written += self.write_member(i, pos, files)
            if self.gallery:  # only the bust, in float32, for the gallery writer
                bust = heads[k][self.bust.vertices].astype(np.float32)
                busts.append((member.id, bust, None) if self.stored_busts is None or i in self.stored_busts
                             else (member.id, None, bust_centre_m(bust, crowd.engine.ground_mm)))
            if self.contact_sheet and i < CONTACT_SHEET_MEMBERS:
                age = f"  {member.age:.0f} y" if np.isfinite(member.age) else ""
                sheet.append((f"{member.id}  {member.sex[0].upper()}{age}  {member.population}", heads[k]))
            if self.contact_sheet and crowd.has_bodies and not crowd.faces.head_only and i < LINEUP_MEMBERS:
                stature, weight = member.body_requested[:2]
                age = f"{member.age:.0f} y, " if np.isfinite(member.age) else ""
                lineup.append((f"{member.id} {member.sex[0].upper()} {member.population}\n"
                               f"{age}{stature:.0f} mm, {weight:.1f} kg", bodies[k]))
        return WrittenBatch(start, achieved, body_achieved, written, busts, sheet, lineup, controls)

    def write_member(self, i: int, positions_mm: np.ndarray, files: bool = True) -> list[Path]:
        """Member i's files of the writer's formats for its mesh `positions_mm` (written with
        `files`; named either way)."""
        crowd, ground_mm = self.crowd, self.crowd.engine.ground_mm
        member_id, look = crowd.ids[i], self.looks[i]
        written = []
        if "obj" in self.formats:
            path = self.mesh_dir / f"{member_id}.obj"
            if files:
                atomic_write_text(path, obj_text(self.topology, positions_mm, member_id, ground_mm, look))
            written.append(path)
        rigged = any(f in self.formats for f in RIGGED_FORMATS)
        shapes = member_morphs(crowd, i, positions_mm, self.morphs) if rigged and files else []
        if "usd" in self.formats:
            path = self.mesh_dir / f"{member_id}.usdc"
            if files:
                write_member_usd(path, self.topology, positions_mm, member_id, ground_mm, self.skeleton, shapes,
                                 look, eye_texture_name(look))
            written.append(path)
        if "glb" in self.formats:
            for level, lod in enumerate(self.levels):
                path = self.mesh_dir / (f"{member_id}.glb" if level == 0 else f"{member_id}_lod{level}.glb")
                if files:
                    atomic_write_bytes(path, member_glb(lod, positions_mm, member_id, ground_mm, self.skeleton,
                                                        shapes, look, globe_radius_mm=self.globe_radius_mm))
                written.append(path)
        return written

    @one_blas_thread
    def exported_positions(self, i: int) -> np.ndarray:
        """Member i's mesh (V, 3) mm deformed in its export batch, as write() makes it: numpy's
        batched products round by the batch's size, so a member deformed alone would differ
        from its exported file in the last bits."""
        start = i - i % BATCH
        stop = min(start + BATCH, len(self.crowd))
        bodies, heads = self._deformed(start, stop, self._controls(np.arange(start, stop)))
        return (heads if self.crowd.faces.head_only else bodies)[i - start]

    def _controls(self, rows: np.ndarray) -> np.ndarray:
        """The body target weights of members `rows`: the crowd's, or solved where it has none yet."""
        crowd = self.crowd
        controls = crowd.body_controls[rows]
        if not np.isfinite(controls).all():  # rounded as crowd.json keeps them, before any mesh is made
            controls = stored_array(crowd.solve_bodies(rows, crowd.body_requested[rows]))
        return controls

    def _deformed(self, start: int, stop: int, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Members start..stop-1's meshes on their bodies and in the head frame (N, V, 3) mm."""
        crowd = self.crowd
        bodies = crowd.meshes(start, stop, controls=controls if crowd.has_bodies else None)
        return bodies, crowd.head_frame(bodies, start)


_WORKER_WRITER: MemberWriter | None = None


def _adopt_writer(writer: MemberWriter, parent: int) -> None:
    """A worker's start: it dies with its parent (a parent killed with -9 would otherwise leave
    workers running, holding the crowd folder's lock through their inherited descriptor, and
    the next run would wait on it for ever), then takes the writer."""
    global _WORKER_WRITER
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        PR_SET_PDEATHSIG = 1  # linux/prctl.h
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)
    # The workers share the machine's cores: one BLAS thread each (a forked numpy keeps its
    # parent's thread count). Dask's workers get theirs from its nanny (OMP_NUM_THREADS=1).
    use_one_blas_thread()
    _WORKER_WRITER = writer


def _write_in_worker(batch: tuple[int, int]) -> WrittenBatch:
    return _WORKER_WRITER.write(*batch)


def _check_cluster_numerics(workers: dict[str, str], here: str) -> None:
    """Refuse a cluster whose workers compute otherwise than this process (`here`, its
    numeric_build): another numpy, its SIMD loops or OpenBLAS's kernels for another CPU round
    the body solve's products otherwise, and a member's body can then take another path (with
    Sandybridge kernels in place of Haswell ones, 12 of 300 members' target weights differed,
    by up to 0.79)."""
    if not workers:
        raise CrowdfaceError("--scheduler: the cluster has no workers yet; start them, then run again")
    other = {address: build for address, build in workers.items() if build != here}
    if other:
        listed = "; ".join(f"{address}: {build}" for address, build in sorted(other.items())[:3])
        raise CrowdfaceError(f"--scheduler: {len(other)} of the cluster's {len(workers)} workers compute with other "
                             f"numerics than this process ({here}; {listed}), so their members would not be a single "
                             "process's, bit for bit. Install the same numpy everywhere, set OPENBLAS_CORETYPE to one "
                             "kernel every CPU runs (Haswell on x86-64 with AVX2) and NPY_DISABLE_CPU_FEATURES to the "
                             "SIMD targets some CPUs lack, for the workers and here.")


def _write_batch(writer: MemberWriter, batch: tuple[int, int], numerics: str) -> WrittenBatch:
    """A batch on a Dask worker, which must compute as the calling process does (`numerics`:
    its numeric_build); a worker that joined after the cluster's check is checked here."""
    undo_dask_malloc_trim()
    _check_cluster_numerics({"this worker": numeric_build()}, numerics)
    return writer.write(*batch)


def export_meshes(crowd: Crowd, out_dir: Path, *, formats: list[str], gallery: bool = True,
                  contact_sheet: bool = True, progress: Progress = quiet, rig: str | None = None,
                  morphs: list[str] | None = None, gallery_encoding: str = DEFAULT_GALLERY_ENCODING,
                  lods: int = len(LOD_RATIOS), gallery_lod: int = 0, gallery_clusters: int | None = None,
                  workers: int = 1, scheduler: str | None = None,
                  batch_log: "BatchLog | None" = None) -> tuple[Crowd, list[Path]]:
    """Solve, deform, re-measure and write every member, on `workers` processes (the files are
    the same, byte for byte, whatever their number) or on a Dask cluster (`scheduler`); the crowd with its achieved values
    and a record of the files comes back (nothing is saved to crowd.json here). Member GLBs
    are skinned to `rig` (see resolve_rig) and carry the `morphs` groups (resolve_morphs), at
    `lods` levels of detail (LOD_RATIOS: <id>.glb is the full mesh, <id>_lod<k>.glb the others);
    the gallery's busts are level `gallery_lod`, shared by clusters of similar members past
    `gallery_clusters` members (gallery_clusters_for)."""
    out_dir = Path(out_dir)
    formats = list(dict.fromkeys(formats))
    started = time.perf_counter()
    engine = crowd.engine
    if "fbx" in formats:
        blender = blender_python()  # refused before anything is written when Blender is missing
        formats = list(dict.fromkeys([*formats, "glb"]))  # FBX is converted from the GLB
    check_export_options(gallery_encoding, lods, gallery_lod, gallery_clusters)
    check_parallel_options(workers, scheduler)
    writer = MemberWriter.for_export(crowd, out_dir, formats, rig=rig, morphs=morphs,
                                     lods=lods, gallery=gallery, contact_sheet=contact_sheet,
                                     absolute=scheduler is not None)
    n = len(crowd)
    progress(Step("rig", n, n, f"base mesh and rig ready in {time.perf_counter() - started:.2f} s"))
    mesh_dir, looks, globe = writer.mesh_dir, writer.looks, writer.globe_radius_mm
    clusters = gallery_clusters_for(crowd, looks, gallery_clusters) if gallery else None
    if clusters is not None:
        writer = replace(writer, stored_busts=frozenset(int(r) for r in clusters.representatives))
    written: list[Path] = []
    # The gallery is written as its busts come (its vertex data spilled to disk): memory stays
    # bounded by a batch whatever the crowd's size.
    out_dir.mkdir(parents=True, exist_ok=True)
    gallery_writer = GalleryWriter(lod_topology(engine, True, gallery_lod), n, engine.ground_mm, looks=looks,
                                   globe_radius_mm=globe, encoding=gallery_encoding, spill_dir=out_dir,
                                   clusters=clusters) if gallery else None
    sheet_members: list[tuple[str, np.ndarray]] = []
    lineup_members: list[tuple[str, np.ndarray]] = []
    achieved = np.zeros(crowd.requested.shape)
    body_achieved = np.zeros(crowd.body_requested.shape)
    body_controls = np.array(crowd.body_controls)
    for batch in _run_batches(writer, workers, scheduler, batch_log, progress):
        rows = np.arange(batch.start, batch.start + len(batch.achieved))
        achieved[rows] = batch.achieved
        body_achieved[rows] = batch.body_achieved
        body_controls[rows] = batch.body_controls
        written += batch.written
        for k, (name, bust, centre) in enumerate(batch.busts):
            gallery_writer.add(name, bust, looks[batch.start + k], centre)
        sheet_members += batch.sheet
        lineup_members += batch.lineup
    crowd = replace(crowd, body_controls=body_controls)
    files = writer.write_shared_files(looks)
    if "usd" in formats:
        path = out_dir / USD_CROWD_FILE
        write_crowd_usd(path, [(member_id, f"./{MESH_DIR}/{member_id}.usdc") for member_id in crowd.ids])
        written.append(path)
    if "fbx" in formats:
        written += convert_to_fbx(blender, [mesh_dir / f"{member_id}.glb" for member_id in crowd.ids], progress)
    if gallery:
        path = out_dir / GALLERY_FILE
        gallery_writer.finish(path)
        written.append(path)
        shared = f" ({len(clusters)} shared: similar members clustered)" if clusters else ""
        progress(Step("gallery", n, n, f"gallery of {n} busts{shared} written ({path.stat().st_size / 2**20:.1f} MB)"))
        doc = landmark_file_for(engine.base, lod_topology(engine, True, gallery_lod), UNIT_MM["glb"],
                                f"{GALLERY_FILE} (each mesh)", gltf=True)
        atomic_write_text(out_dir / GALLERY_LANDMARK_FILE, json.dumps(doc, indent=1) + "\n")
        layout = ("grid of busts" if clusters is None else f"grid of busts, {len(clusters)} shared by clusters of "
                  "similar members (EXT_mesh_gpu_instancing): each member shows its cluster's representative")
        files["gallery"] = ExportedFiles("metres", UNIT_MM["glb"], GALLERY_LANDMARK_FILE, layout=layout,
                                         positions=("quantised (KHR_mesh_quantization): apply each node's scale "
                                                    "and translation before re-measuring" if gallery_encoding ==
                                                    "quantized" else "float32, the floor on y = 0; each node's "
                                                    "translation places the bust in the grid"))
    if contact_sheet and sheet_members:
        path = out_dir / CONTACT_SHEET_FILE
        render_contact_sheet(engine, sheet_members, path)
        written.append(path)
        progress(Step("contact sheet", n, n, f"contact sheet of {len(sheet_members)} faces rendered"))
    if contact_sheet and lineup_members:
        path = out_dir / LINEUP_FILE
        render_lineup(engine, lineup_members, path)
        written.append(path)
        progress(Step("lineup", n, n, f"lineup of {len(lineup_members)} bodies rendered"))
    residual = np.abs(achieved - crowd.requested)
    exports = ExportRecord(tuple(formats), MESH_DIR, files, round(float(residual.mean()), 4),
                           round(float(residual.max()), 4), writer.rig, writer.morphs,
                           gallery_encoding, lods if "glb" in formats else 0, gallery_lod,
                           GALLERY_CLUSTERS if gallery_clusters is None else gallery_clusters)
    progress(Step("meshes", n, n, f"meshes done in {time.perf_counter() - started:.1f} s; |achieved - requested| mean "
                                  f"{residual.mean():.3f} mm, max {residual.max():.2f} mm"))
    return crowd.with_achieved(achieved, exports, body_achieved), written


# One member's download: the formats that are files of their own (FBX needs Blender, per crowd).
MEMBER_FORMATS = ("glb", "obj", "usd")


@one_blas_thread  # as the export's batches: its morph targets' solves too
def export_member(crowd: Crowd, i: int, out_dir: Path, fmt: str, *, rig: str | None = None,
                  morphs: list[str] | None = None) -> list[Path]:
    """Member i's file in `fmt` (MEMBER_FORMATS) into out_dir/meshes, byte for byte as
    export_meshes writes it with the same rig and morphs (a GLB at its full level of detail
    alone), and beside it what it needs (MemberWriter.write_shared_files: the MTL and eye
    texture of its own look, the format's landmark file). Returns the files in that folder."""
    if fmt not in MEMBER_FORMATS:
        raise CrowdfaceError(f"a member is exported as {', '.join(MEMBER_FORMATS)}, not {fmt!r}")
    writer = MemberWriter.for_export(crowd, out_dir, [fmt], rig=rig, morphs=morphs, lods=1)
    writer.write_member(i, writer.exported_positions(i))
    writer.write_shared_files([writer.looks[i]])
    return sorted(writer.mesh_dir.iterdir())


def _run_batches(writer: MemberWriter, workers: int, scheduler: str | None, batch_log: "BatchLog | None",
                 progress: Progress):
    """The writer's batches, each logged as finished (for --resume) and reported as it comes."""
    n, t0 = len(writer.crowd), time.perf_counter()
    what = "bodies shaped" if writer.topology is None else ("members shaped, deformed and written"
                                                            if writer.crowd.has_bodies else "faces deformed and written")
    for batch in writer.run(workers, scheduler, batch_log.done if batch_log else None):
        if batch_log:
            batch_log.finished(batch.start, batch.body_controls)
        done = batch.start + len(batch.achieved)
        progress(Step("faces", done, n, f"{done}/{n} {what} ({(time.perf_counter() - t0) / done * 1000:.1f} ms "
                                        "per member)"))
        yield batch


def shape_bodies(crowd: Crowd, workers: int = 1, scheduler: str | None = None, batch_log: "BatchLog | None" = None,
                 progress: Progress = quiet) -> Crowd:
    """The crowd with every member's body target weights solved (geometry.body), batch by
    batch as the export would, on `workers` processes or a Dask cluster; no files."""
    if crowd.bodies_shaped:
        return crowd
    controls = np.array(crowd.body_controls)
    for batch in _run_batches(MemberWriter.shaping_only(crowd), workers, scheduler, batch_log, progress):
        controls[batch.start:batch.start + len(batch.body_controls)] = batch.body_controls
    return replace(crowd, body_controls=controls)


def save_with_exports(crowd: Crowd, out_dir: Path) -> None:
    """Save the crowd; a gallery written for it (before crowd.json, the source of truth, by
    design) is then marked as current, so the studio does not rebuild it as stale."""
    crowd.save(out_dir)
    gallery = Path(out_dir) / GALLERY_FILE
    if crowd.exports and gallery.exists():
        os.utime(gallery)


def generate_crowd(spec: CrowdSpec, out_dir: Path, *, force: bool = False, meshes: bool = True,
                   formats: list[str] | None = None, solver: str = "joint", gallery: bool = True,
                   contact_sheet: bool = True, head_only: bool = False, mesh_path: Path | None = None,
                   landmark_path: Path | None = None, progress: Progress = quiet,
                   rig: str | None = None, morphs: list[str] | None = None,
                   gallery_encoding: str = DEFAULT_GALLERY_ENCODING, lods: int = len(LOD_RATIOS),
                   gallery_lod: int = 0, gallery_clusters: int | None = None, workers: int = 1,
                   scheduler: str | None = None, resume: bool = False) -> tuple[Crowd, str]:
    """`crowdface generate`: sample, then (with `meshes`) export, then save crowd.json.
    Returns the crowd and a one-line summary."""
    formats = list(DEFAULT_FORMATS) if formats is None else formats
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise CrowdfaceError(f"unknown format(s) {', '.join(unknown)} (use {', '.join(FORMATS)})")
    if "fbx" in formats:
        blender_python()
    out_dir = Path(out_dir)
    check_output_dir(out_dir, force)
    base_mesh = BaseMeshRef(mesh_path, landmark_path)
    rig = resolve_rig(base_mesh, rig)
    morphs = list(resolve_morphs(base_mesh, morphs))
    check_export_options(gallery_encoding, lods, gallery_lod, gallery_clusters)
    check_parallel_options(workers, scheduler)
    started = time.perf_counter()
    # Bodies are shaped in the export's batches: in parallel, and kept by --resume.
    crowd = sample_crowd(spec, FaceSettings(solver, head_only), base_mesh, progress, shape_bodies=False)
    progress(Step("sampling", len(crowd), len(crowd), f"sampled {len(crowd)} members in "
                                                      f"{time.perf_counter() - started:.2f} s"))
    made_folder = not out_dir.exists()
    try:
        return _write_crowd_folder(crowd, out_dir, force, meshes, formats, gallery, contact_sheet, progress, started,
                                   dict(rig=rig, morphs=morphs, gallery_encoding=gallery_encoding, lods=lods,
                                        gallery_lod=gallery_lod, gallery_clusters=gallery_clusters,
                                        workers=workers, scheduler=scheduler, resume=resume))
    except BaseException as exc:
        resumable = isinstance(exc, KeyboardInterrupt) and any(out_dir.glob(f"{STAGING_PREFIX}*/{RESUME_FILE}"))
        if made_folder and not resumable:  # a failed run leaves no trace; a cancelled one, what --resume needs
            shutil.rmtree(out_dir, ignore_errors=True)
        raise


RESUME_FILE = "BATCHES.json"  # in a staging folder: the request and the batches whose files are complete
# Beside it, per finished batch, the target weights its bodies were shaped with (float64
# .npy): a resumed run rebuilds those meshes without solving them again.
BATCH_CONTROLS_DIR = "batch_controls"


class BatchLog:
    """A generation's record of its finished batches, in its staging folder, so that
    `--resume` after a kill writes only the rest (`request`: everything the files depend on;
    `done`: first member -> the batch's body target weights)."""

    def __init__(self, staging: Path, request: dict, done: dict[int, np.ndarray] | None = None):
        self.path, self.request, self.done = staging / RESUME_FILE, request, dict(done or {})
        (staging / BATCH_CONTROLS_DIR).mkdir(exist_ok=True)
        self._save()

    def finished(self, start: int, controls: np.ndarray) -> None:
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(controls, dtype=float))
        atomic_write_bytes(self.path.parent / BATCH_CONTROLS_DIR / f"{start}.npy", buffer.getvalue())
        self.done[start] = controls
        self._save()  # after its weights: a batch logged as done always has them

    def _save(self) -> None:
        atomic_write_text(self.path, json.dumps({"request": self.request, "done": sorted(self.done)}))

    @staticmethod
    def read(staging: Path) -> tuple[dict, dict[int, np.ndarray]]:
        """(request, finished batches) of a staging folder's log; OSError or ValueError if unreadable."""
        doc = json.loads((staging / RESUME_FILE).read_text())
        done = {int(start): np.load(staging / BATCH_CONTROLS_DIR / f"{int(start)}.npy", allow_pickle=False)
                for start in doc.get("done", [])}
        return doc.get("request"), done


def _resumable(out_dir: Path, request: dict) -> tuple[Path, dict[int, np.ndarray]] | None:
    """The staging folder a killed run of the same request left, and its finished batches."""
    for staging in sorted(Path(out_dir).glob(f"{STAGING_PREFIX}*")):
        try:
            found, done = BatchLog.read(staging)
        except (OSError, ValueError):
            continue
        if found == request and (staging / "new").is_dir() and not (staging / SWAP_MANIFEST).exists():
            return staging, done
    return None


def _write_crowd_folder(crowd: Crowd, out_dir: Path, force: bool, meshes: bool, formats: list[str], gallery: bool,
                        contact_sheet: bool, progress: Progress, started: float, options: dict) -> tuple[Crowd, str]:
    resume = options.pop("resume", False)
    # What the files depend on (not how many processes make them): a resumed run must match.
    # The numerics too: a run killed on one machine and resumed on another CPU starts afresh.
    request = {"crowdface": __version__, "numerics": numeric_build(), "spec": crowd.spec.as_json(),
               "faces": crowd.faces_json(),
               "base_mesh": crowd.engine.base.fingerprint,  # the OBJ's and landmark file's contents
               "meshes": meshes, "formats": list(formats), "gallery": gallery, "contact_sheet": contact_sheet,
               **{k: v for k, v in options.items() if k not in ("workers", "scheduler")}}
    with folder_lock(out_dir):
        staging = out_dir / f"{STAGING_PREFIX}{os.getpid()}"
        found = _resumable(out_dir, request) if resume else None
        done: dict[int, np.ndarray] = {}
        if found:
            earlier, done = found
            if earlier != staging:  # a restarted job may get the killed one's process id
                shutil.rmtree(staging, ignore_errors=True)
                earlier.replace(staging)  # ours now, so recovery below keeps it
        else:
            shutil.rmtree(staging, ignore_errors=True)
        for other in out_dir.glob(f"{STAGING_PREFIX}*"):
            if other != staging:
                recover_interrupted_runs_one(other, out_dir)
        check_output_dir(out_dir, force)  # again: another writer may have made a crowd here meanwhile
        # The new crowd is written whole into a hidden staging folder, then swapped in: a run
        # killed before the swap leaves the old crowd as it was (and, with --resume, its finished
        # batches for the next run of the same request), one killed during it is finished by the
        # next writer, and --force leaves nothing of the old crowd.
        written: list[Path] = []
        keep = False
        try:
            (staging / "new").mkdir(parents=True, exist_ok=True)
            log = BatchLog(staging, request, done)
            if meshes:
                crowd, written = export_meshes(crowd, staging / "new", formats=formats, gallery=gallery,
                                               contact_sheet=contact_sheet, progress=progress, batch_log=log,
                                               **options)
            else:
                crowd = shape_bodies(crowd, options["workers"], options["scheduler"], log, progress)
            save_with_exports(crowd, staging / "new")
            # Half files of writers that died (a killed run's, a cluster worker's whose task was
            # retried) are never part of the crowd.
            for leftover in (staging / "new").rglob(".*.tmp*"):
                leftover.unlink(missing_ok=True)
            swap_in(staging, out_dir)
        except KeyboardInterrupt:
            keep = (staging / RESUME_FILE).exists()  # Ctrl-C: --resume can finish it
            raise
        finally:
            if not keep:
                shutil.rmtree(staging, ignore_errors=True)
    extra = f", {len(written)} mesh files" if written else ""
    kept = sum(min(BATCH, len(crowd) - start) for start in done)
    resumed = f", resumed after {kept} members" if done else ""
    return crowd, (f"wrote {out_dir / CROWD_FILE} and measurements.csv ({len(crowd)} members{extra}{resumed}) in "
                   f"{time.perf_counter() - started:.1f} s")
