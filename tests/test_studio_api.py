import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from crowdface.crowd import Crowd
from crowdface.studio.app import STUDIO_JOB_TIMEOUT_S, create_app

POLL_S = 0.1  # between two looks at a job's state


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    root = tmp_path_factory.mktemp("studio")
    client = TestClient(create_app(root), base_url="http://127.0.0.1")
    r = client.post("/api/crowds", json={"name": "plaza", "size": 6, "female": 50, "sampler": "gaussian", "seed": 4,
                                         "mix": {"3dfn-eur": 50, "niosh2003-white": 50}})
    assert r.status_code == 200, r.text
    state = wait_for(client, r.json()["job"])
    assert state["state"] == "done", state
    return root, client


def wait_for(client, job: str) -> dict:
    """The job's state once it stops running. The studio stops a job past its timeout, so
    this polls a little longer than that (by steps: a cold model cache on a busy machine
    takes minutes before a generation's first batch)."""
    for _step in range(int(STUDIO_JOB_TIMEOUT_S / POLL_S) + 100):
        state = client.get(f"/api/jobs/{job}").json()
        if state["state"] != "running":
            return state
        time.sleep(POLL_S)
    raise AssertionError(f"job {job} still running: {state}")


def test_form_errors_name_their_field(studio):
    _root, client = studio
    r = client.post("/api/crowds", json={"name": "x", "size": -1, "female": 120, "mix": {"3dfn-eur": 40}, "seed": 1})
    assert r.status_code == 422
    errors = r.json()["errors"]
    assert {"size", "female", "mix"} <= set(errors)
    r = client.post("/api/crowds", json={"name": "plaza", "size": 3, "female": 50, "mix": {"3dfn-eur": 100}})
    assert r.status_code == 422 and "name" in r.json()["errors"]
    r = client.post("/api/crowds", json={"name": "y", "size": 3, "female": 50, "mix": {"atlantis": 100}})
    assert r.status_code == 422 and "atlantis" in r.json()["errors"]["mix"]
    r = client.post("/api/crowds", json={"name": "z", "size": 3, "mix": {"3dfn-eur": 100}, "truncate": 0,
                                         "asymmetry": 1.5, "solver": "magic"})
    assert r.status_code == 422 and {"solver"} <= set(r.json()["errors"])
    r = client.post("/api/crowds", json={"name": "z", "size": 3, "mix": {"3dfn-eur": 100}, "truncate": 0, "asymmetry": 1.5})
    errors = r.json()["errors"]
    assert r.status_code == 422 and "positive" in errors["truncate"] and "from 0" in errors["asymmetry"]
    assert not any("--" in message for message in errors.values())


def test_a_new_crowd_takes_its_truncation_asymmetry_and_solver(studio):
    root, client = studio
    r = client.post("/api/crowds", json={"name": "tuned", "size": 2, "mix": {"3dfn-eur": 100}, "truncate": 2,
                                         "asymmetry": 0.25, "solver": "thesis", "sampler": "thesis"})
    assert r.status_code == 200, r.text
    wait_for(client, r.json()["job"])
    crowd = Crowd.load(root / "tuned")
    assert (crowd.spec.truncate_sd, crowd.spec.asymmetry, crowd.faces.solver) == (2.0, 0.25, "thesis")


def test_a_new_crowd_takes_its_populations_skin_tones(studio):
    """The form's skin-tone range per population arrives as the palette; a bad one names the field."""
    from crowdface.appearance import MONK_SKIN_TONES

    root, client = studio
    assert client.get("/api/palette").json()["skin"] == list(MONK_SKIN_TONES)
    light = list(MONK_SKIN_TONES[:3])
    r = client.post("/api/crowds", json={"name": "toned", "size": 6, "mix": {"3dfn-eur": 100}, "seed": 3,
                                         "palette": {"populations": {"3dfn-eur": {"skin": light}}}})
    assert r.status_code == 200, r.text
    wait_for(client, r.json()["job"])
    crowd = Crowd.load(root / "toned")
    assert {crowd.look(i).skin for i in range(len(crowd))} <= set(light)
    bad = client.post("/api/crowds", json={"name": "toned-bad", "size": 2, "mix": {"3dfn-eur": 100},
                                           "palette": {"populations": {"3dfn-eur": {"skin": []}}}})
    assert bad.status_code == 422 and "palette" in bad.json()["errors"]
    assert not (root / "toned-bad").exists()


def test_a_member_imported_through_the_api(studio):
    root, client = studio
    member_id = client.get("/api/crowds/plaza").json()["members"][1]["id"]
    view = client.post(f"/api/crowds/plaza/members/{member_id}/import",
                       json={"measurements_mm": {"g-op": 198.0, "eu-eu": 300.0}}).json()
    rows = {row["id"]: row for row in view["measurements"]}
    assert rows["g-op"]["requested"] == 198.0 and "eu-eu" in view["limited"]
    assert abs(rows["g-op"]["achieved"] - 198.0) <= 2e-4
    r = client.post(f"/api/crowds/plaza/members/{member_id}/import", json={"landmarks_mm": {"n": [0, 1]}})
    assert r.status_code == 422 and "landmarks_mm" in r.json()["errors"]
    r = client.post(f"/api/crowds/plaza/members/{member_id}/import", json={})
    assert r.status_code == 422 and "one of them" in r.json()["error"]


def test_browse_edit_persist(studio):
    root, client = studio
    crowd = client.get("/api/crowds/plaza").json()
    assert len(crowd["members"]) == 6
    member_id = crowd["members"][0]["id"]
    view = client.get(f"/api/crowds/plaza/members/{member_id}").json()
    rows = {r["id"]: r for r in view["measurements"]}
    assert rows["en-en"]["norm"]["sd"] > 0 and "region" in rows["en-en"]
    topo = client.get("/api/crowds/plaza/topology").json()
    before = np.frombuffer(client.get(f"/api/crowds/plaza/members/{member_id}/mesh").content, np.float32)
    assert len(before) == 3 * topo["vertex_count"]
    wider = rows["ch-ch"]["requested"] + 6.0
    preview = np.frombuffer(client.post(f"/api/crowds/plaza/members/{member_id}/preview",
                                        json={"values": {"ch-ch": wider}}).content, np.float32)
    assert np.abs(preview - before).max() > 1.0
    saved = client.put(f"/api/crowds/plaza/members/{member_id}", json={"values": {"ch-ch": wider}}).json()
    assert {r["id"]: r for r in saved["measurements"]}["ch-ch"]["requested"] == pytest.approx(wider, abs=1e-3)
    doc = json.loads((root / "plaza" / "crowd.json").read_text())
    k = doc["measurement_set"]["ids"].index("ch-ch")
    assert doc["members"][0]["requested_mm"][k] == pytest.approx(wider, abs=1e-3)
    # The saved achieved value is the one measured on the member's new mesh.
    assert doc["members"][0]["achieved_mm"][k] == pytest.approx({r["id"]: r for r in saved["measurements"]}["ch-ch"]
                                                                ["achieved"], abs=1e-3)
    # A restart (a new app over the same folder) finds the edit.
    again = TestClient(create_app(root), base_url="http://127.0.0.1").get(f"/api/crowds/plaza/members/{member_id}").json()
    assert {r["id"]: r for r in again["measurements"]}["ch-ch"]["requested"] == pytest.approx(wider, abs=1e-3)
    reset = client.post(f"/api/crowds/plaza/members/{member_id}/reset", json={"ids": ["ch-ch"]}).json()
    row = {r["id"]: r for r in reset["measurements"]}["ch-ch"]
    assert row["requested"] == row["sampled"]


def test_reroll_keeps_locks_and_landmark_drag_moves_measures(studio):
    _root, client = studio
    member_id = client.get("/api/crowds/plaza").json()["members"][1]["id"]
    before = {r["id"]: r for r in client.get(f"/api/crowds/plaza/members/{member_id}").json()["measurements"]}
    after = client.post(f"/api/crowds/plaza/members/{member_id}/reroll", json={"locked": ["en-en"]}).json()
    rows = {r["id"]: r for r in after["measurements"]}
    assert rows["en-en"]["requested"] == before["en-en"]["requested"]
    assert rows["zy-zy"]["requested"] != before["zy-zy"]["requested"]
    position = after["landmarks"]["prn"]
    moved = client.post(f"/api/crowds/plaza/members/{member_id}/landmark",
                        json={"landmark": "prn", "position": [0.0, position[1], position[2] + 4.0]}).json()
    new_rows = {r["id"]: r for r in moved["measurements"]}
    assert new_rows["sn-prn"]["requested"] > rows["sn-prn"]["requested"] + 1.0
    # The drag moves prn alone: measures that do not use it keep their values (to the joint
    # solver's 1e-3 mm: after a drag a member requests what its face measures).
    assert new_rows["en-en"]["requested"] == pytest.approx(rows["en-en"]["requested"], abs=1e-3)
    assert moved["landmarks"]["prn"][2] == pytest.approx(position[2] + 4.0, abs=1e-3)  # where it was dragged


def test_gallery_and_export(studio):
    root, client = studio
    glb = client.get("/api/crowds/plaza/gallery.glb")
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    written = client.post("/api/crowds/plaza/export", json={"formats": ["glb"]}).json()["written"]
    assert any(w.endswith(".glb") for w in written)
    assert (root / "plaza" / "meshes").is_dir()
    bad = client.post("/api/crowds/plaza/export", json={"formats": ["fbx"]})
    assert bad.status_code == 422 and "format" in bad.json()["error"]


def test_slider_blend_shape_matches_the_exact_solve(studio):
    _root, client = studio
    member_id = client.get("/api/crowds/plaza").json()["members"][2]["id"]
    view = client.get(f"/api/crowds/plaza/members/{member_id}").json()
    value = {r["id"]: r for r in view["measurements"]}["al-al"]["requested"]
    current = np.frombuffer(client.get(f"/api/crowds/plaza/members/{member_id}/mesh").content, np.float32)
    direction = np.frombuffer(client.post(f"/api/crowds/plaza/members/{member_id}/direction",
                                          json={"measures": ["al-al"]}).content, np.float32)
    exact = np.frombuffer(client.post(f"/api/crowds/plaza/members/{member_id}/preview",
                                      json={"values": {"al-al": value + 1.0}}).content, np.float32)
    assert np.abs(direction).max() > 0.2  # the alae move about half a mm per mm of nose width
    assert np.abs(current + direction * 1.0 - exact).max() < 0.05


def test_reads_change_nothing_and_a_save_solves_once(studio):
    root, client = studio
    path = root / "plaza" / "crowd.json"
    member_id = client.get("/api/crowds/plaza").json()["members"][3]["id"]
    before = (path.read_bytes(), path.stat().st_mtime_ns)
    client.get(f"/api/crowds/plaza/members/{member_id}")
    client.get(f"/api/crowds/plaza/members/{member_id}/mesh")
    client.post(f"/api/crowds/plaza/members/{member_id}/preview", json={"values": {"en-en": 30.0}})
    assert (path.read_bytes(), path.stat().st_mtime_ns) == before
    # A save solves the member's new face once; the view it returns and the mesh the page then
    # fetches are that same face.
    engine = client.app.state.studio.load("plaza").engine
    calls = []
    solve = engine.solve
    engine.solve = lambda *args, **kwargs: calls.append(1) or solve(*args, **kwargs)
    try:
        view = client.put(f"/api/crowds/plaza/members/{member_id}", json={"values": {"en-en": 31.5}}).json()
        mesh = np.frombuffer(client.get(f"/api/crowds/plaza/members/{member_id}/mesh").content, np.float32)
    finally:
        engine.solve = solve
    assert len(calls) == 1
    assert {r["id"]: r for r in view["measurements"]}["en-en"]["requested"] == 31.5
    assert np.isfinite(mesh).all()


def test_bad_bodies_name_their_field_and_save_nothing(studio):
    root, client = studio
    path = root / "plaza" / "crowd.json"
    member_id = client.get("/api/crowds/plaza").json()["members"][4]["id"]
    before = path.read_bytes()
    for body in ({"values": {"en-en": True}}, {"values": {"en-en": "31"}}, {"values": {"en-en": -5}},
                 {"values": {"en-en": 1e-300}}, {"values": {"nose": 31}}, {"value": {"en-en": 31}}):
        r = client.put(f"/api/crowds/plaza/members/{member_id}", json=body)
        assert r.status_code in (400, 422), (body, r.text)
        assert r.json()["error"], body
    r = client.post(f"/api/crowds/plaza/members/{member_id}/landmark", json={"landmark": "prn", "position": [0, 1]})
    assert r.status_code == 422 and "position" in r.json()["errors"]
    r = client.post("/api/crowds", json={"name": "half", "size": 2.5, "female": 50, "mix": {"3dfn-eur": 100}})
    assert r.status_code == 422 and "size" in r.json()["errors"]
    huge = b'{"values": {"en-en": 1' + b"0" * 400 + b"}}"  # valid JSON, no float can hold it
    r = client.put(f"/api/crowds/plaza/members/{member_id}", content=huge, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "values" in r.json()["errors"]
    r = client.post("/api/crowds", content=b'{"name": "nan", "size": 3, "mix": {"3dfn-eur": NaN}}',
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "mix" in r.json()["errors"] and r.json()["error"]
    assert path.read_bytes() == before
    assert not (root / "half").exists() and not (root / "nan").exists()


def test_a_new_crowds_gallery_is_served_as_written_and_rebuilt_after_an_edit(studio):
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    root, client = studio
    generate_crowd(CrowdSpec(name="fresh", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=2), root / "fresh",
                   formats=[], contact_sheet=False)
    gallery = root / "fresh" / "gallery.glb"
    before = (gallery.read_bytes(), gallery.stat().st_mtime_ns)
    assert client.get("/api/crowds/fresh/gallery.glb").content == before[0]
    assert gallery.stat().st_mtime_ns == before[1]  # current: not rebuilt
    member_id = client.get("/api/crowds/fresh").json()["members"][0]["id"]
    client.put(f"/api/crowds/fresh/members/{member_id}", json={"values": {"al-al": 40.0}})
    assert client.get("/api/crowds/fresh/gallery.glb").content != before[0]  # the edit shows in the gallery


def test_only_its_own_page_may_change_anything(studio):
    root, client = studio
    path = root / "plaza" / "crowd.json"
    member_id = client.get("/api/crowds/plaza").json()["members"][5]["id"]
    before = path.read_bytes()
    url = f"/api/crowds/plaza/members/{member_id}"
    body = {"values": {"en-en": 33.3}}
    r = client.put(url, json=body, headers={"Host": "attacker.example:8765"})  # DNS rebinding
    assert r.status_code == 400 and "Host" in r.json()["error"]
    r = client.put(url, json=body, headers={"Origin": "http://attacker.example"})
    assert r.status_code == 403
    # A costly read started by another site's page (an <img> on a download) is refused too.
    r = client.get(f"{url}/download", headers={"Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 403
    assert client.get(f"{url}/download", headers={"Sec-Fetch-Site": "same-origin"}).status_code == 200
    r = client.put(url, content=json.dumps(body), headers={"Content-Type": "text/plain"})  # a "simple" cross-site post
    assert r.status_code == 415
    r = client.put(url, content=b'{"values": {"en-en": 33.3}, "pad": "' + b"x" * (2 << 20) + b'"}',
                   headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert path.read_bytes() == before
    page = client.get("/api/state")
    assert page.headers["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in page.headers["content-security-policy"]
    r = client.put(url, json=body, headers={"Origin": "http://127.0.0.1:9999"})  # another local server's page
    assert r.status_code == 403 and path.read_bytes() == before
    ok = client.put(url, json=body, headers={"Origin": "http://127.0.0.1"})  # the studio's own page
    assert ok.status_code == 200 and path.read_bytes() != before


def test_two_studios_on_one_folder_lose_no_edit(studio):
    from concurrent.futures import ThreadPoolExecutor

    root, client = studio
    other = TestClient(create_app(root), base_url="http://127.0.0.1")  # a second server process's view
    ids = [m["id"] for m in client.get("/api/crowds/plaza").json()["members"]]
    for round_ in range(3):
        # Each member is edited by one of the two servers, at the same time as the others.
        edits = [((client, other)[k % 2], member_id, 30.0 + round_ + k / 10) for k, member_id in enumerate(ids)]
        with ThreadPoolExecutor(len(edits)) as pool:
            answers = list(pool.map(lambda e: e[0].put(f"/api/crowds/plaza/members/{e[1]}",
                                                       json={"values": {"en-ex_l": e[2]}}).status_code, edits))
        assert answers == [200] * len(edits)
        doc = json.loads((root / "plaza" / "crowd.json").read_text())
        k = doc["measurement_set"]["ids"].index("en-ex_l")
        saved = {m["id"]: m["requested_mm"][k] for m in doc["members"]}
        assert saved == pytest.approx({member_id: value for _c, member_id, value in edits}), round_


def test_a_generation_can_be_cancelled_and_leaves_nothing(studio):
    root, client = studio
    job = client.post("/api/crowds", json={"name": "big", "size": 3000, "female": 50,
                                           "mix": {"3dfn-eur": 100}, "seed": 1}).json()["job"]
    assert client.delete(f"/api/jobs/{job}").status_code == 200
    for _step in range(600):  # poll until the job stops (a step count, not a clock)
        state = client.get(f"/api/jobs/{job}").json()
        if state["state"] != "running":
            break
        time.sleep(0.05)
    assert state["state"] == "cancelled", state
    assert not (root / "big").exists()
    assert client.delete("/api/jobs/nope").status_code == 404


def test_a_studio_served_beyond_loopback_admits_only_its_token(studio):
    root, _client = studio
    remote = TestClient(create_app(root, host="0.0.0.0", token="s3cret-token"), base_url="http://192.0.2.7:8765")
    assert remote.get("/api/state").status_code == 401
    assert remote.get("/api/state", params={"token": "guess"}).status_code == 401
    opened = remote.get("/api/state", params={"token": "s3cret-token"})  # the printed URL
    assert opened.status_code == 200 and "HttpOnly" in opened.headers["set-cookie"]
    assert remote.get("/api/state").status_code == 200  # the cookie carries it from now on
    assert TestClient(create_app(root, host="0.0.0.0", token="s3cret-token"),
                      base_url="http://192.0.2.7:8765").get("/api/state").status_code == 401


def test_missing_things_are_404_with_a_message(studio):
    _root, client = studio
    for url in ("/api/crowds/nope", "/api/crowds/plaza/members/crowd_9999", "/api/jobs/nope", "/api/no-such-route"):
        r = client.get(url)
        assert r.status_code == 404 and r.json()["error"], (url, r.text)
    r = client.patch("/api/crowds/plaza", json={})
    assert r.status_code == 405 and r.json()["error"]


def test_a_studio_killed_during_a_save_leaves_a_loadable_crowd(studio, tmp_path):
    """kill -9 of a real studio process at several moments of a PUT: crowd.json is the old
    crowd or the new one, never half of either."""
    import os
    import shutil
    import signal
    import socket
    import subprocess
    import sys
    import threading

    import httpx

    root, _client = studio
    crowd_root = tmp_path / "crowds"
    shutil.copytree(root / "plaza", crowd_root / "plaza")
    start = Crowd.load(crowd_root / "plaza")
    previous = start.requested[0, start.measurement_ids.index("ch-ch")]
    for delay_steps in (0, 3, 8, 15, 30):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        proc = subprocess.Popen([sys.executable, "-m", "crowdface.cli", "studio", str(crowd_root), "--port", str(port)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ})
        base = f"http://127.0.0.1:{port}"
        for _step in range(400):  # until it answers
            try:
                member = httpx.get(f"{base}/api/crowds/plaza", timeout=1).json()["members"][0]["id"]
                break
            except (httpx.HTTPError, ValueError, KeyError):
                time.sleep(0.05)
        def save(value=55.0 + delay_steps, url=f"{base}/api/crowds/plaza/members/{member}"):
            try:
                httpx.put(url, json={"values": {"ch-ch": value}}, timeout=30)
            except httpx.HTTPError:
                pass  # the server is killed under it: that is the point

        threading.Thread(target=save, daemon=True).start()
        time.sleep(0.005 * delay_steps)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        crowd = Crowd.load(crowd_root / "plaza")  # never half-written: it loads ...
        value = crowd.requested[0, crowd.measurement_ids.index("ch-ch")]
        assert value in (55.0 + delay_steps, previous)  # ... as the crowd before the save, or after it
        previous = value


def test_a_typed_extreme_is_limited_to_the_plausible_range_unless_asked_for(studio):
    root, client = studio
    member_id = client.get("/api/crowds/plaza").json()["members"][2]["id"]
    view = client.put(f"/api/crowds/plaza/members/{member_id}", json={"values": {"n-gn": 300.0}}).json()
    row = {r["id"]: r for r in view["measurements"]}["n-gn"]
    limit = row["norm"]["mean"] + 4 * row["norm"]["sd"]
    assert row["requested"] == pytest.approx(limit, abs=1e-3) and "limited to" in view["limited"]["n-gn"]
    view = client.put(f"/api/crowds/plaza/members/{member_id}", json={"values": {"n-gn": 300.0},
                                                                       "allow_extreme": True}).json()
    assert {r["id"]: r for r in view["measurements"]}["n-gn"]["requested"] == 300.0 and not view["limited"]
    client.post(f"/api/crowds/plaza/members/{member_id}/reset", json={"ids": ["n-gn"]})



def folder_listing(folder):
    """Every file of a folder with its size and modification time: what 'unchanged' means here."""
    return sorted((str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in folder.rglob("*") if p.is_file())


def test_a_member_downloads_as_its_export_writes_it_and_its_crowd_folder_stays(studio, tmp_path):
    import io
    import zipfile

    from crowdface.pipeline import export_meshes

    root, client = studio
    folder = root / "plaza"
    listing, doc = folder_listing(folder), (folder / "crowd.json").read_bytes()
    member_id = client.get("/api/crowds/plaza").json()["members"][3]["id"]
    url = f"/api/crowds/plaza/members/{member_id}/download"
    glb = client.get(url)
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    assert glb.headers["content-disposition"] == f'attachment; filename="plaza-{member_id}.glb"'
    assert glb.headers["x-units"] == "m" and client.get(url, params={"format": "glb"}).content == glb.content
    zips = {}
    for fmt, units in (("obj", "mm"), ("usd", "m")):
        r = client.get(url, params={"format": fmt})
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip" and r.headers["x-units"] == units
        assert r.headers["content-disposition"] == f'attachment; filename="plaza-{member_id}-{fmt}.zip"'
        zips[fmt] = zipfile.ZipFile(io.BytesIO(r.content))
    assert sorted(zips["usd"].namelist())[0::2] == [f"meshes/{member_id}.usdc", "meshes/landmarks_usd.json"]
    obj_names = sorted(zips["obj"].namelist())
    assert obj_names[:2] == ["meshes/crowd.mtl", f"meshes/{member_id}.obj"] and obj_names[3] == "meshes/landmarks_obj.json"
    texture = obj_names[2]
    assert f"map_Kd {texture.removeprefix('meshes/')}" in zips["obj"].read("meshes/crowd.mtl").decode()
    r = client.get(url, params={"format": "fbx"})
    assert r.status_code == 422 and "format" in r.json()["errors"]
    assert client.get("/api/crowds/plaza/members/crowd_9999/download").status_code == 404
    assert folder_listing(folder) == listing and (folder / "crowd.json").read_bytes() == doc
    # Byte for byte what the crowd's export writes for this member, with the options it records.
    crowd = Crowd.load(folder)
    export_meshes(crowd, tmp_path, formats=["glb", "obj"], gallery=False, contact_sheet=False,
                  **(crowd.exports.options() if crowd.exports else {}))
    meshes = tmp_path / "meshes"
    assert glb.content == (meshes / f"{member_id}.glb").read_bytes()
    for name in (f"meshes/{member_id}.obj", texture, "meshes/landmarks_obj.json"):
        assert zips["obj"].read(name) == (tmp_path / name).read_bytes(), name


def test_a_downloaded_member_glb_passes_the_khronos_validator(studio, tmp_path):
    from conftest import validator_reports

    _root, client = studio
    member_id = client.get("/api/crowds/plaza").json()["members"][0]["id"]
    path = tmp_path / "member.glb"
    path.write_bytes(client.get(f"/api/crowds/plaza/members/{member_id}/download").content)
    [report] = validator_reports(path)
    assert (report["errors"], report["warnings"]) == (0, 0), report


def test_a_crowd_downloads_as_one_zip_with_progress_served_once(studio, tmp_path):
    import zipfile

    root, client = studio
    folder = root / "plaza"
    listing, doc = folder_listing(folder), (folder / "crowd.json").read_bytes()
    work = client.app.state.studio.work_dir
    job = client.post("/api/crowds/plaza/download", json={"formats": ["obj"]}).json()["job"]
    state = wait_for(client, job)
    assert state["state"] == "done", state
    assert any("deformed and written" in m for m in state["messages"]) and "zipped" in state["messages"][-1]
    assert (state["download"], state["filename"]) == (f"/api/jobs/{job}/download", "plaza-obj.zip")
    r = client.get(state["download"])
    assert r.status_code == 200 and r.headers["content-disposition"] == 'attachment; filename="plaza-obj.zip"'
    assert len(r.content) == state["bytes"]
    (tmp_path / "plaza.zip").write_bytes(r.content)
    with zipfile.ZipFile(tmp_path / "plaza.zip") as archive:
        names = archive.namelist()
        archive.extractall(tmp_path / "out")
    assert all(name.startswith("plaza/") for name in names)
    unzipped = Crowd.load(tmp_path / "out" / "plaza")  # a whole crowd folder: crowd.json with its exports record
    assert unzipped.exports.formats == ("obj",) and unzipped.ids == Crowd.load(folder).ids
    assert {f"plaza/meshes/{mid}.obj" for mid in unzipped.ids} | {"plaza/measurements.csv", "plaza/gallery.glb",
                                                                   "plaza/meshes/crowd.mtl"} <= set(names)
    # Served once: then gone, from the disk too.
    again = client.get(state["download"])
    assert again.status_code == 404 and "served once" in again.json()["error"]
    assert "download" not in client.get(f"/api/jobs/{job}").json() and not (work / job).exists()
    assert folder_listing(folder) == listing and (folder / "crowd.json").read_bytes() == doc
    for url in ("/api/jobs/nope/download", "/api/crowds/nope/download"):
        r = client.get(url) if "jobs" in url else client.post(url, json={"formats": ["obj"]})
        assert r.status_code == 404 and r.json()["error"], url
    r = client.post("/api/crowds/plaza/download", json={"formats": ["fbx"]})
    assert r.status_code == 422 and "formats" in r.json()["errors"]


def test_a_newer_download_replaces_the_zip_and_a_cancelled_one_leaves_nothing(studio):
    root, client = studio
    work = client.app.state.studio.work_dir
    first = client.post("/api/crowds/plaza/download", json={"formats": ["obj"]}).json()["job"]
    assert wait_for(client, first)["state"] == "done" and any((work / first).iterdir())
    second = client.post("/api/crowds/plaza/download", json={"formats": ["obj"]}).json()["job"]
    assert wait_for(client, second)["state"] == "done"
    r = client.get(f"/api/jobs/{first}/download")
    assert r.status_code == 404 and "newer download" in r.json()["error"] and not (work / first).exists()
    cancelled = client.post("/api/crowds/plaza/download", json={"formats": ["obj"]}).json()["job"]
    assert client.delete(f"/api/jobs/{cancelled}").status_code == 200
    assert wait_for(client, cancelled)["state"] == "cancelled" and not (work / cancelled).exists()
    r = client.get(f"/api/jobs/{cancelled}/download")
    assert r.status_code == 404 and "cancelled" in r.json()["error"]
    assert (work / second).is_dir()  # not fetched yet: kept
    # A studio starting removes what studios that are no longer running left, not a running one's.
    leftover = root / ".crowdface-studio" / "a-dead-studio"
    (leftover / "job").mkdir(parents=True)
    (leftover / "job" / "plaza.zip").write_bytes(b"PK")
    assert "plaza" in TestClient(create_app(root), base_url="http://127.0.0.1").get("/api/state").json()["crowds"]
    assert not leftover.exists() and (work / second).is_dir()
    assert ".crowdface-studio" not in client.get("/api/state").json()["crowds"]


def test_the_sampled_face_is_the_member_as_drawn(studio):
    root, client = studio
    path = root / "plaza" / "crowd.json"
    member_id = client.get("/api/crowds/plaza").json()["members"][4]["id"]
    url = f"/api/crowds/plaza/members/{member_id}"

    def mesh(**params):
        return np.frombuffer(client.get(f"{url}/mesh", params=params).content, np.float32)

    client.post(f"{url}/reset", json={})  # the whole member as drawn
    assert np.array_equal(mesh(sampled="true"), mesh())
    sampled = {r["id"]: r["sampled"] for r in client.get(url).json()["measurements"]}
    client.put(url, json={"values": {"n-gn": sampled["n-gn"] + 6.0}})
    before = path.read_bytes()
    edited, drawn = mesh(), mesh(sampled="true")
    assert len(drawn) == len(edited) and np.abs(drawn - edited).max() > 1.0  # the edit moved the chin
    assert path.read_bytes() == before  # a read
    assert client.get(f"{url}/mesh", params={"sampled": "maybe"}).status_code == 422
    client.post(f"{url}/reset", json={})


def tiled(crowd: Crowd, size: int) -> Crowd:
    """A crowd of `size` members repeating `crowd`'s, ids made unique: a large crowd without its solves."""
    from dataclasses import replace

    rows = np.arange(size) % len(crowd)
    arrays = {name: getattr(crowd, name)[rows] for name in ("rerolls", "landmarks", "sampled", "requested", "achieved",
                                                            "body_requested", "body_achieved", "body_controls",
                                                            "nuance", "ages")}
    return replace(crowd, ids=tuple(f"crowd_{k + 1:05d}" for k in range(size)),
                   sexes=tuple(crowd.sexes[k] for k in rows),
                   member_populations=tuple(crowd.member_populations[k] for k in rows), **arrays)


def test_the_overview_gives_every_members_value_and_norm(studio):
    root, client = studio
    members = client.get("/api/crowds/plaza").json()["members"]
    face = client.get("/api/crowds/plaza/overview", params={"measure": "n-gn"}).json()
    body = client.get("/api/crowds/plaza/overview", params={"measure": "weight"}).json()
    assert face["measure"] == {"id": "n-gn", "name": "morphological facial height", "unit": "mm"}
    assert body["measure"]["unit"] == "kg" and [m["id"] for m in face["members"]] == [m["id"] for m in members]
    for k in (1, 4):
        view = client.get(f"/api/crowds/plaza/members/{members[k]['id']}").json()
        expected = [({r["id"]: r for r in view["measurements"]}["n-gn"], face["members"][k]),
                    ({r["id"]: r for r in view["body"]["measures"]}["weight"], body["members"][k])]
        for row, shown in expected:
            assert (shown["value"], shown["norm_mean"], shown["norm_sd"]) == (row["requested"], row["norm"]["mean"],
                                                                             row["norm"]["sd"])
            assert shown["achieved"] == pytest.approx(row["achieved"], abs=1e-3)
            assert shown["z"] == pytest.approx((row["requested"] - row["norm"]["mean"]) / row["norm"]["sd"])
            assert (shown["sex"], shown["population"], shown["age_years"]) == (view["sex"], view["population"],
                                                                               view["age_years"])
    r = client.get("/api/crowds/plaza/overview", params={"measure": "nose"})
    assert r.status_code == 404 and "'nose'" in r.json()["error"]
    r = client.get("/api/crowds/plaza/overview")
    assert r.status_code == 422 and "measure" in r.json()["errors"]
    # A crowd of 5,000 answers well inside a second (the studio's largest; once in the cache).
    studio_state = client.app.state.studio
    crowd = studio_state.load("plaza")
    studio_state.remember("plaza", tiled(crowd, 5000))
    try:
        large = client.get("/api/crowds/plaza/overview", params={"measure": "stature"})
    finally:
        studio_state.remember("plaza", crowd)
    assert large.status_code == 200 and len(large.json()["members"]) == 5000


def test_the_gallery_is_revalidated_by_its_etag(studio):
    _root, client = studio
    first = client.get("/api/crowds/plaza/gallery.glb")
    assert first.status_code == 200 and first.headers["cache-control"] == "no-cache"
    etag = first.headers["etag"]
    assert first.headers["last-modified"]
    unchanged = client.get("/api/crowds/plaza/gallery.glb", headers={"If-None-Match": etag})
    assert unchanged.status_code == 304 and unchanged.content == b"" and unchanged.headers["etag"] == etag
    member_id = client.get("/api/crowds/plaza").json()["members"][5]["id"]
    view = client.put(f"/api/crowds/plaza/members/{member_id}", json={"values": {"al-al": 38.0}}).json()
    changed = client.get("/api/crowds/plaza/gallery.glb", headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag and changed.content != first.content
    client.post(f"/api/crowds/plaza/members/{member_id}/reset", json={"ids": ["al-al"]})
    assert view["id"] == member_id


def test_a_rebuilt_gallery_is_the_exports_clustered_as_the_crowd_was(studio, tmp_path):
    from crowdface.crowd import CrowdSpec
    from crowdface.exchange.gltf import read_glb
    from crowdface.pipeline import export_meshes, generate_crowd

    root, client = studio
    generate_crowd(CrowdSpec(name="clustered", size=4, female_percent=50, mix={"3dfn-eur": 100}, seed=3),
                   root / "clustered", formats=[], contact_sheet=False, gallery_clusters=2)
    member_id = client.get("/api/crowds/clustered").json()["members"][0]["id"]
    client.put(f"/api/crowds/clustered/members/{member_id}", json={"values": {"al-al": 40.0}})
    rebuilt = client.get("/api/crowds/clustered/gallery.glb").content
    gltf, _blob = read_glb(rebuilt)
    assert "EXT_mesh_gpu_instancing" in gltf["extensionsRequired"] and gltf["extras"]["clustered"]["members"] == 4
    crowd = Crowd.load(root / "clustered")
    export_meshes(crowd, tmp_path, formats=[], gallery=True, contact_sheet=False, **crowd.exports.options())
    assert rebuilt == (tmp_path / "gallery.glb").read_bytes()


def test_a_coarser_gallery_is_served_beside_the_crowds_own(studio):
    """The page asks large crowds for level 2 (10 % of the triangles): it comes from the
    studio's own folder, with the same busts in fewer triangles; the crowd's file is untouched."""
    from crowdface.exchange.topology import LOD_RATIOS

    root, client = studio
    own = client.get("/api/crowds/plaza/gallery.glb").content
    kept = (root / "plaza" / "gallery.glb").read_bytes()
    coarse = client.get("/api/crowds/plaza/gallery.glb?lod=2")
    assert coarse.status_code == 200 and coarse.content[:4] == b"glTF"

    def triangles(glb: bytes) -> int:
        doc = json.loads(glb[20:20 + int.from_bytes(glb[12:16], "little")])
        return sum(doc["accessors"][p["indices"]]["count"] // 3 for m in doc["meshes"] for p in m["primitives"])

    ratio = triangles(coarse.content) / triangles(own)
    assert abs(ratio - LOD_RATIOS[2]) < 0.02, ratio
    assert (root / "plaza" / "gallery.glb").read_bytes() == kept
    assert not list((root / "plaza").glob("*lod*"))
    again = client.get("/api/crowds/plaza/gallery.glb?lod=2", headers={"If-None-Match": coarse.headers["etag"]})
    assert again.status_code == 304
    bad = client.get("/api/crowds/plaza/gallery.glb?lod=7")
    assert bad.status_code == 422 and "lod" in bad.json()["errors"]


def test_a_gallery_rebuild_holds_back_no_other_crowds_edit(studio, monkeypatch):
    """A stale gallery is rebuilt under its own crowd's lock: while one crowd's rebuild runs
    (here held at its start), another crowd's edit is saved."""
    import threading

    import crowdface.pipeline as pipeline
    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    root, _client = studio
    for name in ("slowgallery", "busy"):
        generate_crowd(CrowdSpec(name=name, size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=3), root / name,
                       formats=[], contact_sheet=False)
    rebuilding, release = threading.Event(), threading.Event()
    export = pipeline.export_meshes

    def held_export(*args, **kwargs):
        rebuilding.set()
        release.wait(120)
        return export(*args, **kwargs)

    monkeypatch.setattr(pipeline, "export_meshes", held_export)
    client = TestClient(create_app(root), base_url="http://127.0.0.1")
    slow_id = client.get("/api/crowds/slowgallery").json()["members"][0]["id"]
    busy_id = client.get("/api/crowds/busy").json()["members"][0]["id"]
    assert client.put(f"/api/crowds/slowgallery/members/{slow_id}", json={"values": {"al-al": 39.0}}).status_code == 200
    answers = {}
    gallery = threading.Thread(target=lambda: answers.update(gallery=client.get("/api/crowds/slowgallery/gallery.glb")))
    edit = threading.Thread(target=lambda: answers.update(edit=client.put(f"/api/crowds/busy/members/{busy_id}",
                                                                          json={"values": {"al-al": 38.0}})))
    gallery.start()
    try:
        assert rebuilding.wait(120), "the stale gallery was not rebuilt"
        edit.start()
        edit.join(120)  # a guard against a hung suite, not a speed limit: the edit waits on no rebuild
        saved_beside_rebuild = not edit.is_alive()
    finally:
        release.set()
        gallery.join(120)
        edit.join(120)
    assert saved_beside_rebuild, "the other crowd's edit waited for the rebuild"
    assert answers["edit"].status_code == 200 and answers["gallery"].status_code == 200
    busy = Crowd.load(root / "busy")
    assert abs(busy.requested[0, busy.measurement_ids.index("al-al")] - 38.0) < 0.05


def test_ended_jobs_past_the_newest_are_forgotten_with_their_files(studio, monkeypatch):
    import crowdface.studio.app as app_module

    _root, client = studio
    monkeypatch.setattr(app_module, "JOBS_KEPT", 2)
    server = client.app.state.studio

    def leaves_a_file(job, _progress):
        job.folder.mkdir(parents=True)
        (job.folder / "left.txt").write_text("a job's file")

    jobs = []
    for _ in range(4):
        jobs.append(server.start_job("download", "plaza", leaves_a_file))
        assert wait_for(client, jobs[-1])["state"] == "done"
    # Each start forgets all but the newest two ended jobs: at the fourth, the first went, files and all.
    assert client.get(f"/api/jobs/{jobs[0]}").status_code == 404
    assert not (server.work_dir / jobs[0]).exists()
    for kept in jobs[1:]:
        assert client.get(f"/api/jobs/{kept}").json()["state"] == "done"
        assert (server.work_dir / kept / "left.txt").exists()


def test_a_crowd_folder_linked_to_another_file_system_gets_its_gallery_rebuilt(studio):
    import os
    import shutil
    import tempfile
    from pathlib import Path

    from crowdface.crowd import CrowdSpec
    from crowdface.pipeline import generate_crowd

    root, client = studio
    elsewhere = Path("/dev/shm")
    if not elsewhere.is_dir() or os.stat(elsewhere).st_dev == os.stat(root).st_dev:
        pytest.skip("no second file system (/dev/shm) here")
    folder = tempfile.mkdtemp(dir=elsewhere, prefix="crowdface-test-")
    target = Path(folder) / "linked"
    try:
        generate_crowd(CrowdSpec(name="linked", size=2, female_percent=50, mix={"3dfn-eur": 100}, seed=5), target,
                       formats=[], contact_sheet=False)
        (root / "linked").symlink_to(target, target_is_directory=True)
        before = (target / "gallery.glb").read_bytes()
        member_id = client.get("/api/crowds/linked").json()["members"][0]["id"]
        assert client.put(f"/api/crowds/linked/members/{member_id}", json={"values": {"al-al": 40.0}}).status_code == 200
        r = client.get("/api/crowds/linked/gallery.glb")
        assert r.status_code == 200, r.text
        assert r.content != before and r.content == (target / "gallery.glb").read_bytes()
        assert not list(target.glob(".crowdface-gallery-*"))  # its staging folder went with the rename
    finally:
        (root / "linked").unlink(missing_ok=True)
        shutil.rmtree(folder, ignore_errors=True)
