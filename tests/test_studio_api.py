import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from crowdface.crowd import Crowd
from crowdface.studio.app import create_app


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    root = tmp_path_factory.mktemp("studio")
    client = TestClient(create_app(root), base_url="http://127.0.0.1")
    r = client.post("/api/crowds", json={"name": "plaza", "size": 6, "female": 50, "sampler": "gaussian", "seed": 4,
                                         "mix": {"3dfn-eur": 50, "niosh2003-white": 50}})
    assert r.status_code == 200, r.text
    job = r.json()["job"]
    for _ in range(600):
        state = client.get(f"/api/jobs/{job}").json()
        if state["state"] != "running":
            break
        time.sleep(0.1)
    assert state["state"] == "done", state
    return root, client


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
    for _ in range(600):
        if client.get(f"/api/jobs/{r.json()['job']}").json()["state"] != "running":
            break
        time.sleep(0.1)
    crowd = Crowd.load(root / "tuned")
    assert (crowd.spec.truncate_sd, crowd.spec.asymmetry, crowd.faces.solver) == (2.0, 0.25, "thesis")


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

