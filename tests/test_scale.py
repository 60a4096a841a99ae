"""Scale: the member export spread over worker processes writes the same bytes."""

import os
import platform
import subprocess
import sys

import pytest

from crowdface.crowd import CrowdSpec
from crowdface.errors import CrowdfaceError
from crowdface.geometry.engine import BATCH
from crowdface.pipeline import generate_crowd


def test_two_workers_write_the_same_files_as_one(tmp_path):
    """More members than one batch, so the second worker has work: every file (meshes,
    gallery, clustered here, crowd.json, measurements.csv) is the same, byte for byte."""
    spec = CrowdSpec(name="w", size=BATCH + 7, female_percent=50, mix={"3dfn-eur": 50, "ansur2-black": 50}, seed=4)
    outputs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        generate_crowd(spec, out, formats=["glb"], head_only=True, rig="none", morphs=["none"], lods=1,
                       contact_sheet=False, workers=workers, gallery_clusters=12)
        outputs.append({p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
                        and p.name != ".crowdface.lock"})
    assert list(outputs[0]) == list(outputs[1]) and len(outputs[0]) > BATCH
    assert [k for k in outputs[0] if outputs[0][k] != outputs[1][k]] == []


@pytest.mark.parametrize("workers", [0, -1, 1000])
def test_a_bad_worker_count_is_refused_and_nothing_is_written(tmp_path, workers):
    spec = CrowdSpec(name="w", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    with pytest.raises(CrowdfaceError, match="--workers must be 1 to 256"):
        generate_crowd(spec, tmp_path / "w", workers=workers)
    assert not (tmp_path / "w").exists()


def test_a_local_dask_cluster_writes_the_same_files_as_one_process(tmp_path):
    """--scheduler: the batches on a two-worker LocalCluster (dask.distributed), the files
    byte for byte those of a single-process run."""
    from distributed import LocalCluster

    spec = CrowdSpec(name="d", size=BATCH + 3, female_percent=50, mix={"3dfn-eur": 100}, seed=6)
    options = dict(formats=["glb"], head_only=True, rig="none", morphs=["none"], lods=1, contact_sheet=False)
    generate_crowd(spec, tmp_path / "one", **options)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        generate_crowd(spec, tmp_path / "cluster", scheduler=cluster.scheduler_address, **options)
    files = [{p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
              and p.name != ".crowdface.lock"} for out in (tmp_path / "one", tmp_path / "cluster")]
    assert list(files[0]) == list(files[1]) and len(files[0]) > BATCH
    assert [k for k in files[0] if files[0][k] != files[1][k]] == []


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="OpenBLAS's x86-64 kernel names")
def test_a_cluster_whose_workers_round_otherwise_is_refused_before_anything_is_written(tmp_path):
    """A worker on other OpenBLAS kernels than this process (OPENBLAS_CORETYPE, as another CPU
    would pick them) would shape some bodies otherwise: refused in words, nothing written."""
    from distributed import LocalCluster

    from crowdface.numerics import numeric_build

    other = "Nehalem" if "Nehalem" not in numeric_build() else "Prescott"
    spec = CrowdSpec(name="k", size=3, female_percent=50, mix={"3dfn-eur": 100}, seed=6)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                      env={"OPENBLAS_CORETYPE": other}) as cluster:
        with pytest.raises(CrowdfaceError, match=r"1 of the cluster's 1 workers compute with other numerics .*"
                                                 r"OPENBLAS_CORETYPE"):
            generate_crowd(spec, tmp_path / "k", scheduler=cluster.scheduler_address, contact_sheet=False)
    assert not (tmp_path / "k").exists()


CHURN = """
import resource, sys
import numpy as np
from crowdface.numerics import undo_dask_malloc_trim

def faults():  # minor page faults of 200 temporaries of 1 MB, as a batch's numpy makes them
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(200):
        np.ones(2**17).sum()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults()
pinned = faults()
undo_dask_malloc_trim()
faults()
print(pinned, faults())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc thresholds")
def test_a_dask_workers_pinned_malloc_thresholds_are_restored_for_its_batches():
    """Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, and every temporary over
    128 KiB then faults in fresh pages at each use (batches ran 2.4x slower there): counted in
    page faults, which a noisy machine does not change."""
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    done = subprocess.run([sys.executable, "-c", CHURN], env=env, capture_output=True, text=True, check=True)
    pinned, restored = map(int, done.stdout.split())
    assert pinned > 200 * 200  # each 1 MB temporary faulted in its 256 pages again
    assert restored < pinned / 50


def test_no_scheduler_at_the_address_is_one_clear_error(tmp_path):
    spec = CrowdSpec(name="d", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    with pytest.raises(CrowdfaceError, match="--scheduler: no Dask scheduler answers at tcp://127.0.0.1:9"):
        generate_crowd(spec, tmp_path / "d", scheduler="tcp://127.0.0.1:9", contact_sheet=False)
    assert not (tmp_path / "d").exists()


def _files(out):
    return {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
            and p.name != ".crowdface.lock"}


@pytest.mark.parametrize("kill_after_batches, workers", [(1, 1), (2, 1), (1, 2)])
def test_a_killed_generation_resumes_to_the_files_of_an_uninterrupted_one(tmp_path, kill_after_batches, workers):
    """kill -9 after some batches have written their files; `generate ... --resume` keeps those
    files (the same inodes: not written again), writes the rest, and the crowd folder is byte
    for byte the uninterrupted run's. With workers, they die with the killed parent (else they
    would hold the folder's lock and the resumed run would wait for ever)."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from crowdface.crowd import STAGING_PREFIX
    from crowdface.pipeline import RESUME_FILE

    args = ["generate", "--size", str(3 * BATCH + 5), "--seed", "8", "--mix", "3dfn-eur=50,ansur2-black=50",
            "--formats", "glb", "--head-only", "--rig", "none", "--morphs", "none", "--lods", "1",
            "--no-contact-sheet", "--quiet", "--name", "r"]
    whole = tmp_path / "whole"
    subprocess.run([sys.executable, "-m", "crowdface.cli", *args, "--out", str(whole)], check=True, timeout=600)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "crowdface.cli", *args, "--out", str(out), "--workers", str(workers)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _step in range(3000):  # until the wanted batches are logged as finished
        logs = list(out.glob(f"{STAGING_PREFIX}*/{RESUME_FILE}"))
        try:
            done = json.loads(logs[0].read_text())["done"] if logs else []
        except (OSError, ValueError):
            done = []
        if len(done) >= kill_after_batches or proc.poll() is not None:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode != 0, "the run finished before it could be killed"
    staged = next(out.glob(f"{STAGING_PREFIX}*")) / "new" / "meshes"
    first = sorted(staged.glob("*.glb"))[0]
    kept = {first.name: os.stat(first).st_ino}
    done = subprocess.run([sys.executable, "-m", "crowdface.cli", *args, "--out", str(out), "--resume"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert _files(out) == _files(whole)
    assert os.stat(out / "meshes" / first.name).st_ino == kept[first.name]  # kept, not written again
    assert not list(out.glob(f"{STAGING_PREFIX}*"))


def test_a_run_stopped_on_other_numerics_is_done_again_not_resumed(tmp_path, monkeypatch):
    """A run stopped (Ctrl-C) after its first batch resumes on the same machine; one whose
    numerics (numpy, BLAS, its kernels) differ from the resuming process's starts afresh, as
    its finished batches would not be this machine's bits."""
    import crowdface.pipeline as pipeline

    def stop_after_a_batch(step):
        if step.stage == "faces" and step.done >= BATCH:
            raise KeyboardInterrupt

    spec = CrowdSpec(name="n", size=BATCH + 2, female_percent=50, mix={"3dfn-eur": 100}, seed=2)
    options = dict(formats=["glb"], head_only=True, rig="none", morphs=["none"], lods=1, contact_sheet=False)
    summaries = []
    for numerics in (pipeline.numeric_build(), "numpy 0.0, openblas 0.0 another CPU's kernels"):
        with pytest.raises(KeyboardInterrupt):
            generate_crowd(spec, tmp_path / "n", force=True, progress=stop_after_a_batch, **options)
        monkeypatch.setattr(pipeline, "numeric_build", lambda numerics=numerics: numerics)
        summaries.append(generate_crowd(spec, tmp_path / "n", force=True, resume=True, **options)[1])
        monkeypatch.undo()
    assert f"resumed after {BATCH} members" in summaries[0] and "resumed" not in summaries[1]


def test_resume_without_a_killed_run_generates_from_the_start(tmp_path):
    spec = CrowdSpec(name="r", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=2)
    crowd, summary = generate_crowd(spec, tmp_path / "r", formats=["glb"], lods=1, contact_sheet=False, resume=True)
    assert len(crowd) == 2 and "resumed" not in summary and (tmp_path / "r" / "crowd.json").exists()


def test_memory_does_not_grow_with_the_crowd(tmp_path, monkeypatch):
    """tracemalloc's peak over the export of 2 and of 6 batches (the engine built before):
    the gallery spills its vertex data to disk past SPILL_BYTES (made 1 MB here, so that the
    plateau shows at test sizes), so 512 more members add well under the 59 MB that keeping
    their busts would (115 kB each, plain), whatever else grows with the crowd (its arrays,
    the gallery's JSON: about a kB a member)."""
    import tracemalloc

    import crowdface.exchange.gltf as gltf
    from crowdface.pipeline import export_meshes, sample_crowd

    monkeypatch.setattr(gltf, "SPILL_BYTES", 2**20)
    peaks = []
    for batches in (2, 6):
        crowd = sample_crowd(CrowdSpec(name="m", size=batches * BATCH, female_percent=50, mix={"3dfn-eur": 100},
                                       seed=3))
        crowd.engine  # built outside the measurement
        export_meshes(crowd, tmp_path / "warm", formats=[], contact_sheet=False)
        tracemalloc.start()
        export_meshes(crowd, tmp_path / f"b{batches}", formats=["glb"], rig="none", morphs=["none"], lods=1,
                      contact_sheet=False)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] - peaks[0] < 6 * 2**20, [p / 2**20 for p in peaks]


@pytest.fixture(scope="module")
def two_galleries(tmp_path_factory):
    """One crowd of two batches, its gallery written with one bust per member and with 24
    shared busts (plain and quantised)."""
    from crowdface.pipeline import export_meshes, sample_crowd

    root = tmp_path_factory.mktemp("galleries")
    crowd = sample_crowd(CrowdSpec(name="g", size=BATCH + 22, female_percent=50,
                                   mix={"3dfn-eur": 50, "ansur2-black": 50}, seed=5))
    out = {}
    for label, options in (("exact", dict(gallery_clusters=0)), ("clustered", dict(gallery_clusters=24)),
                           ("quantized", dict(gallery_clusters=24, gallery_encoding="quantized"))):
        exported, _ = export_meshes(crowd, root / label, formats=[], contact_sheet=False, **options)
        out[label] = root / label / "gallery.glb"
        if label == "clustered":
            record = exported.exports
    return crowd, record, out


def test_cluster_members_keeps_sexes_and_skins_apart_and_picks_real_members():
    import numpy as np

    from crowdface.exchange.clusters import cluster_members

    rng = np.random.default_rng(0)
    landmarks = rng.normal(size=(400, 64, 3))
    sexes = ["female", "male"] * 200
    skins = ["#111111"] * 300 + ["#eeeeee"] * 100
    clusters = cluster_members(landmarks, sexes, skins, 40, seed=3)
    again = cluster_members(landmarks, sexes, skins, 40, seed=3)
    np.testing.assert_array_equal(clusters.of_member, again.of_member)  # the seed decides, nothing else
    assert 4 <= len(clusters) <= 40
    for c, representative in enumerate(clusters.representatives):
        mine = np.flatnonzero(clusters.of_member == c)
        assert representative in mine
        assert len({(sexes[i], skins[i]) for i in mine}) == 1
    assert np.bincount(clusters.of_member).min() >= 1  # no empty cluster


def test_a_clustered_gallery_shows_every_member_at_its_place_in_three_js_and_blender(two_galleries):
    """gallery_clusters: the gallery stores 24 busts or fewer, instanced (EXT_mesh_gpu_instancing)
    at every member's grid place; three.js's loader and Blender's importer each find every
    member once, where the one-bust-per-member gallery has it (within 30 mm: the shared bust
    is another member's; the grid's spacing is 350 mm), and the Khronos validator passes it."""
    import numpy as np

    from conftest import blender_json, node_json, validator_reports
    from crowdface.exchange.gltf import read_glb

    crowd, record, files = two_galleries
    gltf, _ = read_glb(files["clustered"].read_bytes())
    assert "EXT_mesh_gpu_instancing" in gltf["extensionsRequired"]
    shared = len(gltf["meshes"])
    assert record.gallery_clusters == 24 and 4 <= shared <= 24  # at least one per (sex, skin) group here
    assert sorted(m for node in gltf["nodes"] for m in node["extras"]["members"]) == sorted(crowd.ids)
    exact = node_json("gallery-members.mjs", files["exact"])
    assert exact["drawCalls"] == 5 * len(crowd)  # one per part (skin, eyes, lashes, teeth, tongue) and member
    for label in ("clustered", "quantized"):
        shown = node_json("gallery-members.mjs", files[label])
        assert sorted(shown["members"]) == sorted(crowd.ids)
        assert shown["drawCalls"] == 5 * shared
        apart = [np.linalg.norm(np.subtract(shown["members"][i], exact["members"][i])) for i in crowd.ids]
        assert max(apart) < 0.03, max(apart)
    report = blender_json("blender_gallery.py", files["clustered"])
    assert report["mesh_objects"] == len(crowd) and report["mesh_data"] == shared
    assert all(node["mesh_objects"] == len(node["members"]) for node in report["nodes"])
    three = np.array(list(node_json("gallery-members.mjs", files["clustered"])["members"].values()))
    nearest = [np.linalg.norm(three - c, axis=1).min() for c in report["centres"]]
    assert max(nearest) < 1e-3  # Blender puts every instance where three.js does (metres)
    reports = validator_reports(files["clustered"], files["quantized"])
    assert [(r["errors"], r["warnings"]) for r in reports] == [(0, 0)] * 2, reports


def test_a_bad_gallery_cluster_count_is_refused_and_nothing_is_written(tmp_path):
    spec = CrowdSpec(name="w", size=1, female_percent=0, mix={"3dfn-eur": 100}, seed=1)
    with pytest.raises(CrowdfaceError, match="--gallery-clusters must be a whole number of busts"):
        generate_crowd(spec, tmp_path / "w", gallery_clusters=-3)
    assert not (tmp_path / "w").exists()


def test_a_large_crowd_keeps_its_members_arrays_in_a_sidecar_that_loads_back_exactly(tmp_path, monkeypatch):
    """Past INLINE_MEMBERS (made 3 here), crowd.json keeps each member's scalars and names the
    numpy sidecar with its arrays; the crowd loads back bit for bit, a later save replaces
    the sidecar (the old one goes), and a damaged or missing one is refused with a message
    that names it. Swapped in by generate (with --force), the old crowd's sidecar goes too."""
    import json

    import numpy as np

    import crowdface.crowd as crowd_module
    from crowdface.crowd import CROWD_FORMAT, MEMBER_ARRAYS_PREFIX, Crowd

    monkeypatch.setattr(crowd_module, "INLINE_MEMBERS", 3)
    spec = CrowdSpec(name="c", size=5, female_percent=50, mix={"3dfn-eur": 50, "ansur2-black": 50}, seed=2)
    out = tmp_path / "c"
    crowd, _ = generate_crowd(spec, out, formats=[], contact_sheet=False)
    doc = json.loads((out / "crowd.json").read_text())
    [sidecar] = out.glob(f"{MEMBER_ARRAYS_PREFIX}*.npz")
    assert doc["format"] == CROWD_FORMAT and doc["member_arrays"]["file"] == sidecar.name
    assert "landmarks_mm" not in doc["members"][0] and doc["members"][0]["id"] == crowd.ids[0]
    loaded = Crowd.load(out)
    for name in ("landmarks", "sampled", "requested", "achieved", "body_requested", "body_achieved",
                 "body_controls", "nuance", "ages", "rerolls"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(crowd, name), err_msg=name)
    assert np.isfinite(loaded.achieved).all() and loaded.ids == crowd.ids and loaded.sexes == crowd.sexes

    edited = loaded.with_member(1, requested=loaded.requested[1] + 0.5)
    edited.save(out)
    [replaced] = out.glob(f"{MEMBER_ARRAYS_PREFIX}*.npz")
    assert replaced != sidecar
    np.testing.assert_array_equal(Crowd.load(out).requested, edited.requested)

    damaged = replaced.read_bytes()
    replaced.write_bytes(damaged[:-200] + bytes(200))
    with pytest.raises(CrowdfaceError, match=f"{replaced.name}"):
        Crowd.load(out)
    replaced.unlink()
    with pytest.raises(CrowdfaceError, match=f"the members' arrays are missing: .*{replaced.name}"):
        Crowd.load(out)

    generate_crowd(spec, out, formats=[], contact_sheet=False, force=True)
    assert [p.name for p in out.glob(f"{MEMBER_ARRAYS_PREFIX}*.npz")] == [sidecar.name]  # the same crowd's arrays
    np.testing.assert_array_equal(Crowd.load(out).landmarks, crowd.landmarks)
