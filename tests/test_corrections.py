"""Pallets that stand under drift: the fine twin's verdicts, corrective placement (protocol,
journal, kill and restart), the plan veto, the arm's slide to contact, and the cell's
real-pose placements file through ``physics-check``."""

from __future__ import annotations

import json
import signal
import subprocess

import numpy as np
import pytest

from bpp3d.service.cell import CellConfig, World, run_cell
from bpp3d.service.pallet import Pallet, PalletSpec
from bpp3d.service.server import PlanningService

from test_service import BPP3D, Server

BIN = [100, 100, 100]


def _svc(**kw) -> PlanningService:
    svc = PlanningService(**kw)
    assert svc.handle({"op": "open", "pallet": "p", "bin_cm": BIN, "cell_cm": 10})["ok"]
    return svc


def _place(svc, item, pos, seq, **kw) -> dict:
    return svc.handle({"op": "place", "pallet": "p", "item_cm": item, "pos_cm": pos,
                       "orientation": 0, "seq": seq, **kw})


# -------------------------------------------------------------- the fine twin's verdict
def test_a_drifted_box_hanging_off_its_support_is_unstable_and_bullet_agrees():
    """A 50×20 box on a 50×30 box, drifted 15.3 cm in y: its centroid is off the support.
    The coarse grid's raster saw it standing on the floor (the bug this twin fixes)."""
    from bpp3d.stability.physics import check_real_poses

    svc = _svc()
    assert _place(svc, [50, 30, 20], [0, 70, 0], 0)["stable"]
    r = _place(svc, [50, 20, 10], [0, 54.7, 20], 1)
    assert r["stable"] is False
    assert check_real_poses([[0, 70, 0, 50, 30, 20], [0, 54.7, 20, 50, 20, 10]]).moved_item == 1
    # drifted only 3 cm, its centroid is still over the support: stable, in Bullet too
    svc = _svc()
    _place(svc, [50, 30, 20], [0, 70, 0], 0)
    assert _place(svc, [50, 20, 10], [0, 67.0, 20], 1)["stable"] is True
    assert check_real_poses([[0, 70, 0, 50, 30, 20], [0, 67, 20, 50, 20, 10]]).stable


def test_a_plan_never_goes_into_a_gap_narrower_than_the_box():
    """A neighbour drifted to y = 19.3 leaves 19.3 cm by the wall: the grid's 1 cm tolerance
    would let a 20 cm box in; the fine twin's clearance test does not."""
    p = Pallet(PalletSpec("g", (100.0,) * 3, 10.0))
    p.apply(p.validate_place([100, 20, 50], [0, 19.3, 0], 0))
    box = p._box_at((100.0, 20.0, 30.0), 0, 0, 0)
    assert not p.clear(box)
    assert p.clear(p._box_at((100.0, 19.0, 30.0), 0, 0, 0))  # a 19 cm box fits
    # a box higher up that overhangs the spot by 8 mm blocks the way down to it
    q = Pallet(PalletSpec("o", (100.0,) * 3, 10.0))
    q.apply(q.validate_place([50, 100, 40], [0, 0, 0], 0))
    q.apply(q.validate_place([50.8, 30, 50], [0, 0, 40], 0))
    assert not q.clear(q._box_at((50.0, 50.0, 30.0), 0, 5, 0))
    assert q.clear(q._box_at((50.0, 50.0, 30.0), 0, 5, 5))


# -------------------------------------------------------------- corrections, protocol
def test_an_unstable_report_gets_exactly_one_correction_to_the_plan():
    svc = _svc()
    assert _place(svc, [50, 30, 20], [0, 70, 0], 0)["stable"]
    plan = svc.handle({"op": "plan", "pallet": "p", "items_cm": [[50, 20, 10]]})
    assert plan["ok"]
    bad = [0, 54.7, 20]  # the box came down on the first one's edge, wherever it was planned
    r = _place(svc, [50, 20, 10], bad, 1)
    assert r["stable"] is False
    c = r["correction"]
    assert (c["seq"], c["try"], c["reason"]) == (1, 1, "unstable")
    assert c["pos_cm"] == plan["pos_cm"] and c["orientation"] == plan["orientation"]
    assert r["items"] == 2 and r["corrections"] == 1      # the box is kept where it is
    again = _place(svc, [50, 20, 10], bad, 1)           # a retried report: same correction
    assert again["duplicate"] and again["correction"] == c
    done = _place(svc, [50, 20, 10], c["pos_cm"], 1, replace=True)
    assert done["ok"] and done["stable"] and "correction" not in done
    assert done["items"] == 2 and done["corrections"] == 1
    st = svc.handle({"op": "status", "pallet": "p"})
    assert st["boxes"][1]["pos_cm"] == c["pos_cm"]
    # a replace with nothing pending is refused, and changes nothing
    r = _place(svc, [50, 20, 10], bad, 1, replace=True)
    assert r["code"] == "no_correction"
    assert svc.handle({"op": "status", "pallet": "p"}) == st


def test_corrections_stop_at_the_limit_and_can_be_switched_off():
    for limit in (0, 1):
        svc = _svc(max_corrections=limit)
        _place(svc, [50, 30, 20], [0, 70, 0], 0)
        svc.handle({"op": "plan", "pallet": "p", "items_cm": [[50, 20, 10]]})
        r = _place(svc, [50, 20, 10], [0, 54.7, 20], 1)
        assert r["stable"] is False and ("correction" in r) == (limit > 0)
        if limit:
            r = _place(svc, [50, 20, 10], [0, 54.9, 20], 1, replace=True)  # missed again
            assert r["stable"] is False and "correction" not in r and r["corrections"] == 1


def test_a_pending_correction_survives_a_kill_and_restart(tmp_path):
    j = tmp_path / "j.db"
    s = Server("--journal", str(j))
    try:
        with s.client() as c:
            c.call("open", pallet="k", bin_cm=BIN, cell_cm=10)
            c.call("place", pallet="k", item_cm=[50, 30, 20], pos_cm=[0, 70, 0],
                   orientation=0, seq=0)
            c.call("plan", pallet="k", items_cm=[[50, 20, 10]])
            r = c.call("place", pallet="k", item_cm=[50, 20, 10], pos_cm=[0, 54.7, 20],
                       orientation=0, seq=1)
            assert r["stable"] is False
            corr = r["correction"]
    finally:
        s.kill(signal.SIGKILL)
    s2 = Server("--journal", str(j))
    try:
        with s2.client() as c:
            dup = c.call("place", pallet="k", item_cm=[50, 20, 10], pos_cm=[0, 54.7, 20],
                         orientation=0, seq=1)
            assert dup["duplicate"] and dup["correction"] == corr  # replayed, not a new one
            r = c.call("place", pallet="k", item_cm=[50, 20, 10], pos_cm=corr["pos_cm"],
                       orientation=corr["orientation"], seq=1, replace=True)
            assert r["stable"] and r["corrections"] == 1 and r["items"] == 2
    finally:
        s2.kill(signal.SIGTERM)
    from bpp3d.service.journal import Journal

    jr = Journal(j)
    assert jr.corrections("k") == [corr]
    (_, boxes, tries, pending), = jr.open_pallets()
    assert [b.pos_cm for b in boxes] == [(0, 70, 0), tuple(corr["pos_cm"])]
    assert (tries, pending) == (1, None)


def test_a_refused_report_carries_where_to_put_the_box():
    svc = _svc()
    _place(svc, [50, 30, 20], [0, 0, 0], 0)
    svc.handle({"op": "plan", "pallet": "p", "items_cm": [[20, 20, 20]]})
    r = _place(svc, [20, 20, 20], [0, 0, 10], 1)   # into the packed box
    assert r["code"] == "overlap" and r["correction"]["reason"] == "overlap"
    assert svc.handle({"op": "status", "pallet": "p"})["items"] == 1


# -------------------------------------------------------------- the cell
def test_slide_to_contact():
    w = World((100.0, 100.0, 100.0))
    w.add(0, 0, 0, 30, 100, 40)                          # a wall of boxes along x = 30
    assert w.slide(34.5, 3.2, 0, 20, 20, 10) == (30.0, 0.0, 0.0)
    assert w.slide(34.5, 3.2, 40, 20, 20, 10) == (0.0, 0.0, 40.0)  # above it: to the edge
    w.add(30, 0, 0, 20, 20, 10)
    assert w.slide(55.0, 0.0, 0, 20, 20, 10) == (50.0, 0.0, 0.0)
    # the robot pushes back towards its target, never past it
    assert w.slide(58.0, 24.0, 0, 20, 20, 10, 53.0, 21.0) == (53.0, 21.0, 0.0)
    assert w.slide(58.0, 5.0, 0, 20, 20, 10, 45.0, 0.0) == (50.0, 0.0, 0.0)  # contact first


def test_cell_corrections_make_drifted_pallets_stand():
    """The known failure: at ±5 cm, p = 0.2, 10×10, seed 3, the cell without corrections
    leaves a pallet that falls in Bullet; with them, every pallet stands."""
    out = {}
    for n in (0, 3):
        svc = PlanningService("pretrained:rs-10", max_corrections=n)
        out[n] = run_cell(_Local(svc), CellConfig(episodes=3, drift_cm=5, drift_prob=0.2,
                                                  seed=3, corrections=n))
    assert out[0]["physics_stable_bins"] < 1
    bad = [e for e in out[0]["episodes"] if not e["stable"]][0]
    assert set(bad["first_moved"]) == {"box", "after_placement", "drift_cm",
                                      "service_stable", "corrections"}
    assert out[3]["physics_stable_bins"] == 1 and out[3]["corrections_per_pallet"] > 0


class _Local:
    """The service in process behind the client interface ``run_cell`` uses."""

    def __init__(self, svc):
        self.svc = svc

    def call(self, op, **fields):
        from bpp3d.service.client import ServiceError

        r = self.svc.handle({"op": op, **fields})
        if not r.get("ok"):
            raise ServiceError(r["code"], r["error"], r)
        return r


def test_cell_placements_file_round_trips_through_physics_check(tmp_path):
    s = Server()
    f, js = tmp_path / "cell.jsonl", tmp_path / "cell.json"
    try:
        r = subprocess.run(BPP3D + ["cell", "--server", f"127.0.0.1:{s.port}", "--episodes",
                                    "2", "--drift-cm", "5", "--drift-prob", "0.5", "--seed",
                                    "1", "--save-placements", str(f), "--json", str(js)],
                           capture_output=True, text=True, timeout=300)
    finally:
        s.kill(signal.SIGTERM)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(x) for x in f.read_text().splitlines()]
    res = json.loads(js.read_text())
    assert len(recs) == 2 and all(rec["cell_m"] == 0.01 for rec in recs)
    assert any(p["pos"][k] != round(p["pos"][k]) for rec in recs for p in rec["placements"]
               for k in (0, 1))  # real, drifted poses
    chk = tmp_path / "check.json"
    r = subprocess.run(BPP3D + ["physics-check", str(f), "--json", str(chk)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads(chk.read_text())["bins"]
    assert [row["first_unstable"] is None for row in rows] == \
        [e["stable"] for e in res["episodes"]]
    png = tmp_path / "cell.png"  # the viewer reads it too
    r = subprocess.run(BPP3D + ["render", str(f), "--index", "1", "-o", str(png)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and png.stat().st_size > 1000, r.stderr
    # a broken real-pose file is one line and exit 2
    bad = tmp_path / "bad.jsonl"
    rec = recs[0]
    rec["placements"][1]["pos"] = [0.0, 0.0, 55.5]
    bad.write_text(json.dumps(rec) + "\n")
    r = subprocess.run(BPP3D + ["physics-check", str(bad)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "placement" in r.stderr


def test_real_pose_validation():
    from bpp3d.stability.physics import PlacementError, validate_real_poses

    ok = [{"pos": [0, 0, 0], "size": [50, 30, 20]}, {"pos": [0.2, 29.8, 0], "size": [20, 20, 20]},
          {"pos": [10.4, 3.1, 20.0], "size": [20, 20, 10]}]
    validate_real_poses((100, 100, 100), ok, 0.5)
    with pytest.raises(PlacementError, match="overlaps"):
        validate_real_poses((100, 100, 100), ok + [{"pos": [5, 5, 10], "size": [5, 5, 5]}], 0.5)
    with pytest.raises(PlacementError, match="floats"):
        validate_real_poses((100, 100, 100), ok + [{"pos": [80, 80, 3], "size": [5, 5, 5]}], 0.5)
    with pytest.raises(PlacementError, match="leaves"):
        validate_real_poses((100, 100, 100), [{"pos": [98, 0, 0], "size": [5, 5, 5]}], 0.5)


def test_drift_tolerance_plans_only_drift_robust_placements():
    """``serve --drift-tolerance-cm 5``: the planning rule is ``drift=0.5`` cells on 10 cm
    cells; the verdict on reported poses is the plain rule's."""
    from bpp3d.stability.rules import get_rule

    svc = _svc(drift_cm=5.0)
    assert svc.rules_for(10.0)[0].drift == 0.5 and svc.rules_for(1.0, drift=False)[0].drift == 0
    _place(svc, [40, 40, 20], [0, 0, 0], 0)
    p = svc.pallets["p"]
    robust = get_rule("stacking_tree:drift=0.5,margin=0.06")
    for _ in range(4):
        r = svc.handle({"op": "plan", "pallet": "p", "items_cm": [[30, 20, 10]]})
        assert r["ok"]
        x, y = r["cell"]
        assert robust.mask(p.bin, (3, 2, 1))[r["orientation"], x, y]
        _place(svc, [30, 20, 10], r["pos_cm"], len(p.boxes), orientation=r["orientation"])


def test_drift_tolerance_without_corrections_judges_drifts_onto_a_neighbour():
    """With ``--corrections 0`` nobody re-places a box that drifts onto a taller neighbour,
    so the planning rule judges those offsets too (``landing=1``); with corrections it
    leaves them to the corrections. A 30 cm box planned beside a 40 cm tall stack: never
    within 5 cm of it without corrections."""
    assert not _svc(drift_cm=5.0).rules_for(10.0)[0].landing
    svc = _svc(drift_cm=5.0, max_corrections=0)
    assert svc.rules_for(10.0)[0].landing and not svc.rules_for(1.0, drift=False)[0].drift
    _place(svc, [40, 40, 40], [0, 0, 0], 0)
    r = svc.handle({"op": "plan", "pallet": "p", "items_cm": [[30, 30, 10]]})
    assert r["ok"]
    x, y = r["pos_cm"][:2]
    assert x >= 45 or y >= 45 or r["pos_cm"][2] >= 40, r


def test_fine_planning_stacks_on_a_box_between_grid_levels():
    """A 15 cm tall box on 10 cm cells: the grid's levels model lets it carry nothing; the
    fine twin's mask, with real heights, puts a box on it at 15 cm — and Bullet agrees."""
    from bpp3d.stability.physics import check_real_poses

    for plan_on, z in (("grid", None), ("fine", 15.0)):
        svc = PlanningService(plan_on=plan_on)
        svc.handle({"op": "open", "pallet": "p", "bin_cm": [50, 50, 50], "cell_cm": 10})
        _place(svc, [50, 50, 15], [0, 0, 0], 0)
        r = svc.handle({"op": "plan", "pallet": "p", "items_cm": [[50, 50, 10]]})
        if z is None:
            assert r["code"] == "no_fit"  # the grid sees no support at 20 cm
        else:
            assert r["ok"] and r["pos_cm"] == [0.0, 0.0, z]
    assert check_real_poses([[0, 0, 0, 50, 50, 15], [0, 0, 15, 50, 50, 10]]).stable


def test_lattice_planning_packs_non_unit_boxes_edge_to_edge_on_10cm_cells():
    """``plan_on="lattice"``: a pallet opened on 10 cm cells is planned on the fine twin's
    1 cm lattice, so three 15 cm wide boxes go edge to edge, not 20 cm apart as whole
    cells round them; ``open`` says so, the placements stand in Bullet, and a server
    restarted from the journal keeps planning the pallet on that lattice."""
    from bpp3d.stability.physics import check_real_poses

    rows = {}
    for mode in ("auto", "lattice"):
        svc = PlanningService("brf", plan_on=mode)
        r = svc.handle({"op": "open", "pallet": "p", "bin_cm": BIN, "cell_cm": 10})
        assert r["ok"] and (r["grid"], r["cell_cm"], r.get("named_cell_cm")) == (
            ([10] * 3, 10.0, None) if mode == "auto" else ([100] * 3, 1.0, 10.0))
        poses = []
        for seq in range(3):
            r = svc.handle({"op": "plan", "pallet": "p", "items_cm": [[15, 100, 20]]})
            assert r["ok"], r
            _place(svc, [15, 100, 20], r["pos_cm"], seq, orientation=r["orientation"])
            poses.append(r["pos_cm"] + r["size_cm"])
        rows[mode] = [p[0] for p in poses]
        assert check_real_poses(poses).stable
    assert rows == {"auto": [0.0, 20.0, 40.0], "lattice": [0.0, 15.0, 30.0]}


def test_lattice_planning_survives_a_restart_from_the_journal(tmp_path):
    """The pallet's lattice is fixed at ``open`` and journaled: a server restarted with the
    default ``plan_on`` plans it on the same 1 cm lattice, the same next placement."""
    db = str(tmp_path / "cell.db")
    plans = []
    for mode in ("lattice", "auto"):
        svc = PlanningService("brf", journal=db, plan_on=mode)
        if mode == "lattice":
            assert svc.handle({"op": "open", "pallet": "p", "bin_cm": BIN,
                               "cell_cm": 10})["ok"]
            _place(svc, [15, 100, 20], [0, 0, 0], 0)
        plans.append(svc.handle({"op": "plan", "pallet": "p", "items_cm": [[15, 100, 20]]}))
        svc.journal.close_db()
    assert plans[0]["ok"] and plans[0]["pos_cm"] == plans[1]["pos_cm"] == [15.0, 0.0, 0.0]
