"""crowdface benchmarks (speed, not behaviour; not part of the test suite).

Run:  make bench          (all sizes: 10 / 1,000 / 10,000 members)
      .venv/bin/python benchmarks/run.py --sizes 10,1000
      .venv/bin/python benchmarks/run.py --scale 1000,10000,100000   (benchmarks/scale.json)
      .venv/bin/python benchmarks/run.py --case gallery_load --kwargs '{"n": 10000, "clusters": 0}'
Each case runs in its own process, so its peak memory is its own. Writes
benchmarks/results.json and prints a table. Timings are wall-clock on this machine:
compare them only with runs on the same machine. If the optional peer's venv exists
(`make bench-peer` makes .venv-peer: anny 0.6.2 on torch), the same number of heads goes
through its shape-only path (benchmarks/peer.py, run there) and the ratio is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

MIX = {"3dfn-eur": 40, "ansur2-black": 30, "niosh2003-hispanic": 30}


def case_sampling(n: int, sampler: str) -> dict:
    """Members drawn from their own streams: numbers (thesis) or landmark configurations (gaussian)."""
    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import CrowdSampler
    from crowdface.geometry.basemesh import base_values
    from crowdface.geometry.engine import face_engine

    pops, base = load_populations(), base_values(None, None, load_measurement_set())
    cs = CrowdSampler(n, 50, MIX, 1, sampler, base, pops, structure=face_engine().landmark_structure)
    t0 = time.perf_counter()
    for p in MIX:
        for s in ("female", "male"):
            cs.model(p, s)
    t1 = time.perf_counter()
    cs.members()
    t2 = time.perf_counter()
    return {"model_build_s": round(t1 - t0, 3), "seconds": round(t2 - t1, 3), "members_per_s": round(n / (t2 - t1))}


def case_heads(n: int) -> dict:
    """Issue 9's comparison with the peer: sample -> landmarks -> deformed head vertices, in
    batches of 1,024 (each member from its own stream, the rig's matrix product, the lids slid
    over the eyeballs), for the vertices the rig moves (head, neck, eyes, teeth)."""
    from crowdface.anthropometry.measurements import load_measurement_set
    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import CrowdSampler
    from crowdface.geometry.basemesh import base_values
    from crowdface.geometry.engine import face_engine

    engine = face_engine()
    pops, base = load_populations(), base_values(None, None, load_measurement_set())
    cs = CrowdSampler(n, 50, MIX, 1, "gaussian", base, pops, structure=engine.landmark_structure)
    for p in MIX:
        for s in ("female", "male"):
            cs.model(p, s)
    t0 = time.perf_counter()
    for start in range(0, n, 1024):
        draws = cs.members(range(start, min(n, start + 1024)))
        heads = engine.deform_head(np.array([d.landmarks for d in draws]))
    seconds = time.perf_counter() - t0
    return {"heads_per_s": round(n / seconds), "batch": 1024, "vertices": int(heads.shape[1]), "seconds": round(seconds, 3)}


def case_faces(n: int, sampler: str, solver: str) -> dict:
    """A sampled crowd's meshes: the rig's deformation of every member, then the gallery."""
    from crowdface.crowd import CrowdSpec, FaceSettings
    from crowdface.exchange.gltf import gallery_glb
    from crowdface.exchange.topology import bust_topology
    from crowdface.pipeline import sample_crowd

    t0 = time.perf_counter()
    crowd = sample_crowd(CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=2, sampler=sampler),
                         FaceSettings(solver=solver))
    t1 = time.perf_counter()
    engine = crowd.engine
    bust = bust_topology(engine)
    busts = []
    for start, batch in crowd.mesh_batches():
        busts += [(f"m{start + k}", p[bust.vertices].astype("float32")) for k, p in enumerate(batch)]
    t2 = time.perf_counter()
    blob = gallery_glb(bust, busts, engine.ground_mm, globe_radius_mm=engine.globe_radius_mm, encoding="quantized")
    t3 = time.perf_counter()
    return {"sample_ms_per_member": round((t1 - t0) / n * 1000, 3), "deform_ms_per_member": round((t2 - t1) / n * 1000, 3),
            "gallery_glb_s": round(t3 - t2, 3), "gallery_mb": round(len(blob) / 2**20, 1)}


def case_crowd(n: int, sampler: str, solver: str) -> dict:
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    with tempfile.TemporaryDirectory() as tmp:
        spec = CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3, sampler=sampler)
        t0 = time.perf_counter()
        generate_crowd(spec, Path(tmp) / "c", formats=[], solver=solver, contact_sheet=False)
        seconds = time.perf_counter() - t0
        size = (Path(tmp) / "c" / "gallery.glb").stat().st_size
    return {"crowd_with_gallery_s": round(seconds, 2), "gallery_mb": round(size / 2**20, 1)}


def case_characters(n: int) -> dict:
    """Member export per member (ms), from a static full-body GLB (the baseline: no rig, no
    morphs, one level) up to the engine-ready member (rig, ARKit's 52 shapes, three LODs), and
    the same member in USD; measure morphs (74 solves a member) apart."""
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import export_meshes, sample_crowd

    crowd = sample_crowd(CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3))
    variants = {"static_glb": dict(formats=["glb"], rig="none", morphs=["none"], lods=1),
                "rigged_glb": dict(formats=["glb"], morphs=["none"], lods=1),
                "rigged_arkit_glb": dict(formats=["glb"], lods=1),
                "rigged_arkit_3_lods": dict(formats=["glb"], lods=3),
                "rigged_arkit_usd": dict(formats=["usd"]),
                "rigged_arkit_measures_glb": dict(formats=["glb"], morphs=["arkit", "measures"], lods=1)}
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        export_meshes(crowd, Path(tmp) / "warm", gallery=False, contact_sheet=False, formats=["glb", "usd"])
        for label, options in variants.items():
            t0 = time.perf_counter()
            export_meshes(crowd, Path(tmp) / label, gallery=False, contact_sheet=False, **options)
            out[f"{label}_ms_per_member"] = round((time.perf_counter() - t0) / n * 1000, 1)
    return out


def case_workers(n: int) -> dict:
    """The engine-ready export (rig, ARKit, three LODs) on 1 and 2 worker processes, same crowd,
    same run: the speed-up, and whether the files are the same."""
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import export_meshes, sample_crowd

    crowd = sample_crowd(CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3))
    out, files = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        export_meshes(crowd, Path(tmp) / "warm", gallery=False, contact_sheet=False, formats=["glb"], lods=1)
        for workers in (1, 2):
            folder = Path(tmp) / f"w{workers}"
            t0 = time.perf_counter()
            export_meshes(crowd, folder, gallery=True, contact_sheet=False, formats=["glb"], workers=workers)
            out[f"workers_{workers}_ms_per_member"] = round((time.perf_counter() - t0) / n * 1000, 1)
            files.append({p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()})
    out["speed_up"] = round(out["workers_1_ms_per_member"] / out["workers_2_ms_per_member"], 2)
    out["identical_files"] = files[0] == files[1]
    return out


PEER_PYTHON = ROOT / ".venv-peer" / "bin" / "python"


def case_peer(n: int) -> dict:
    """anny 0.6.2 on torch, shape-only, the same number of heads (optional peer).

    torch lives only in .venv-peer (`make bench-peer`), so benchmarks/peer.py runs there, in
    its own process; the default venv never imports torch."""
    if not PEER_PYTHON.exists():
        return {"skipped": "run make bench-peer"}
    cmd = [str(PEER_PYTHON), str(ROOT / "benchmarks" / "peer.py"), "--n", str(n), "--batch", "1024"]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=3600)
    if done.returncode:
        return {"error": done.stderr.strip().splitlines()[-1:]}
    peer = json.loads(done.stdout.strip().splitlines()[-1])
    return {"peer": peer["peer"], "peer_heads_per_s": peer["heads_per_s"], "batch": peer["batch"],
            "vertices": peer["vertices"], "threads": peer["threads"], "dtype": peer["dtype"]}


def case_bodies(n: int) -> dict:
    """Bodies beside their baseline, the faces alone: the face sampling per member, the body
    draw and solve per member (anthropometry.body, geometry.body), and the meshes per member
    with and without bodies (the deformation every export starts from)."""
    from dataclasses import replace

    from crowdface.anthropometry.populations import load_populations
    from crowdface.anthropometry.sampling import CrowdSampler
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import sample_crowd, with_bodies

    spec = CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3)
    sample_crowd(replace(spec, size=2))  # models, rig, targets and nuance basis built and cached
    crowd = sample_crowd(spec)
    # Each part timed on its own (the crowd's total less the bodies came out negative once:
    # the two runs of the body solve do not take the same time to the millisecond).
    engine = crowd.engine
    t0 = time.perf_counter()
    CrowdSampler(n, 50, MIX, 3, "gaussian", crowd.base_values, load_populations(),
                 structure=engine.landmark_structure).members()
    faces = time.perf_counter() - t0
    faces_only = replace(crowd, body_norms={}, body_requested=None, body_achieved=None, body_controls=None,
                         nuance=None)
    t0 = time.perf_counter()
    with_bodies(faces_only, load_populations())
    bodies = time.perf_counter() - t0
    timings = {}
    for label, which in (("meshes_without_bodies", faces_only), ("meshes_with_bodies", crowd)):
        t0 = time.perf_counter()
        for _start, _batch in which.mesh_batches():
            pass
        timings[f"{label}_ms_per_member"] = round((time.perf_counter() - t0) / n * 1000, 2)
    return {"faces_ms_per_member": round(faces / n * 1000, 2),
            "bodies_ms_per_member": round(bodies / n * 1000, 2), **timings}


def case_disk(mb: int) -> dict:
    """The disk's sequential write speed, as `dd` measures it (flushed to the disk before it
    stops): the yardstick for the crowd's own write speed, in the same run."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(["dd", "if=/dev/zero", f"of={tmp}/dd", "bs=8M", f"count={mb // 8}", "conv=fdatasync"],
                       check=True, capture_output=True)
        seconds = time.perf_counter() - t0
    return {"dd_mb_per_s": round(mb / seconds)}


def case_scale(n: int, files: bool, workers: int) -> dict:
    """The whole job (sample -> landmarks -> bodies -> deform -> write, crowd.json and the
    gallery included) as `crowdface generate` runs it, with or without per-member files
    (static GLBs: no rig, no morphs, one level, so that the figure is the pipeline's, not the
    rig writer's); its bytes per second against the disk's (case_disk); crowd.json's size and
    load time. Peak memory is the process's and its workers'."""
    from crowdface.crowd import Crowd, CrowdSpec
    from crowdface.pipeline import generate_crowd

    spec = CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "c"
        t0 = time.perf_counter()
        generate_crowd(spec, out, formats=["glb"] if files else [], rig="none", morphs=["none"], lods=1,
                       contact_sheet=False, workers=workers)
        seconds = time.perf_counter() - t0
        written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        crowd_json = (out / "crowd.json").stat().st_size
        gallery = (out / "gallery.glb").stat().st_size
        t0 = time.perf_counter()
        Crowd.load(out)
        load = time.perf_counter() - t0
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"seconds": round(seconds, 1), "members_per_s": round(n / seconds, 1),
            "written_mb": round(written / 2**20), "write_mb_per_s": round(written / 2**20 / seconds, 1),
            "gallery_mb": round(gallery / 2**20, 1), "crowd_json_mb": round(crowd_json / 2**20, 1),
            "crowd_json_load_s": round(load, 2), "peak_rss_workers_mb": round(children)}


def case_cluster(n: int) -> dict:
    """The same whole job on one process and on a two-worker Dask LocalCluster (processes, one
    thread each), same run: the speed-up, and whether every file is the same."""
    from distributed import LocalCluster

    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    spec = CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3)
    out, files = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            for label, scheduler in (("one_process", None), ("local_cluster_2", cluster.scheduler_address)):
                folder = Path(tmp) / label
                t0 = time.perf_counter()
                generate_crowd(spec, folder, formats=[], contact_sheet=False, scheduler=scheduler)
                out[f"{label}_s"] = round(time.perf_counter() - t0, 1)
                files.append({p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()})
    out["speed_up"] = round(out["one_process_s"] / out["local_cluster_2_s"], 2)
    out["identical_files"] = files[0] == files[1]
    return out


BLENDER_PYTHON = ROOT / ".venv-blender" / "bin" / "python"


def case_gallery_load(n: int, clusters: int | None = None, encoding: str = "plain") -> dict:
    """How fast the gallery of an n-member crowd opens, one bust per member (`clusters` 0)
    against similar members sharing an instanced bust (`clusters`; None: the default 1,000), its
    vertices `encoding` (plain float32 or quantized): the
    parse in three.js's GLTFLoader in node (studio/web/scripts/gallery-members.mjs, its own
    timer, textures left out as node has no image decoder) and the import in Blender
    (tests/blender_gallery.py), each also timed whole as a process (start and file read
    included); the file's size and what each made of it (draw calls, mesh objects)."""
    import shutil

    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    spec = CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "c"
        generate_crowd(spec, folder, formats=[], contact_sheet=False, workers=2, gallery_clusters=clusters,
                       gallery_encoding=encoding)
        gallery = folder / "gallery.glb"
        out["gallery_mb"] = round(gallery.stat().st_size / 2**20, 1)
        node = shutil.which("node")
        script = ROOT / "studio" / "web" / "scripts" / "gallery-members.mjs"
        if node and (ROOT / "studio" / "web" / "node_modules" / "three").is_dir():
            t0 = time.perf_counter()
            done = subprocess.run([node, "--max-old-space-size=8192", str(script), str(gallery)],
                                  capture_output=True, text=True, check=True)
            out["threejs_process_s"] = round(time.perf_counter() - t0, 2)
            seen = json.loads(done.stdout.strip().splitlines()[-1])
            out.update(threejs_parse_s=round(seen["parseMs"] / 1000, 2), threejs_draw_calls=seen["drawCalls"],
                       threejs_members=len(seen["members"]))
        else:
            out["threejs"] = "skipped: node or studio/web/node_modules/three missing"
        if BLENDER_PYTHON.exists():
            t0 = time.perf_counter()
            done = subprocess.run([str(BLENDER_PYTHON), str(ROOT / "tests" / "blender_gallery.py"), str(gallery)],
                                  capture_output=True, text=True, check=True)
            out["blender_process_s"] = round(time.perf_counter() - t0, 2)
            seen = json.loads(done.stdout.strip().splitlines()[-1])
            out.update(blender_import_s=round(seen["import_s"], 2), blender_mesh_objects=seen["mesh_objects"],
                       blender_mesh_data=seen["mesh_data"],
                       blender_members=sum(len(node["members"]) for node in seen["nodes"]))
        else:
            out["blender"] = "skipped: .venv-blender missing (make .venv-blender/.installed)"
    return out


CASES = {"disk": case_disk, "scale": case_scale, "cluster": case_cluster, "sampling": case_sampling, "heads": case_heads, "faces": case_faces, "crowd": case_crowd, "peer": case_peer,
         "characters": case_characters, "workers": case_workers, "bodies": case_bodies,
         "gallery_load": case_gallery_load}


def run_case(name: str, **kwargs) -> dict:
    cmd = [sys.executable, __file__, "--case", name, "--kwargs", json.dumps(kwargs)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode:
        return {"case": name, **kwargs, "error": done.stderr.strip().splitlines()[-1:]}
    return {"case": name, **kwargs, **json.loads(done.stdout.strip().splitlines()[-1])}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="10,1000,10000")
    parser.add_argument("--case")
    parser.add_argument("--kwargs", default="{}")
    parser.add_argument("--scale", help="only the whole-job cases at these sizes (e.g. 1000,10000,100000), "
                                        "into benchmarks/scale.json; per-member files up to 10,000; then "
                                        "the gallery's load in three.js and Blender")
    args = parser.parse_args()
    if args.case:
        result = CASES[args.case](**json.loads(args.kwargs))
        result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        print(json.dumps(result))
        return
    from crowdface.geometry.engine import face_engine

    face_engine()  # build the cached rig once, outside every timing
    if args.scale:
        scale_main([int(s) for s in args.scale.split(",")])
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    rows = []
    for sampler in ("gaussian", "thesis"):
        rows.append(run_case("sampling", n=100_000, sampler=sampler))
    rows.append(run_case("characters", n=10))
    rows.append(run_case("bodies", n=512))
    rows.append(run_case("workers", n=512))
    for n in sizes:
        for sampler, solver in (("gaussian", "joint"), ("thesis", "thesis")):
            rows.append(run_case("faces", n=n, sampler=sampler, solver=solver))
            rows.append(run_case("crowd", n=n, sampler=sampler, solver=solver))
        heads = run_case("heads", n=max(n, 1024))
        peer = {"case": "peer", "n": max(n, 1024), **case_peer(max(n, 1024))}  # runs in .venv-peer's own process
        if "peer_heads_per_s" in peer and "heads_per_s" in heads:
            peer["crowdface_heads_per_s"] = heads["heads_per_s"]
            peer["ratio_crowdface_over_peer"] = round(heads["heads_per_s"] / peer["peer_heads_per_s"], 2)
        rows += [heads, peer]
    out = {"machine": platform.platform(), "python": platform.python_version(), "results": rows}
    (ROOT / "benchmarks" / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    for r in rows:
        print(" | ".join(f"{k}={v}" for k, v in r.items()))


# Per-member files past this many members would fill a laptop's disk (about 0.6 MB a static
# full-body GLB; 100,000 members are 60 GB): larger crowds are timed with the gallery alone.
FILES_UP_TO = 10_000


def scale_main(sizes: list[int]) -> None:
    run_case("scale", n=2, files=True, workers=1)  # caches (rig, targets, models) built outside the timings
    rows = [run_case("disk", mb=1024)]
    for n in sizes:
        for files in (False, True) if n <= FILES_UP_TO else (False,):
            # Past FILES_UP_TO, on 2 workers only: one process would take over an hour here.
            for workers in (1, 2) if n <= FILES_UP_TO else (2,):
                row = run_case("scale", n=n, files=files, workers=workers)
                if "write_mb_per_s" in row:
                    row["disk_over_crowd_write"] = round(rows[0]["dd_mb_per_s"] / max(row["write_mb_per_s"], 1e-9), 1)
                rows.append(row)
                _save_scale(rows)
    rows.append(run_case("cluster", n=min(max(sizes), FILES_UP_TO)))  # enough batches to repay the workers' start
    _save_scale(rows)
    # The gallery's layout as it opens in three.js and Blender: shared instanced busts (the
    # default past 1,000 members) against one bust per member, at the largest size with files.
    for clusters in (None, 0):
        rows.append(run_case("gallery_load", n=min(max(sizes), FILES_UP_TO), clusters=clusters))
        _save_scale(rows)


def _save_scale(rows: list[dict]) -> None:
    """benchmarks/scale.json with the rows so far (a long run's figures survive its end), and the newest printed."""
    from crowdface.pipeline import numeric_build

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    out = {"machine": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
           "numerics": numeric_build(), "commit": commit.stdout.strip() or None, "results": rows}
    (ROOT / "benchmarks" / "scale.json").write_text(json.dumps(out, indent=1) + "\n")
    print(" | ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)


if __name__ == "__main__":
    main()
