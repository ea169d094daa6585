"""Planning service: protocol round trips, every kind of bad input, journal kill-and-restart,
concurrent clients, token, and the simulated cell end to end against a real server."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bpp3d.service.cell import CellConfig, DepthCamera, World, run_cell
from bpp3d.service.client import ServiceClient, ServiceError
from bpp3d.service.pallet import Pallet, PalletSpec
from bpp3d.service.server import MAX_LINE, PlanningService

BPP3D = [sys.executable, "-m", "bpp3d.cli"]


class Server:
    def __init__(self, *args):
        self.args = list(args)
        self.proc = subprocess.Popen(BPP3D + ["serve", "--port", "0", *self.args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line.startswith("listening"):
            err = self.proc.stderr.read()
            raise RuntimeError(f"server did not start: {line!r} {err}")
        self.port = int(line.split()[1])

    def client(self, **kw) -> ServiceClient:
        return ServiceClient("127.0.0.1", self.port, **kw)

    def kill(self, sig=signal.SIGKILL) -> None:
        self.proc.send_signal(sig)
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server("--journal", str(tmp_path_factory.mktemp("j") / "journal.db"))
    yield s
    s.kill(signal.SIGTERM)


def _open(c, pid, side=100, cell=10):
    return c.call("open", pallet=pid, bin_cm=[side] * 3, cell_cm=cell)


# ---------------------------------------------------------------------------- round trips
def test_round_trip(server):
    with server.client() as c:
        h = c.call("hello")
        assert h["service"] == "bpp3d" and h["policy"] == "bph"
        r = c.call("open", pallet="rt", bin_cm=[100, 100, 100], cell_cm=10,
                   pose={"origin_cm": [200, 50, 10], "yaw_deg": 90})
        assert r["grid"] == [10, 10, 10]
        placed = []
        for item in ([30, 20, 10], [20, 20, 20], [40, 30, 20]):
            p = c.call("plan", pallet="rt", items_cm=[item])
            assert set(p) >= {"pos_cm", "orientation", "size_cm", "cell", "decision_ms", "robot"}
            size = item if p["orientation"] == 0 else [item[1], item[0], item[2]]
            assert p["size_cm"] == size
            assert p["pos_cm"][:2] == [10 * p["cell"][0], 10 * p["cell"][1]]
            # the pose in the robot frame: rotate the centre by the yaw, shift by the origin
            cx = p["pos_cm"][0] + size[0] / 2
            cy = p["pos_cm"][1] + size[1] / 2
            assert p["robot"]["center_cm"][:2] == pytest.approx([200 - cy, 50 + cx])
            assert p["robot"]["yaw_deg"] == (90 + 90 * p["orientation"]) % 360
            q = c.call("place", pallet="rt", item_cm=item, pos_cm=p["pos_cm"],
                       orientation=p["orientation"])
            placed.append(p["pos_cm"])
            assert q["items"] == len(placed) and q["stable"] is True
        st_ = c.call("status", pallet="rt")
        assert [b["pos_cm"] for b in st_["boxes"]] == placed
        assert st_["utilization"] == pytest.approx((6000 + 8000 + 24000) / 1e6)
        assert "rt" in c.call("list")["pallets"]
        closed = c.call("close", pallet="rt")
        assert closed["items"] == 3
        assert c.request({"op": "status", "pallet": "rt"})["code"] == "no_pallet"


def test_request_id_is_echoed(server):
    with server.client() as c:
        assert c.request({"op": "hello", "id": 7})["id"] == 7
        assert c.request({"op": "nope", "id": "x"})["id"] == "x"


def test_lookahead_plan_places_the_first_item(server):
    with server.client() as c:
        _open(c, "la")
        items = [[50, 50, 30], [50, 50, 50], [20, 20, 10]]
        p = c.call("plan", pallet="la", items_cm=items)
        assert p["k"] == 3 and "search" in p
        size = items[0] if p["orientation"] == 0 else [50, 50, 30]
        assert p["size_cm"] == size
        # a per-request time budget stops the search after its first batch (8 simulations;
        # the server's default is 100)
        assert p["search"]["orders"] == 100
        q = c.call("plan", pallet="la", items_cm=items, time_budget_ms=0.001)
        assert q["search"]["orders"] == 8
        for bad in (-1, "fast", True, 1e9):
            r = c.request({"op": "plan", "pallet": "la", "items_cm": items, "time_budget_ms": bad})
            assert r["ok"] is False and r["code"] == "bad_request" and "time_budget_ms" in r["error"]
        c.call("close", pallet="la")


# ---------------------------------------------------------------------------- bad input
BAD = [
    (b"not json\n", "bad_json"),
    (b"[1, 2]\n", "bad_request"),
    (b"\xff\xfe\n", "bad_json"),
    (json.dumps({"op": "fly"}).encode() + b"\n", "unknown_op"),
    (json.dumps({"nop": 1}).encode() + b"\n", "unknown_op"),
    (json.dumps({"op": "plan", "pallet": "nope", "items_cm": [[1, 1, 1]]}).encode() + b"\n",
     "no_pallet"),
    (json.dumps({"op": "open", "pallet": "", "bin_cm": [1, 1, 1], "cell_cm": 1}).encode()
     + b"\n", "bad_request"),
    (json.dumps({"op": "open", "pallet": "b", "bin_cm": [100, 100], "cell_cm": 10}).encode()
     + b"\n", "bad_request"),
    (json.dumps({"op": "open", "pallet": "b", "bin_cm": [100, 100, 100], "cell_cm": 7})
     .encode() + b"\n", "bad_request"),
    (json.dumps({"op": "open", "pallet": "b", "bin_cm": [100, 100, 100], "cell_cm": 0})
     .encode() + b"\n", "bad_request"),
    (json.dumps({"op": "open", "pallet": "b", "bin_cm": [100, 100, 100], "cell_cm": 10,
                 "pose": [1]}).encode() + b"\n", "bad_request"),
]


@pytest.mark.parametrize("line,code", BAD)
def test_bad_line_gets_an_error_and_the_connection_stays(server, line, code):
    with server.client() as c:
        r = c.send_raw(line)
        assert r["ok"] is False and r["code"] == code and r["error"]
        assert c.call("hello")["ok"]


def test_line_over_64_kib(server):
    with server.client() as c:
        r = c.send_raw(b'{"op": "hello", "x": "' + b"a" * (MAX_LINE + 10) + b'"}\n')
        assert r["code"] == "too_long"
        assert c.call("hello")["ok"]  # the rest of the long line was dropped, nothing else
        # a line arriving in pieces just under the limit is fine
        pad = MAX_LINE - 40
        r = c.send_raw(b'{"op": "hello", "x": "' + b"a" * pad + b'"}\n')
        assert r["ok"]


def test_bad_items_and_poses(server):
    with server.client() as c:
        _open(c, "bad", side=50, cell=10)

        def code(**req):
            r = c.request({"pallet": "bad", **req})
            assert r["ok"] is False, r
            return r["code"]

        assert code(op="plan", items_cm=[[60, 10, 10]]) == "too_big"
        assert code(op="plan", items_cm=[[-10, 10, 10]]) == "bad_request"
        assert code(op="plan", items_cm=[[10, 10]]) == "bad_request"
        assert code(op="plan", items_cm=[["a", 10, 10]]) == "bad_request"
        assert code(op="plan", items_cm=[]) == "bad_request"
        assert code(op="plan", items_cm=[[10, 10, 10]] * 21) == "bad_request"
        assert code(op="plan", items_cm="box") == "bad_request"
        assert code(op="place", item_cm=[10, 10, 10], pos_cm=[0, 0, 5], orientation=0) \
            == "floating"
        assert code(op="place", item_cm=[10, 10, 10], pos_cm=[45, 0, 0], orientation=0) \
            == "out_of_bin"
        assert code(op="place", item_cm=[10, 10, 10], pos_cm=[0, 0, 0], orientation=2) \
            == "bad_request"
        c.call("place", pallet="bad", item_cm=[20, 20, 20], pos_cm=[0, 0, 0], orientation=0)
        assert code(op="place", item_cm=[10, 10, 10], pos_cm=[10, 10, 0], orientation=0) \
            == "overlap"
        assert code(op="place", item_cm=[10, 10, 10], pos_cm=[10, 10, 0], orientation=0,
                    seq=5) in ("overlap", "seq_mismatch")
        assert code(op="place", item_cm=[10, 10, 10], pos_cm=[30, 0, 0], orientation=0,
                    seq=5) == "seq_mismatch"
        # a retried placement (same seq, same pose) is answered, not applied twice
        r = c.call("place", pallet="bad", item_cm=[20, 20, 20], pos_cm=[0, 0, 0],
                   orientation=0, seq=0)
        assert r["duplicate"] and r["items"] == 1
        assert code(op="open", bin_cm=[50, 50, 50], cell_cm=10) == "exists"
        # fill the pallet: then no placement is left
        c.call("close", pallet="bad")
        _open(c, "bad", side=50, cell=10)
        c.call("place", pallet="bad", item_cm=[50, 50, 50], pos_cm=[0, 0, 0], orientation=0)
        assert code(op="plan", items_cm=[[10, 10, 10]]) == "no_fit"
        c.call("close", pallet="bad")


def test_model_policy_rejects_a_foreign_grid(tmp_path):
    from bpp3d.agents.actor_critic.train import TrainConfig, save_checkpoint
    from bpp3d.agents.networks import ActorCritic

    import torch

    cfg = TrainConfig(channels=8, hidden=16)
    m = ActorCritic(cfg.net())
    f = tmp_path / "m.pt"
    save_checkpoint(f, m, torch.optim.SGD(m.parameters(), lr=0.1), cfg,
                    {"step": 0, "best": 0, "history": [], "torch_rng": torch.get_rng_state()})
    svc = PlanningService(str(f))
    r = svc.handle({"op": "open", "pallet": "p", "bin_cm": [100] * 3, "cell_cm": 4})
    assert r["code"] == "bad_request" and "10×10×10" in r["error"]  # 25 cells: off the lattice
    assert svc.handle({"op": "open", "pallet": "p", "bin_cm": [100] * 3, "cell_cm": 10})["ok"]
    assert svc.handle({"op": "plan", "pallet": "p", "items_cm": [[30, 30, 30]]})["ok"]
    # 1 cm cells (100×100) are ten times its grid: it plans on the 10 cm lattice
    assert svc.handle({"op": "open", "pallet": "q", "bin_cm": [100] * 3, "cell_cm": 1})["ok"]
    r = svc.handle({"op": "plan", "pallet": "q", "items_cm": [[30, 30, 30]]})
    assert r["ok"], r



def test_a_lookahead_judged_by_an_after_state_network_plans_its_grid_and_multiples():
    """``brf+fits:...,after=pretrained:nu-20-td`` values 20×20 bins: 5 cm and 1 cm cells
    plan (the warm-up too), 10 cm cells are a bad request, and the service keeps serving."""
    svc = PlanningService("brf+fits:items=nonunit,top=8,after=pretrained:nu-20-td,keep=2")
    svc.warm_up()
    r = svc.handle({"op": "open", "pallet": "p", "bin_cm": [100] * 3, "cell_cm": 10})
    assert r["code"] == "bad_request" and "20×20×20" in r["error"]
    for pid, cell in (("a", 5), ("b", 1)):
        assert svc.handle({"op": "open", "pallet": pid, "bin_cm": [100] * 3,
                           "cell_cm": cell})["ok"]
        for item in ([35, 20, 15], [50, 45, 10]):
            r = svc.handle({"op": "plan", "pallet": pid, "items_cm": [item]})
            assert r["ok"], r
            assert svc.handle({"op": "place", "pallet": pid, "item_cm": item,
                               "pos_cm": r["pos_cm"], "orientation": r["orientation"]})["ok"]

# ---------------------------------------------------------------------------- durability
def test_kill_and_restart_resumes_every_pallet(tmp_path):
    j = tmp_path / "j.db"
    s = Server("--journal", str(j))
    rng = np.random.default_rng(0)
    items = {pid: [[int(v) for v in rng.integers(1, 5, 3) * 10] for _ in range(12)]
             for pid in ("a", "b", "c")}
    try:
        with s.client() as c:
            for pid in items:
                _open(c, pid)
            for i in range(6):
                for pid, seq in items.items():
                    p = c.call("plan", pallet=pid, items_cm=[seq[i]])
                    c.call("place", pallet=pid, item_cm=seq[i], pos_cm=p["pos_cm"],
                           orientation=p["orientation"], seq=i)
            c.call("close", pallet="c")
            before = {pid: c.call("status", pallet=pid) for pid in ("a", "b")}
    finally:
        s.kill(signal.SIGKILL)  # no clean shutdown
    s2 = Server("--journal", str(j))
    try:
        with s2.client() as c:
            assert c.call("hello")["pallets"] == 2
            assert sorted(c.call("list")["pallets"]) == ["a", "b"]
            for pid in ("a", "b"):
                assert c.call("status", pallet=pid) == before[pid]
            # and it goes on exactly as a server that never stopped: same plans as a fresh
            # in-process service that is told the same history
            ref = PlanningService()
            for pid in ("a", "b"):
                ref.handle({"op": "open", "pallet": pid, "bin_cm": [100] * 3, "cell_cm": 10})
                for b in before[pid]["boxes"]:
                    assert ref.handle({"op": "place", "pallet": pid, **b})["ok"]
                for i in range(6, 9):
                    p = c.call("plan", pallet=pid, items_cm=[items[pid][i]])
                    q = ref.handle({"op": "plan", "pallet": pid, "items_cm": [items[pid][i]]})
                    assert (p["pos_cm"], p["orientation"]) == (q["pos_cm"], q["orientation"])
                    c.call("place", pallet=pid, item_cm=items[pid][i], pos_cm=p["pos_cm"],
                           orientation=p["orientation"])
                    ref.handle({"op": "place", "pallet": pid, "item_cm": items[pid][i],
                                "pos_cm": p["pos_cm"], "orientation": p["orientation"]})
    finally:
        s2.kill(signal.SIGTERM)


def test_concurrent_clients_get_what_a_lone_client_gets(server):
    rng = np.random.default_rng(1)
    seqs = [[[int(v) for v in rng.integers(1, 5, 3) * 10] for _ in range(15)] for _ in range(8)]

    def pack(pid, seq, out):
        with server.client() as c:
            _open(c, pid)
            got = []
            for it in seq:
                try:
                    p = c.call("plan", pallet=pid, items_cm=[it])
                except ServiceError as e:
                    assert e.code == "no_fit"
                    break
                c.call("place", pallet=pid, item_cm=it, pos_cm=p["pos_cm"],
                       orientation=p["orientation"])
                got.append((tuple(p["pos_cm"]), p["orientation"]))
            c.call("close", pallet=pid)
            out[pid] = got

    together: dict = {}
    threads = [threading.Thread(target=pack, args=(f"cc{i}", s, together))
               for i, s in enumerate(seqs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    alone: dict = {}
    for i, s in enumerate(seqs):
        pack(f"solo{i}", s, alone)
    assert len(together) == 8
    assert all(together[f"cc{i}"] == alone[f"solo{i}"] for i in range(8))
    assert all(len(v) > 0 for v in together.values())


# ---------------------------------------------------------------------------- access
def test_token_is_required_when_set():
    s = Server("--token", "s3cret")
    try:
        with s.client() as c:
            assert c.request({"op": "hello"})["code"] == "unauthorized"
            assert c.request({"op": "hello", "token": "wrong"})["code"] == "unauthorized"
        with s.client(token="s3cret") as c:
            assert c.call("hello")["ok"]
    finally:
        s.kill(signal.SIGTERM)


def test_sigterm_with_a_client_connected_stops_cleanly():
    s = Server()
    with s.client() as c:
        assert c.call("hello")["ok"]
        s.kill(signal.SIGTERM)  # the client is still connected
    err = s.proc.stderr.read()
    assert s.proc.returncode == 0
    assert "Traceback" not in err and "Exception" not in err, err


def test_non_loopback_without_token_is_refused():
    r = subprocess.run(BPP3D + ["serve", "--host", "0.0.0.0", "--port", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "without --token" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_virtual_rule_is_one_line():
    r = subprocess.run(BPP3D + ["serve", "--port", "0", "--virtual-rule", "physics"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown virtual rule 'physics'" in r.stderr
    assert "Traceback" not in r.stderr


def test_port_in_use_is_one_line():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    try:
        r = subprocess.run(BPP3D + ["serve", "--port", str(sock.getsockname()[1])],
                           capture_output=True, text=True, timeout=60)
    finally:
        sock.close()
    assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------- the twin
@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 4), st.integers(1, 4), st.integers(1, 4),
                          st.floats(-4, 4), st.floats(-4, 4)), min_size=1, max_size=12))
def test_twin_covers_every_reported_box(boxes):
    """Drifted boxes enter the grid conservatively: every cm of a reported box lies under the
    twin's height map, so a plan can never send a box into one."""
    p = Pallet(PalletSpec("t", (100.0, 100.0, 100.0), 10.0))
    world = World((100.0,) * 3)
    for (l, w, h, dx, dy) in boxes:
        a, b, c = 10.0 * l + 0.3, 10.0 * w - 0.3, 10.0 * h
        x = min(max(0.0, 30 + dx * 5), 100 - a)
        y = min(max(0.0, 30 + dy * 5), 100 - b)
        z = world.drop(x, y, a, b)
        if z + c > 100:
            continue
        world.add(x, y, z, a, b, c)
        p.apply(p.validate_place([a, b, c], [x, y, z], 0))
        hm = p.bin.heightmap
        for bx in world.boxes:
            x0, x1 = int((bx[0] + 1) // 10), int(np.ceil((bx[0] + bx[3] - 1) / 10))
            y0, y1 = int((bx[1] + 1) // 10), int(np.ceil((bx[1] + bx[4] - 1) / 10))
            assert (hm[x0:x1, y0:y1] * 10 >= bx[2] + bx[5] - 1).all()


def test_collision_known_answers():
    w = World((100.0, 100.0, 100.0))
    w.add(60, 0, 0, 20, 30, 40)          # a tall stack near the +x entrance
    assert w.collides(0, 0, 0, 30, 30, 20, "+x")      # behind it, on the floor: blocked
    assert not w.collides(0, 40, 0, 30, 30, 20, "+x")  # beside its y range: free
    assert not w.collides(0, 0, 40, 30, 30, 20, "+x")  # above its top: free
    assert not w.collides(0, 0, 0, 30, 30, 20, "-x")   # entering from the other side: free
    assert w.collides(60, 40, 0, 20, 30, 20, "-y")     # from -y it passes the stack


@settings(max_examples=25, deadline=None)
@given(st.integers(10, 50), st.integers(10, 50), st.integers(10, 50), st.integers(0, 10_000))
def test_detection_measures_within_half_a_centimetre(l, w, h, seed):
    cam = DepthCamera()
    m = cam.measure(cam.render((l, w, h), np.random.default_rng(seed)))
    assert np.abs(np.array(m) - (l, w, h)).max() < 0.5


# ---------------------------------------------------------------------------- the cell
def test_cell_end_to_end(server):
    with server.client() as c:
        res = run_cell(c, CellConfig(episodes=2, drift_cm=5, drift_prob=0.2, lookahead=2,
                                     seed=3), record=True)
    assert 0 < res["utilization_mean"] <= 1 and res["items_mean"] > 5
    assert 0 <= res["collision_rate"] <= 1 and res["physics_stable_bins"] is not None
    assert res["size_error_cm"]["max"] < 0.5 and res["rejected_reports"] == 0, res["rejected"]
    for pal in res["placements"]:
        b = np.array([q["pos"] + q["size"] for q in pal["placements"]])
        assert (b[:, :3] >= 0).all() and (b[:, :3] + b[:, 3:] <= 100 + 1e-9).all()
        for i in range(len(b)):  # no two real boxes interpenetrate beyond the tolerance
            for j in range(i):
                ov = [min(b[i, k] + b[i, 3 + k], b[j, k] + b[j, 3 + k]) - max(b[i, k], b[j, k])
                      for k in range(3)]
                assert min(ov) <= World((100.0,) * 3).give_cm + 1e-9


def test_cell_cli(server, tmp_path):
    out = tmp_path / "cell.json"
    r = subprocess.run(BPP3D + ["cell", "--server", f"127.0.0.1:{server.port}", "--episodes",
                                "1", "--no-physics", "--json", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "utilization" in r.stdout and json.loads(out.read_text())["items_mean"] > 0
    bad = subprocess.run(BPP3D + ["cell", "--server", "127.0.0.1:1", "--episodes", "1"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "cannot reach" in bad.stderr and "Traceback" not in bad.stderr


def test_world_nudges_a_grazing_box_and_lands_a_deep_one():
    w = World((100.0, 100.0, 100.0))
    w.add(0, 0, 0, 30, 30, 40)
    assert w.settle(29.0, 0, 20, 20, 10) == (30.0, 0.0, 0.0)   # 1 cm into it: pushed clear
    assert w.settle(29.8, 0, 20, 20, 10) == (29.8, 0.0, 0.0)   # 2 mm: the cartons give
    assert w.settle(25.0, 0, 20, 20, 10)[2] == 40.0            # 5 cm: it lands on top


def test_twin_support_is_what_the_box_covers():
    """A 15 cm box on 10 cm cells supports on the one cell it covers, occupies two."""
    p = Pallet(PalletSpec("s", (100.0, 100.0, 100.0), 10.0))
    p.apply(p.validate_place([15, 15, 10], [0, 0, 0], 0))
    assert p.bin.heightmap[:2, :2].tolist() == [[1, 1], [1, 1]]  # occupancy: 2×2 cells
    assert p.bin.boxes[0].tolist() == [0, 0, 0, 1, 1, 1]         # support: 1×1 cell


def test_twin_top_between_levels_supports_nothing():
    """A 15 cm tall box on 10 cm cells fills its cells to 20 cm but carries nothing there: a
    box across it and a 20 cm neighbour would rest on the neighbour alone."""
    p = Pallet(PalletSpec("h", (100.0, 100.0, 100.0), 10.0))
    p.apply(p.validate_place([20, 20, 15], [0, 0, 0], 0))
    p.apply(p.validate_place([20, 20, 20], [20, 0, 0], 0))
    assert p.bin.heightmap[:4, :2].max() == 2 and p.bin.heightmap[:2, :2].min() == 2
    from bpp3d.stability.rules import get_rule

    tree = get_rule("stacking_tree")
    assert not tree.feasible(p.bin, (4, 2, 1), 0, 0, 0)  # would hang on the 20 cm box's edge
    assert tree.feasible(p.bin, (2, 2, 1), 0, 2, 0)      # on the 20 cm box: fine


def test_rounded_support_model_carries_at_the_rounded_level():
    p = Pallet(PalletSpec("r", (100.0, 100.0, 100.0), 10.0, support="rounded"))
    p.apply(p.validate_place([20, 20, 15], [0, 0, 0], 0))
    assert p.bin.boxes[0].tolist() == [0, 0, 0, 2, 2, 2]  # the paper's grid: a 20 cm box


def test_tree_margin_is_a_length_on_every_grid():
    svc = PlanningService()
    assert svc.rules_for(10.0)[0].margin == pytest.approx(0.06)  # 6 mm on 10 cm cells
    assert svc.rules_for(1.0)[0].margin == pytest.approx(0.6)    # 6 mm on 1 cm cells
    assert PlanningService(stability="stacking_tree:margin=0.2").rules_for(1.0)[0].margin == 0.2
    assert PlanningService(edge_cm=0.5).rules_for(1.0)[0].margin == pytest.approx(0.5)
    with pytest.raises(ValueError, match="edge_cm"):
        PlanningService(edge_cm=-1)


def test_a_failed_journal_write_changes_nothing(tmp_path, monkeypatch):
    """The journal is written before the state: if it fails, the reply says so and the pallet
    is as it was."""
    from bpp3d.service.journal import JournalError

    svc = PlanningService(journal=str(tmp_path / "j.db"))
    assert svc.handle({"op": "open", "pallet": "j", "bin_cm": [100] * 3, "cell_cm": 10})["ok"]

    def fail(*a, **k):
        raise JournalError("journal write failed: disk full")

    monkeypatch.setattr(svc.journal, "place", fail)
    r = svc.handle({"op": "place", "pallet": "j", "item_cm": [30, 20, 10],
                    "pos_cm": [0, 0, 0], "orientation": 0})
    assert r["code"] == "journal" and "disk full" in r["error"]
    st = svc.handle({"op": "status", "pallet": "j"})
    assert st["items"] == 0 and svc.pallets["j"].bin.n == 0


def test_critic_lookahead_plans_on_the_pallet(monkeypatch):
    """``MODEL+critic`` in the service simulates its candidates on the pallet's own bin
    (``plan``), not the network's greedy fallback."""
    from bpp3d.search.critic import CriticLookahead

    calls = []
    orig = CriticLookahead.plan
    monkeypatch.setattr(CriticLookahead, "plan",
                        lambda self, *a: calls.append(a[0].n) or orig(self, *a))
    from bpp3d.search.lookahead import SearchConfig

    svc = PlanningService("pretrained:rs-10+critic:samples=2",
                          search=SearchConfig(method="mcts", simulations=8))
    assert svc.handle({"op": "open", "pallet": "p", "bin_cm": [100] * 3, "cell_cm": 10})["ok"]
    for item in ([30, 20, 10], [20, 20, 20], [40, 30, 20]):
        r = svc.handle({"op": "plan", "pallet": "p", "items_cm": [item]})
        assert r["ok"], r
        assert svc.handle({"op": "place", "pallet": "p", "item_cm": item, "pos_cm": r["pos_cm"],
                           "orientation": r["orientation"]})["ok"]
    assert calls == [0, 1, 2]  # once per plan, on the pallet as it stood
    # k > 1: the order search runs with the network itself (and its critic for end values)
    r = svc.handle({"op": "plan", "pallet": "p", "items_cm": [[30, 30, 30], [20, 20, 10]]})
    assert r["ok"] and r["k"] == 2, r
    assert svc.rules_for(10.0)[1][0].policy is svc.policy.base
