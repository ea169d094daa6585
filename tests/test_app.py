"""Web app: API round trips and bad requests (TestClient), then end to end in headless
Chromium as a person would use it: the viewer, a short game played by clicking, the stored
result and the stats page, with screenshots."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from bpp3d.app.server import create_app  # noqa: E402

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
def SHOTS(tmp_path):
    """Screenshots go to $BPP3D_SCREENSHOTS when set (to look at them), else the test's tmp."""
    d = os.environ.get("BPP3D_SCREENSHOTS")
    if d:
        os.makedirs(d, exist_ok=True)
        return __import__("pathlib").Path(d)
    return tmp_path


FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture
def client(tmp_path):
    return TestClient(create_app(str(tmp_path / "games.db")))


def _play_out(c, g):
    while not g["done"]:
        o, x, y = np.argwhere(np.array(g["mask"]))[0]
        r = c.post(f"/api/games/{g['id']}/move", json={"o": int(o), "x": int(x), "y": int(y)})
        assert r.status_code == 200, r.text
        g = r.json()
    return g


def test_health_and_pages(client):
    assert client.get("/api/health").json() == {"ok": True}
    for page in ("/viewer", "/play", "/stats", "/static/common.js", "/static/plotly.min.js"):
        assert client.get(page).status_code == 200, page
    assert client.get("/static/nope.js").status_code == 404


def test_policies_list_the_shipped_model_and_the_heuristics(client):
    p = client.get("/api/policies").json()
    assert "pretrained:rs-10" in p["policies"] and "br" in p["policies"]
    assert p["default"]["10"] == "pretrained:rs-10" and p["default"]["20"] == "br"
    assert p["default"]["100"] == "pretrained:rs-100" and "pretrained:rs-100" in p["policies"]
    r = client.post("/api/games", json={"player": "p", "resolution": 10,
                                        "policy": "pretrained:rs-100"})
    assert r.status_code == 422 and "100×100×100" in r.json()["detail"]
    g = client.post("/api/games", json={"player": "p", "seed": 1, "length": 3,
                                        "policy": "dblf"}).json()
    assert g["policy"] == "dblf"
    g = client.post("/api/games", json={"player": "p", "resolution": 20, "length": 3,
                                        "policy": "pretrained:rs-10"})  # on its lattice
    assert g.status_code == 200 and g.json()["policy"] == "pretrained:rs-10"


def test_game_round_trip_and_stats(client):
    g = client.post("/api/games", json={"player": "ann", "seed": 4, "length": 6}).json()
    assert g["placed"] == 0 and len(g["items"]) == 1 and not g["done"]
    g = _play_out(client, g)
    res = g["result"]
    assert res["human"]["items"] == g["placed"] and res["ai"]["items"] >= 1
    assert res["winner"] in ("human", "ai", "even")
    rec = client.get(f"/api/games/{g['id']}/record").json()
    assert rec["player"] == "ann" and rec["human_items"] == g["placed"]
    assert rec["ai_util"] == pytest.approx(res["ai"]["utilization"])
    s = client.get("/api/stats").json()
    assert s["games"] == 1 and s["human_wins"] + s["ai_wins"] + s["evens"] == 1
    # the same sequence packed again by the AI gives the same result (deterministic policy)
    g2 = _play_out(client, client.post("/api/games", json={"player": "bob", "seed": 4,
                                                           "length": 6}).json())
    assert g2["result"]["ai"]["utilization"] == res["ai"]["utilization"]


def test_game_survives_an_app_restart(tmp_path):
    db = str(tmp_path / "g.db")
    c1 = TestClient(create_app(db))
    g = c1.post("/api/games", json={"player": "cy", "seed": 2}).json()
    o, x, y = np.argwhere(np.array(g["mask"]))[0]
    g = c1.post(f"/api/games/{g['id']}/move", json={"o": int(o), "x": int(x),
                                                     "y": int(y)}).json()
    c2 = TestClient(create_app(db))
    assert c2.get(f"/api/games/{g['id']}").json()["placements"] == g["placements"]


def test_bad_requests_get_4xx_with_a_message(client):
    def detail(r, status):
        assert r.status_code == status, r.text
        assert isinstance(r.json()["detail"], str) and r.json()["detail"]

    detail(client.get("/api/games/unknown"), 404)
    detail(client.post("/api/games/unknown/move", json={"o": 0, "x": 0, "y": 0}), 404)
    detail(client.post("/api/games", json={"player": ""}), 422)
    detail(client.post("/api/games", json={"player": "x", "resolution": 7}), 422)
    detail(client.post("/api/games", json={"player": "x", "length": "ten"}), 422)
    detail(client.post("/api/games", json={"player": "x", "policy": "nope"}), 422)
    detail(client.post("/api/games", content=b"{"), 400)
    detail(client.post("/api/games", content=b"[1]"), 400)
    g = client.post("/api/games", json={"player": "x", "seed": 0}).json()
    m = np.array(g["mask"])
    o, x, y = np.argwhere(m == 0)[0]
    detail(client.post(f"/api/games/{g['id']}/move", json={"o": int(o), "x": int(x),
                                                           "y": int(y)}), 409)
    detail(client.post(f"/api/games/{g['id']}/move", json={"o": 0, "x": 99, "y": 0}), 422)
    detail(client.post(f"/api/games/{g['id']}/move", json={"o": "a", "x": 0, "y": 0}), 422)
    detail(client.post("/api/placements", content=b"not json"), 400)
    detail(client.post("/api/placements", content=b'{"bin": [10, 10, 10]}'), 400)
    detail(client.post("/api/placements", content=b"\xff\xfe"), 400)
    detail(client.post("/api/placements", content=b""), 400)
    overlap = {"bin": [10, 10, 10], "placements": [{"pos": [0, 0, 0], "size": [2, 2, 2]},
                                                    {"pos": [1, 1, 0], "size": [2, 2, 2]}]}
    detail(client.post("/api/placements", content=json.dumps(overlap).encode()), 400)
    detail(client.get("/api/live/p1"), 404)  # no planning service configured
    assert client.get("/api/health").status_code == 200


def test_live_pallet_from_the_planning_service(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "bpp3d.cli", "serve", "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = int(proc.stdout.readline().split()[1])
        from bpp3d.service.client import ServiceClient

        with ServiceClient(port=port) as s:
            s.call("open", pallet="L1", bin_cm=[100, 100, 100], cell_cm=10)
            p = s.call("plan", pallet="L1", items_cm=[[30, 20, 10]])
            s.call("place", pallet="L1", item_cm=[30, 20, 10], pos_cm=p["pos_cm"],
                   orientation=p["orientation"])
        c = TestClient(create_app(str(tmp_path / "g.db"), service=f"127.0.0.1:{port}"))
        b = c.get("/api/live/L1").json()["bins"][0]
        assert b["bin"] == [100, 100, 100] and len(b["placements"]) == 1
        with ServiceClient(port=port) as s:  # a weighed box: its kg reaches the viewer
            p = s.call("plan", pallet="L1", items_cm=[[30, 20, 10]], items_kg=[4.5])
            s.call("place", pallet="L1", item_cm=[30, 20, 10], pos_cm=p["pos_cm"],
                   orientation=p["orientation"], kg=4.5, max_load_kg=2)
        b = c.get("/api/live/L1").json()["bins"][0]
        assert "kg" not in b["placements"][0]
        assert (b["placements"][1]["kg"], b["placements"][1]["max_load_kg"]) == (4.5, 2)
        assert c.get("/api/live/none").status_code == 404
    finally:
        proc.terminate()
        proc.wait(30)


def test_render_cli(tmp_path):
    f = tmp_path / "p.jsonl"
    r = subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--policy", "dblf",
                        "--dataset", "rs", "--episodes", "2", "--save-placements", str(f)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    png = tmp_path / "bin.png"
    r = subprocess.run([sys.executable, "-m", "bpp3d.cli", "render", str(f), "--index", "1",
                        "-o", str(png)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{broken\n")
    for args in ([str(bad), "-o", str(tmp_path / "x.png")],
                 [str(f), "--index", "9", "-o", str(tmp_path / "y.png")]):
        r = subprocess.run([sys.executable, "-m", "bpp3d.cli", "render", *args],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "y.png").exists()


# ---------------------------------------------------------------------------- the browser
@pytest.fixture(scope="module")
def live_app(tmp_path_factory):
    import uvicorn

    db = str(tmp_path_factory.mktemp("app") / "games.db")
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(db), log_level="warning"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    for _ in range(200):
        if server.started:
            break
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    t.join(10)


@pytest.fixture(scope="module")
def page(live_app):
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        pg = browser.new_page(viewport={"width": 1300, "height": 900})
        yield pg
        browser.close()


def test_browser_viewer(page, live_app, tmp_path):
    f = tmp_path / "p.jsonl"
    r = subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--policy", "bph",
                        "--dataset", "rs", "--episodes", "2", "--save-placements", str(f)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    n = len(json.loads(f.read_text().splitlines()[0])["placements"])
    page.goto(f"{live_app}/viewer")
    page.set_input_files("#file", str(f))
    page.wait_for_function("document.getElementById('step').textContent.includes('/')"
                           " && !document.getElementById('step').textContent.startsWith('0 /')")
    assert page.inner_text("#step") == f"{n} / {n}"
    page.click("#first")
    assert page.inner_text("#step") == f"0 / {n}"
    page.click("#next")
    page.click("#next")
    assert page.inner_text("#step") == f"2 / {n}"
    assert "size" in page.inner_text("#details")
    assert page.locator("#plot .main-svg").count() > 0  # plotly drew the scene
    page.screenshot(path=str(SHOTS(tmp_path) / "viewer.png"))
    # a broken file: a message on the page, and the page still works
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"bin": [10, 10, 10], "placements": [{"pos": [0, 0, 3], '
                   '"size": [1, 1, 1]}]}\n')
    page.set_input_files("#file", str(bad))
    page.wait_for_selector("#message.error")
    assert "floats" in page.inner_text("#message")


def test_browser_viewer_colours_by_weight_and_shows_the_load(page, live_app, tmp_path):
    """Colour by weight: a light and a heavy box get different colours, the heavy one the
    darker; the panel gives the total weight and the centre of mass, and a fragile box's
    limit."""
    f = tmp_path / "w.jsonl"
    f.write_text(json.dumps({"bin": [10, 10, 10], "placements": [
        {"pos": [0, 0, 0], "size": [2, 2, 2], "mass": 1},
        {"pos": [2, 0, 0], "size": [2, 2, 2], "mass": 3, "max_load": 1.5}]}) + "\n")
    page.goto(f"{live_app}/viewer")
    page.set_input_files("#file", str(f))
    page.wait_for_function("document.getElementById('step').textContent === '2 / 2'")
    # centre of mass: x = (1·1 + 3·3) / 4 = 2.5, y = z = 1
    assert page.inner_text("#load") == "4, centre of mass (2.5, 1.0, 1.0)"
    assert "carries at most" in page.inner_text("#details")  # box 1 is fragile
    light, heavy = page.evaluate("() => [weightColor(1, 3), weightColor(3, 3)]")
    assert light != heavy and heavy == "rgb(165, 15, 21)"
    first = "() => document.getElementById('plot').data[0].facecolor[0]"  # box 0's colour
    assert page.evaluate(first) != light  # by order: the palette
    page.select_option("#colour", "weight")
    assert page.evaluate(first) == light  # by weight (box 1 is the highlighted last box)
    trace = page.evaluate("""() => binTraces([10, 10, 10], [
        {pos: [0, 0, 0], size: [2, 2, 2], mass: 1},
        {pos: [2, 0, 0], size: [2, 2, 2], mass: 3}], 2, -1, 'weight')[0].facecolor""")
    assert trace[0] == light and trace[12] == heavy  # 12 triangles a box


def test_browser_game_by_clicking_then_stats(page, live_app, tmp_path):
    page.goto(f"{live_app}/play")
    page.fill("#player", "e2e")
    page.fill("#length", "5")
    page.fill("#seed", "11")
    page.wait_for_selector("#policy option[value='br']", state="attached")
    page.select_option("#policy", "br")
    page.click("#start")
    page.wait_for_selector(".cell.feasible")
    # an infeasible cell: the page says why and nothing is placed
    blocked = page.locator(".cell:not(.feasible)")
    if blocked.count():
        blocked.first.click()
        page.wait_for_selector("#message.error")
        assert "cannot go" in page.inner_text("#message")
        assert page.inner_text("#placed") == "0"
    clicks = 0
    while page.locator("#result").is_hidden():
        placed = int(page.inner_text("#placed"))
        page.locator(".cell.feasible").first.click()
        clicks += 1
        page.wait_for_function(f"+document.getElementById('placed').textContent > {placed}")
        assert clicks <= 5
    assert "AI" in page.inner_text("#winner")
    page.screenshot(path=str(SHOTS(tmp_path) / "game.png"), full_page=True)
    gid = page.evaluate("new URLSearchParams(location.search).get('game')")
    rec = json.loads(page.evaluate(f"fetch('/api/games/{gid}/record').then(r => r.text())"))
    assert rec["player"] == "e2e" and rec["human_items"] == clicks == 5 and rec["policy"] == "br"
    page.goto(f"{live_app}/stats")
    page.wait_for_function("document.getElementById('outcomes').textContent.includes('games')")
    assert page.inner_text("#outcomes").startswith("1 games")
    assert page.locator("#hist .main-svg").count() > 0
    page.screenshot(path=str(SHOTS(tmp_path) / "stats.png"))
    # an unknown game in the address bar: a message, not a blank page
    page.goto(f"{live_app}/play?game=doesnotexist")
    page.wait_for_selector("#message.error")
    assert "no game" in page.inner_text("#message")


def test_browser_follows_a_live_pallet(page, tmp_path):
    """The viewer shows a pallet of a running planning service and keeps up as boxes land."""
    import uvicorn

    from bpp3d.service.client import ServiceClient

    proc = subprocess.Popen([sys.executable, "-m", "bpp3d.cli", "serve", "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = None
    try:
        port = int(proc.stdout.readline().split()[1])
        server = uvicorn.Server(uvicorn.Config(
            create_app(str(tmp_path / "g.db"), service=f"127.0.0.1:{port}"), log_level="warning"))
        threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True).start()
        while not server.started:
            time.sleep(0.05)
        with ServiceClient(port=port) as s:
            s.call("open", pallet="LIVE", bin_cm=[100, 100, 100], cell_cm=10)

            def put(item):
                p = s.call("plan", pallet="LIVE", items_cm=[item])
                s.call("place", pallet="LIVE", item_cm=item, pos_cm=p["pos_cm"],
                       orientation=p["orientation"])

            put([30, 20, 10])
            page.goto(f"http://127.0.0.1:{sock.getsockname()[1]}/viewer")
            page.fill("#pallet", "LIVE")
            page.click("#live")
            page.wait_for_function("document.getElementById('step').textContent === '1 / 1'")
            put([20, 20, 20])
            put([40, 30, 20])
            page.wait_for_function("document.getElementById('step').textContent === '3 / 3'",
                                   timeout=10_000)
            assert "3 boxes" in page.inner_text("#message")
        page.fill("#pallet", "NOPE")
        page.click("#live")
        page.wait_for_selector("#message.error")
        assert "no open pallet" in page.inner_text("#message")
    finally:
        if server is not None:
            server.should_exit = True
        proc.terminate()
        proc.wait(30)


def test_app_cli_serves_and_refuses_bad_options(tmp_path):
    import urllib.request

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    proc = subprocess.Popen([sys.executable, "-m", "bpp3d.cli", "app", "--port", str(port),
                             "--db", str(tmp_path / "g.db")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(200):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health",
                                            timeout=1) as r:
                    assert json.loads(r.read()) == {"ok": True}
                    break
            except OSError:
                time.sleep(0.1)
        else:
            raise AssertionError("bpp3d app did not come up")
    finally:
        proc.terminate()
        proc.wait(30)
    r = subprocess.run([sys.executable, "-m", "bpp3d.cli", "app", "--db", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "is a directory" in r.stderr and "Traceback" not in r.stderr
