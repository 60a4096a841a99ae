"""The crowdface command line. Every number it prints or writes is in millimetres unless it says otherwise."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np
import typer

from crowdface.errors import CrowdfaceError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Crowds of unique 3D faces from craniofacial anthropometry (mm; glTF in metres).")
populations_app = typer.Typer(add_completion=False, invoke_without_command=True,
                              help="List the populations, or import a published table.")
app.add_typer(populations_app, name="populations")
member_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Edit one member of a crowd.")
app.add_typer(member_app, name="member")
base_mesh_app = typer.Typer(add_completion=False, no_args_is_help=True,
                            help="Bring your own head: find the landmarks on a base mesh.")
app.add_typer(base_mesh_app, name="base-mesh")


@app.callback()
def _one_blas_thread_throughout() -> None:
    # Every command, the studio's server with all its threads included, computes on one BLAS
    # thread (crowdface.numerics): a crowd's members, an edit's re-solved face, come out the
    # same bits on a 2-core laptop and a 64-core farm node.
    from crowdface.numerics import use_one_blas_thread

    use_one_blas_thread()


def fail(message: str) -> None:
    typer.echo(f"crowdface: error: {message}", err=True)
    raise typer.Exit(code=2)


def guarded(fn):
    """Turn a CrowdfaceError into one clear line and exit code 2."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CrowdfaceError as exc:
            fail(str(exc))
    return wrapper


@populations_app.callback()
@guarded
def populations(ctx: typer.Context,
                as_json: bool = typer.Option(False, "--json", help="Machine-readable list with every norm.")) -> None:
    """Populations: id, label, sexes, age range, sources, sample sizes."""
    if ctx.invoked_subcommand is not None:
        return
    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.anthropometry.populations import complete_norms, load_populations
    from crowdface.geometry.basemesh import base_values

    pops = load_populations()
    if as_json:
        from crowdface.anthropometry.sampling import cached_landmark_model
        from crowdface.geometry.engine import face_engine

        mset = load_measurement_set()
        base = base_values(None, None, mset)
        structure = face_engine().landmark_structure
        out = []
        for pop in pops.values():
            entry = pop.summary()
            for sex in pop.sexes:
                entry[sex] = {mid: n.as_json() for mid, n in complete_norms(pop, sex, base, pops=pops).items()}
                # How the landmark model (default mesh, +/- 3 SD) meets each norm on its fit sample.
                _model, report = cached_landmark_model(pop, sex, base, mset, pops, structure, 3.0)
                entry[f"{sex}_model_fit"] = {
                    "mean_error_sd": dict(zip(mset.ids, np.round(report["mean_error_sd"], 4).tolist())),
                    "sd_ratio": dict(zip(mset.ids, np.round(report["sd_ratio"], 4).tolist())),
                    "correlation_mean_abs_error": (None if not np.isfinite(report["correlation_mae"])
                                                   else round(float(report["correlation_mae"]), 4)),
                    "redrawn_fraction": round(float(report["redrawn_fraction"]), 4)}
            out.append(entry)
        typer.echo(json.dumps(out, indent=1))
        return
    for pop in pops.values():
        s = pop.summary()
        sizes = ", ".join(f"{sex} n={n}" for sex, n in s["sample_sizes"].items())
        measured = {sex: len(b.get("stats", {})) for sex, b in pop.sexes.items()}
        typer.echo(f"{pop.id:28s} {pop.label}")
        covers = "; ".join(f"{sex} {lo}-{hi}" for sex, (lo, hi) in s["ages"].items()) or "not recorded"
        typer.echo(f"{'':28s} norms pool ages {pop.age_range}; --ages may ask for {covers}; {sizes}; measured: "
                   + ", ".join(f"{k} {v}" for k, v in measured.items()))
        typer.echo(f"{'':28s} source: {pop.citation[:110]}")


@populations_app.command("import")
@guarded
def populations_import(
        table: Path = typer.Argument(..., help="CSV or TSV with columns group, sex, measure, mean, sd, source (mm)."),
        into: Optional[Path] = typer.Option(None, help="Directory for the population files "
                                                       "(default: ~/.local/share/crowdface/populations)."),
        prefix: str = typer.Option("farkas2005", help="Prefix of the new population ids."),
        replace: bool = typer.Option(False, "--replace", help="Replace installed populations of the same ids.")) -> None:
    """Add populations from a published table shaped like Farkas et al. 2005."""
    from crowdface.anthropometry.populations import import_table, read_population

    for path in import_table(table, into, prefix, replace=replace):
        pop = read_population(path)
        typer.echo(f"imported {pop.id} ({', '.join(pop.sexes)}) -> {path}")


@app.command()
@guarded
def measurements(as_json: bool = typer.Option(False, "--json", help="Machine-readable list.")) -> None:
    """The measurement set: id, name, landmarks, axis, region."""
    from crowdface.anthropometry.measurements import load_measurement_set

    mset = load_measurement_set()
    if as_json:
        typer.echo(json.dumps(mset.as_json(), indent=1))
        return
    for m in mset.measurements:
        typer.echo(f"{m.id:12s} {m.region:7s} {m.axis:3s} {m.a}-{m.b:8s} {m.name}")


@app.command()
@guarded
def generate(
        out_text: str = typer.Option(..., "--out", help="Directory for crowd.json, measurements.csv and meshes."),
        name: Optional[str] = typer.Option(None, help="Crowd name (default: the output directory's name)."),
        size: int = typer.Option(..., help="Number of members."),
        female: float = typer.Option(50.0, help="Share of women, percent (0-100)."),
        mix: str = typer.Option("3dfn-eur=100", help="Population mix, POP=PERCENT,... summing to 100."),
        seed: int = typer.Option(0, help="Random seed; the same seed gives the same crowd."),
        sampler: str = typer.Option("gaussian", help="gaussian (default) or thesis."),
        truncate: float = typer.Option(3.0, help="Gaussian sampler: truncate each measure at +/- this many SD."),
        asymmetry: float = typer.Option(1.0, help="Left/right asymmetry strength, 0 (none) to 1 (the thesis's "
                                                  "+/- 5 % per facial region)."),
        nuance: float = typer.Option(1.0, help="Shape between the landmarks, from MakeHuman's face detail targets "
                                               "(no measurement changes): 0 (none) to 1 (the default)."),
        ages: Optional[str] = typer.Option(None, help="Members' ages in whole years, FROM-TO (e.g. 30-50), drawn as "
                                                      "the records have them; each population must cover them "
                                                      "(`crowdface populations` lists its ages). Default: each "
                                                      "population's own adults."),
        mean_faces: bool = typer.Option(False, "--mean-faces", help="Every member's facial measurements at its "
                                                                    "population's mean for its sex and age (the "
                                                                    "thesis's \"Randomize facial measures: Off\"); "
                                                                    "sexes, populations, ages and bodies are drawn "
                                                                    "as ever."),
        solver: str = typer.Option("joint", help="Landmark solver: joint (default) or thesis."),
        no_meshes: bool = typer.Option(False, "--no-meshes", help="Only crowd.json and measurements.csv."),
        formats: str = typer.Option("obj,glb", help="Mesh formats to write, comma-separated: obj, glb, usd "
                                                    "(<id>.usdc per member and crowd.usda referencing them), fbx "
                                                    "(converted from the GLB by Blender: needs crowdface\\[blender]), or none "
                                                    "(no member files: crowd.json, measurements.csv and the gallery)."),
        rig: Optional[str] = typer.Option(None, help="Skeleton and skin weights in each member's GLB: game_engine "
                                                     "(MakeHuman's 53 bones with a jaw and eyes; the default on MakeHuman's mesh), "
                                                     "default (163 bones: fingers, jaw, eyes), mixamo (52 bones named "
                                                     "as Mixamo names them) or none (the default on a custom base "
                                                     "mesh)."),
        morphs: Optional[str] = typer.Option(None, help="Morph targets in each member's GLB: arkit (the 52 ARKit "
                                                        "face shapes; the default on MakeHuman's mesh), measures (one "
                                                        "per measurement, mm per unit weight in its extras), "
                                                        "arkit,measures, or none."),
        palette: Optional[Path] = typer.Option(None, help="A JSON palette: {\"skin\": [\"#rrggbb\", ...], "
                                                         "\"iris\": [...], \"populations\": {id: {skin, iris}}} "
                                                         "(default: the Monk Skin Tone scale; see the README)."),
        gallery: bool = typer.Option(True, help="Also write gallery.glb with every member on a grid."),
        gallery_encoding: str = typer.Option("plain", help="gallery.glb's vertices: plain (float32, opens "
                                                           "everywhere) or quantized (KHR_mesh_quantization, a "
                                                           "third of the size)."),
        lods: int = typer.Option(3, help="Levels of detail per member GLB, 1-3: <id>.glb (every triangle), "
                                         "<id>_lod1.glb (30 %) and <id>_lod2.glb (10 %), each with the rig and morphs."),
        gallery_lod: int = typer.Option(0, help="The level of detail of gallery.glb's busts, 0-2."),
        gallery_clusters: Optional[int] = typer.Option(
            None, help="Past this many members, gallery.glb shows clusters of similar members, each as one shared "
                       "bust instanced at its members' places (EXT_mesh_gpu_instancing), so it stays the size of "
                       "this many busts; 0: one bust per member whatever the size. Default: 1000."),
        workers: int = typer.Option(1, help="Processes that deform and write the members (the files are the same "
                                            "whatever their number)."),
        scheduler: Optional[str] = typer.Option(None, help="A Dask scheduler's address (tcp://host:8786): its "
                                                           "workers deform and write the members; they must see "
                                                           "--out at the same path. Needs crowdface\\[cluster]."),
        contact_sheet: bool = typer.Option(True, "--contact-sheet/--no-contact-sheet", help="Render contact_sheet.png."),
        head_only: bool = typer.Option(False, "--head-only", help="Export the head alone instead of the full body."),
        base_mesh: Optional[Path] = typer.Option(None, help="A base mesh OBJ (needs --landmarks)."),
        landmarks: Optional[Path] = typer.Option(None, help="The landmark file for --base-mesh."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing crowd in --out."),
        resume: bool = typer.Option(False, "--resume", help="Finish a run of the same command that was killed: "
                                                            "keep its finished batches, write the rest (the files "
                                                            "are those of an uninterrupted run)."),
        progress: str = typer.Option("auto", help="auto (a bar on a terminal, text lines elsewhere), bar, lines, "
                                                  "json (one object per line on stderr, for farm tools) or none."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress at all (the same as --progress none)."),
) -> None:
    """Generate a crowd: sample faces (landmarks and their measurements), deform the base mesh, export."""
    from crowdface.anthropometry.ages import parse_ages
    from crowdface.crowd import CrowdSpec, parse_mix
    from crowdface.pipeline import generate_crowd
    from crowdface.progress import reporter

    if not out_text.strip():
        raise CrowdfaceError("--out needs a folder name (an empty one would write into the current folder)")
    out = Path(out_text)
    fmt = [f.strip().lower() for f in formats.split(",") if f.strip()]
    if not fmt and not no_meshes:
        raise CrowdfaceError("--formats names no format: give obj, glb or both, none (the gallery alone), "
                             "or --no-meshes")
    if "none" in fmt:
        if fmt != ["none"]:
            raise CrowdfaceError(f"--formats none writes no member files: it goes alone, got {formats!r}")
        fmt = []
    if (base_mesh is None) != (landmarks is None):
        raise CrowdfaceError("--base-mesh and --landmarks go together (a mesh OBJ and its landmark file)")
    spec = CrowdSpec(name=name or out.resolve().name, size=size, female_percent=female, mix=parse_mix(mix),
                     seed=seed, sampler=sampler, truncate_sd=truncate, asymmetry=asymmetry, nuance=nuance,
                     palette=read_palette(palette), ages=None if ages is None else parse_ages(ages),
                     randomize_faces=not mean_faces)
    morph_groups = None if morphs is None else [m.strip().lower() for m in morphs.split(",") if m.strip()]
    with reporter("none" if quiet else progress) as show:
        _crowd, summary = generate_crowd(spec, out, force=force, meshes=not no_meshes, formats=fmt, solver=solver,
                                         gallery=gallery, contact_sheet=contact_sheet, head_only=head_only,
                                         mesh_path=base_mesh, landmark_path=landmarks, progress=show, rig=rig,
                                         morphs=morph_groups, gallery_encoding=gallery_encoding, lods=lods,
                                         gallery_lod=gallery_lod, gallery_clusters=gallery_clusters,
                                         workers=workers, scheduler=scheduler, resume=resume)
    if not quiet:
        typer.echo(summary)


@app.command()
@guarded
def report(crowd_dir: Path = typer.Argument(..., help="A crowd directory (with crowd.json).")) -> None:
    """Write CROWD_DIR/report/index.html (+ report.md, report.json, PNG plots)."""
    if not crowd_dir.is_dir():
        raise CrowdfaceError(f"{crowd_dir} is not a crowd folder (give the folder that holds crowd.json)")
    from crowdface.report.pages import write_report

    path = write_report(crowd_dir, progress=lambda msg: typer.echo(msg, err=True))
    typer.echo(f"wrote {path}")


@app.command()
@guarded
def studio(crowd_dir: Path = typer.Argument(Path("crowds"), help="The studio's crowds folder (or one crowd in it)."),
           port: int = typer.Option(8765, help="Port to listen on."),
           host: str = typer.Option("127.0.0.1", help="Address to bind (default: this machine only).")) -> None:
    """Start the crowd studio (web app) and print its URL."""
    from crowdface.crowd import CROWD_FILE
    from crowdface.studio.app import serve

    if not 1 <= port <= 65535:
        raise CrowdfaceError(f"--port must be between 1 and 65535, got {port}")
    root = crowd_dir.parent if (crowd_dir / CROWD_FILE).exists() else crowd_dir
    serve(root, host=host, port=port)


def read_palette(path: Path | None):
    """--palette's file as a Palette (None: the default palette); a bad file names the field."""
    from crowdface.appearance import Palette

    if path is None:
        return Palette()
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CrowdfaceError(f"--palette: cannot read {path}: {exc.strerror}") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CrowdfaceError(f"--palette: {path} is not a JSON file ({exc})") from None
    return Palette.from_json(doc, "--palette")


def read_member_file(path: Path) -> dict:
    """A member file as ImportRequest's fields. JSON: {"measurements_mm": {id: mm}} or
    {"landmarks_mm": {id: [x, y, z]}}. CSV with a header: `id,value_mm` (measurements) or
    `id,x_mm,y_mm,z_mm` (landmarks)."""
    import csv

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CrowdfaceError(f"cannot read {path}: {exc}") from None
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CrowdfaceError(f"{path} is not JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise CrowdfaceError(f"{path}: expected an object with measurements_mm or landmarks_mm")
        return doc
    if path.suffix.lower() != ".csv":
        raise CrowdfaceError(f"{path}: give a .json or a .csv file")
    rows = [row for row in csv.reader(text.splitlines()) if row and any(cell.strip() for cell in row)]
    header = [cell.strip().lower() for cell in rows[0]] if rows else []
    if header == ["id", "value_mm"]:
        kind, width = "measurements_mm", 2
    elif header == ["id", "x_mm", "y_mm", "z_mm"]:
        kind, width = "landmarks_mm", 4
    else:
        raise CrowdfaceError(f"{path}: the first line must be id,value_mm (measurements) or id,x_mm,y_mm,z_mm (landmarks)")
    out: dict = {}
    for number, row in enumerate(rows[1:], start=2):
        if len(row) != width:
            raise CrowdfaceError(f"{path}, line {number}: expected {width} fields, got {len(row)}")
        try:
            numbers = [float(cell) for cell in row[1:]]
        except ValueError:
            raise CrowdfaceError(f"{path}, line {number}: {', '.join(row[1:])} is not a number in mm") from None
        out[row[0].strip()] = numbers[0] if width == 2 else numbers
    return {kind: out}


@member_app.command("import")
@guarded
def member_import(crowd_dir: Path = typer.Argument(..., help="A crowd directory (with crowd.json)."),
                  member: str = typer.Argument(..., help="The member to make, e.g. m0003 (its sex and population stay)."),
                  source: Path = typer.Argument(..., help="Measurements or landmarks (mm), .json or .csv."),
                  align: bool = typer.Option(True, "--align/--no-align",
                                             help="Landmarks in any frame (moved rigidly onto the population's mean "
                                                  "face), or already in the base mesh's frame."),
                  allow_extreme: bool = typer.Option(False, "--allow-extreme",
                                                     help="Keep measurements beyond 4 SD of the norms.")) -> None:
    """Make a member from a person's measured values or a scan's landmarks (mm); the missing
    ones are filled in from the member's population. Meshes already exported are written again."""
    from pydantic import ValidationError

    from crowdface import edit
    from crowdface.atomic import folder_lock
    from crowdface.crowd import CONTACT_SHEET_FILE, CROWD_FILE, GALLERY_FILE, Crowd
    from crowdface.pipeline import export_meshes, save_with_exports
    from crowdface.studio.models import ImportRequest, field_errors

    if not (crowd_dir / CROWD_FILE).is_file():
        raise CrowdfaceError(f"{crowd_dir} is not a crowd folder (give the folder that holds crowd.json)")
    try:
        request = ImportRequest(**{**read_member_file(source), "align": align, "allow_extreme": allow_extreme})
    except (ValidationError, TypeError) as exc:
        errors = field_errors(exc.errors()) if isinstance(exc, ValidationError) else {"file": str(exc)}
        raise CrowdfaceError(f"{source}: " + "; ".join(f"{k}: {v}" for k, v in errors.items())) from None
    with folder_lock(crowd_dir):
        crowd, notes = edit.import_member(Crowd.load(crowd_dir / CROWD_FILE), member, **request.model_dump())
        if crowd.exports:
            crowd, _written = export_meshes(crowd, crowd_dir, formats=list(crowd.exports.formats),
                                            gallery=(crowd_dir / GALLERY_FILE).exists(),
                                            contact_sheet=(crowd_dir / CONTACT_SHEET_FILE).exists(),
                                            **crowd.exports.options())
        save_with_exports(crowd, crowd_dir)
    for note in notes.values():
        typer.echo(f"note: {note}", err=True)
    i = crowd.index_of(member)
    typer.echo(f"{member} ({crowd.sexes[i]}, {crowd.member_populations[i]}) made from {source.name}: "
               f"{len(crowd.measurement_ids)} measurements, requested = achieved within "
               f"{np.abs(crowd.achieved[i] - crowd.requested[i]).max():.4f} mm")


@base_mesh_app.command("prepare")
@guarded
def base_mesh_prepare(
        mesh: Path = typer.Argument(..., help="The head mesh (OBJ), any topology."),
        out: Path = typer.Option(..., "--out", help="The landmark file to write (JSON)."),
        unit: Optional[str] = typer.Option(None, help="The OBJ's unit: mm, cm, dm or m (default: from its size)."),
        up: Optional[str] = typer.Option(None, help="The file's up axis: y, z, -y, ... (with --front; default: "
                                                    "found by the fit)."),
        front: Optional[str] = typer.Option(None, help="The axis out of the face: +z, -z, +x, ... (with --up)."),
        aligned_obj: Optional[Path] = typer.Option(None, "--aligned-obj",
                                                   help="Also write the mesh turned into Y up, Z forward (same "
                                                        "vertices and faces): what --base-mesh needs when the "
                                                        "file's own axes are others."),
        hints: Optional[Path] = typer.Option(None, "--hints",
                                             help='Landmarks placed by hand, where the automatic fit fails: '
                                                  '{"landmarks": {"prn": [x, y, z], "en_l": {"vertex": K}}} '
                                                  "(the OBJ's units and axes; K 0-based)."),
        skin_group: Optional[str] = typer.Option(None, "--skin-group",
                                                 help="The OBJ group of the head's skin, when the file holds several "
                                                      "head-sized pieces."),
        part: Optional[List[str]] = typer.Option(None, "--part",
                                                 help="KIND=GROUP: what an OBJ group is (eye, teeth, tongue, "
                                                      "lashes), where its name and the fit do not say; repeat it."),
) -> None:
    """Find every landmark on MESH by fitting the default head to it; write them as a landmark
    file, and a check picture beside it (OUT with .png)."""
    from crowdface.geometry.register import RESIDUAL_UNSURE_MM, check_output_paths, prepare_landmarks, write_prepared

    check_output_paths(mesh, out, aligned_obj, hints)

    named: dict[str, list[str]] = {}
    for item in part or []:
        kind, sep, group = item.partition("=")
        if not sep or not kind or not group:
            raise CrowdfaceError(f"--part {item!r}: give KIND=GROUP, e.g. --part teeth=Mouth")
        named.setdefault(kind, []).append(group)
    prepared = prepare_landmarks(mesh, unit=unit, up=up, front=front, hints_path=hints, skin_group=skin_group,
                                 named_parts=named)
    notes = prepared.notes + write_prepared(prepared, mesh, out, aligned_obj)
    typer.echo(f"unit: {prepared.unit} ({prepared.unit_how}); head {prepared.scale:.3f} x the default's size; "
               f"fit RMS {prepared.rms_mm:.2f} mm; {prepared.seconds:.1f} s")
    for note in notes:
        typer.echo(f"note: {note}")
    if prepared.unsure:
        typer.echo(f"unsure of {len(prepared.unsure)} landmark(s) (check them; residual threshold "
                   f"{RESIDUAL_UNSURE_MM} mm):")
        for lid, why in prepared.unsure:
            typer.echo(f"  {lid}: {why}")
    else:
        typer.echo(f"every landmark within {RESIDUAL_UNSURE_MM} mm of the mesh after the fit")
    typer.echo(f"wrote {out} with {len(prepared.doc['landmarks'])} landmarks")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
