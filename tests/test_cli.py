import json
import sys

import pytest
from typer.testing import CliRunner

from crowdface.cli import app
from crowdface.crowd import Crowd

runner = CliRunner()


def run(*args):
    return runner.invoke(app, list(args))


def test_measurements_json_lists_the_set():
    result = run("measurements", "--json")
    assert result.exit_code == 0
    items = json.loads(result.stdout)
    assert {"id", "name", "landmarks", "axis", "region"} <= set(items[0])
    assert any(i["id"] == "en-en" and i["landmarks"] == ["en_l", "en_r"] and i["axis"] == "x" for i in items)


def test_populations_json_has_norms_with_sources():
    result = run("populations", "--json")
    assert result.exit_code == 0
    pops = {p["id"]: p for p in json.loads(result.stdout)}
    norm = pops["3dfn-eur"]["female"]["en-en"]
    assert norm["derived"] is False and norm["mean"] > 0 and norm["sd"] > 0 and "3DFN" in norm["source"]
    assert pops["ansur2-white"]["male"]["en-en"]["derived"] is True


def test_generate_without_meshes_writes_crowd_and_csv(tmp_path):
    out = tmp_path / "plaza"
    result = run("generate", "--out", str(out), "--name", "plaza", "--size", "30", "--female", "60",
                 "--mix", "3dfn-eur=40,ansur2-black=35,niosh2003-hispanic=25", "--seed", "7", "--no-meshes")
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "crowd.json").read_text())
    assert doc["format"] == "crowdface-crowd/6" and doc["spec"]["seed"] == 7
    assert doc["members"][0]["id"] == "crowd_0001" and len(doc["members"]) == 30
    assert sum(m["sex"] == "female" for m in doc["members"]) == 18
    assert set(doc["populations"]) == {"3dfn-eur", "ansur2-black", "niosh2003-hispanic"}
    assert all(p["version"] for p in doc["populations"].values())
    ids = doc["measurement_set"]["ids"]
    first = doc["members"][0]
    assert len(first["sampled_mm"]) == len(first["requested_mm"]) == len(ids) and first["achieved_mm"] is None
    # Every member's norms are recorded with the crowd: a 3DFN woman's en-en is measured, with its source.
    woman = next(m for m in doc["members"] if m["population"] == "3dfn-eur" and m["sex"] == "female")
    norms = doc["norms"]["3dfn-eur/female"]
    k = ids.index("en-en")
    assert norms["derived"][k] is False and "3DFN" in norms["source"][k]
    assert abs(woman["sampled_mm"][k] - norms["mean_mm"][k]) < 4 * norms["sd_mm"][k]
    rows = (out / "measurements.csv").read_text().splitlines()
    assert len(rows) == 31 and rows[0].startswith("id,sex,population,")


def test_thesis_sampler_from_the_cli(tmp_path):
    result = run("generate", "--out", str(tmp_path / "t"), "--size", "5", "--sampler", "thesis", "--no-meshes")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "t" / "crowd.json").read_text())["spec"]["sampler"] == "thesis"


@pytest.mark.parametrize("args, message", [
    (["--mix", "atlantis=100"], "unknown population 'atlantis'"),
    (["--mix", "3dfn-eur=60,ansur2-white=30"], "sums to 90 %"),
    (["--size", "-4"], "positive whole number"),
    (["--size", "0"], "positive whole number"),
    (["--size", "50000000"], "absurd"),
    (["--female", "140"], "between 0 and 100"),
    (["--mix", "3dfn-eur"], "POPULATION=PERCENT"),
    (["--mix", "3dfn-eur=nan"], "no valid share"),
    (["--mix", "3dfn-eur=nan,ansur2-white=100"], "no valid share"),
    (["--sampler", "magic"], "unknown sampler"),
    (["--formats", "stl"], "unknown format"),
    (["--truncate", "0"], "--truncate"),
    (["--truncate", "inf"], "--truncate"),
    (["--seed", "-1"], "seed"),
    (["--solver", "bogus"], "unknown solver"),
    (["--out", ""], "--out needs"),
    (["--name", "a/b"], "crowd name"),
    (["--out", "/tmp/" + "x" * 300], "must be 1-200"),
])
def test_bad_input_gets_one_clear_line(tmp_path, args, message):
    base = ["generate", "--out", str(tmp_path / "c"), "--size", "10", "--no-meshes"]
    result = run(*(base + args))
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], result.output
    assert not (tmp_path / "c" / "crowd.json").exists()


def test_existing_crowd_is_never_overwritten_without_force(tmp_path):
    out = tmp_path / "c"
    assert run("generate", "--out", str(out), "--size", "5", "--seed", "1", "--no-meshes").exit_code == 0
    before = (out / "crowd.json").read_bytes()
    result = run("generate", "--out", str(out), "--size", "8", "--seed", "2", "--no-meshes")
    assert result.exit_code == 2 and "--force" in result.output
    assert (out / "crowd.json").read_bytes() == before
    assert run("generate", "--out", str(out), "--size", "8", "--seed", "2", "--no-meshes", "--force").exit_code == 0
    assert (out / "crowd.json").read_bytes() != before


def test_unwritable_output_is_reported(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    result = run("generate", "--out", str(blocker), "--size", "5", "--no-meshes")
    assert result.exit_code == 2 and "not a directory" in result.output
    result = run("generate", "--out", str(blocker / "sub"), "--size", "5", "--no-meshes")
    assert result.exit_code == 2 and "cannot write" in result.output


def test_import_command(tmp_path):
    table = tmp_path / "t.csv"
    table.write_text("group,sex,measure,mean,sd,source\nTestland,female,en-en,31,2,Table 1\n")
    result = run("populations", "import", str(table), "--into", str(tmp_path / "pops"))
    assert result.exit_code == 0 and "farkas2005-testland" in result.output
    bad = tmp_path / "bad.csv"
    bad.write_text("group;sex\n")
    result = run("populations", "import", str(bad), "--into", str(tmp_path / "pops"))
    assert result.exit_code == 2 and "missing column" in result.output


def test_studio_refuses_a_bad_port_and_a_file_as_its_folder(tmp_path):
    result = run("studio", str(tmp_path), "--port", "70000")
    assert result.exit_code == 2 and "--port" in result.output
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = run("studio", str(blocker / "crowds"))
    assert result.exit_code == 2 and "cannot be used" in result.output


def test_force_replaces_the_whole_crowd(tmp_path):
    out = tmp_path / "c"
    assert run("generate", "--out", str(out), "--size", "5", "--seed", "1", "--formats", "obj").exit_code == 0
    (out / "report").mkdir()
    (out / "report" / "index.html").write_text("the old crowd's report")
    (out / "notes.txt").write_text("the artist's own file")
    assert run("generate", "--out", str(out), "--size", "3", "--seed", "2", "--formats", "obj", "--force").exit_code == 0
    assert sorted(p.name for p in (out / "meshes").glob("*.obj")) == [f"crowd_000{k}.obj" for k in (1, 2, 3)]
    assert not (out / "report").exists()  # it described the old crowd
    assert (out / "notes.txt").exists()  # not crowdface's: left alone
    assert run("generate", "--out", str(out), "--size", "3", "--seed", "2", "--no-meshes", "--force").exit_code == 0
    assert not (out / "meshes").exists() and not (out / "gallery.glb").exists()
    assert not (out / "contact_sheet.png").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".crowdface-staging")]


def test_a_killed_generation_leaves_the_old_crowd_or_the_new_one(tmp_path):
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "c"
    assert run("generate", "--out", str(out), "--size", "4", "--seed", "1", "--formats", "obj").exit_code == 0
    old_doc = (out / "crowd.json").read_bytes()
    old_meshes = {p.name: p.read_bytes() for p in (out / "meshes").iterdir()}
    proc = subprocess.Popen([sys.executable, "-m", "crowdface.cli", "generate", "--out", str(out), "--size", "60",
                             "--seed", "2", "--formats", "obj,glb", "--force"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ})
    for _step in range(600):  # until the new crowd's first meshes are being written, or it is done
        staged = list(out.glob(".crowdface-staging-*/meshes/*.obj"))
        if len(staged) > 5 or proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    doc = (out / "crowd.json").read_bytes()
    meshes = {p.name: p.read_bytes() for p in (out / "meshes").iterdir()}
    if doc == old_doc:
        assert meshes == old_meshes  # killed before the swap: the old crowd, untouched
    else:
        finished = [name for name in meshes if name.endswith((".obj", ".glb")) and "_lod" not in name]
        assert json.loads(doc)["spec"]["size"] == 60 and len(finished) == 60 * 2  # finished first
    # The next run clears what the killed one left (and any half-written file of a killed writer).
    (out / ".crowd.json.abc123.tmp").write_text("{half")
    assert run("generate", "--out", str(out), "--size", "2", "--seed", "3", "--no-meshes", "--force").exit_code == 0
    assert not list(out.glob(".crowdface-staging-*")) and not list(out.glob(".*.tmp"))


@pytest.mark.parametrize("swap_begun", [True, False])
def test_a_run_killed_while_swapping_is_finished_and_one_killed_before_is_discarded(tmp_path, swap_begun):
    """The states a kill can leave, made by hand: the next writer finishes or undoes them."""
    from crowdface.crowd import SWAP_MANIFEST, recover_interrupted_runs

    out, other = tmp_path / "c", tmp_path / "b"
    assert run("generate", "--out", str(out), "--size", "3", "--seed", "1", "--formats", "obj").exit_code == 0
    assert run("generate", "--out", str(other), "--size", "5", "--seed", "2", "--formats", "obj").exit_code == 0
    old, new = (out / "crowd.json").read_bytes(), (other / "crowd.json").read_bytes()
    staging = out / ".crowdface-staging-4242"
    staging.mkdir()
    (other / ".crowdface.lock").unlink()
    other.replace(staging / "new")
    if swap_begun:  # killed half-way: old crowd.json and meshes out, the new measurements.csv in
        names = sorted(p.name for p in (staging / "new").iterdir())
        (staging / SWAP_MANIFEST).write_text(json.dumps(names))
        (staging / "old").mkdir()
        for name in ("crowd.json", "meshes"):
            (out / name).replace(staging / "old" / name)
        (staging / "new" / "measurements.csv").replace(out / "measurements.csv")
    if swap_begun:  # a reader finds no crowd.json mid-swap: loading finishes the swap first
        assert Crowd.load(out).spec.size == 5
    recover_interrupted_runs(out)
    assert (out / "crowd.json").read_bytes() == (new if swap_begun else old)
    assert len(list((out / "meshes").glob("*.obj"))) == (5 if swap_begun else 3)
    assert len((out / "measurements.csv").read_text().splitlines()) == (6 if swap_begun else 4)
    assert not staging.exists()


def test_meshes_without_a_format_are_refused(tmp_path):
    result = run("generate", "--out", str(tmp_path / "c"), "--size", "2", "--formats", "")
    assert result.exit_code == 2 and "names no format" in result.output and not (tmp_path / "c").exists()
    result = run("report", str(tmp_path / "nothing.json"))
    assert result.exit_code == 2 and "not a crowd folder" in result.output



def test_progress_as_json_lines_and_quiet(tmp_path):
    import subprocess

    out = tmp_path / "p"
    proc = subprocess.run([sys.executable, "-m", "crowdface.cli", "generate", "--out", str(out), "--size", "300",
                           "--formats", "glb", "--no-contact-sheet", "--progress", "json"],
                          capture_output=True, text=True, check=True)
    steps = [json.loads(line) for line in proc.stderr.splitlines() if line.strip()]
    assert {"stage", "done", "total", "unit", "rate_per_s", "eta_s", "message"} <= set(steps[0])
    faces = [s for s in steps if s["stage"] == "faces"]
    assert len(faces) >= 2 and [s["done"] for s in faces] == sorted(s["done"] for s in faces)
    assert faces[-1]["done"] == faces[-1]["total"] == 300 and faces[-1]["eta_s"] == 0
    assert all(s["rate_per_s"] > 0 for s in faces) and faces[0]["eta_s"] > 0
    assert [s["stage"] for s in steps][0] == "sampling" and steps[-1]["stage"] == "meshes"
    quiet = subprocess.run([sys.executable, "-m", "crowdface.cli", "generate", "--out", str(tmp_path / "q"),
                            "--size", "4", "--no-meshes", "--quiet"], capture_output=True, text=True, check=True)
    assert quiet.stdout == "" and quiet.stderr == "" and (tmp_path / "q" / "crowd.json").exists()
    result = runner.invoke(app, ["generate", "--out", str(tmp_path / "r"), "--size", "4", "--progress", "fancy"])
    assert result.exit_code == 2 and "--progress must be one of" in result.output
    assert not (tmp_path / "r").exists()
