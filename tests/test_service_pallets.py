"""``plan`` over several open pallets in the planning service (issue 26, several pallets):
``pallets`` and ``pallet_choice``, the ``close`` a ``no_fit`` names, and one-line errors."""

from __future__ import annotations

import json

import pytest

from bpp3d.service.server import PlanningService


def _svc(*ids, policy="bph") -> PlanningService:
    svc = PlanningService(policy)
    for i in ids:
        assert svc.handle({"op": "open", "pallet": i, "bin_cm": [100, 100, 100],
                           "cell_cm": 10})["ok"]
    return svc


def _put(svc, pallet, item):
    """Plan ``item`` on ``pallet`` alone and place it where planned."""
    r = svc.handle({"op": "plan", "pallet": pallet, "items_cm": [item]})
    assert r["ok"], r
    r = svc.handle({"op": "place", "pallet": pallet, "item_cm": item, "pos_cm": r["pos_cm"],
                    "orientation": r["orientation"]})
    assert r["ok"] and r["stable"], r


def test_first_fit_takes_the_first_listed_pallet_that_fits():
    svc = _svc("a", "b")
    _put(svc, "a", [100, 100, 60])
    r = svc.handle({"op": "plan", "pallets": ["a", "b"], "items_cm": [[100, 100, 50]]})
    assert r["ok"] and r["pallet"] == "b" and r["pallet_choice"] == "first_fit"
    r = svc.handle({"op": "plan", "pallets": ["a", "b"], "items_cm": [[20, 20, 20]]})
    assert r["ok"] and r["pallet"] == "a"
    r = svc.handle({"op": "plan", "pallets": ["b", "a"], "items_cm": [[20, 20, 20]]})
    assert r["ok"] and r["pallet"] == "b"


def test_best_fit_takes_the_fullest_whatever_the_order():
    svc = _svc("a", "b")
    _put(svc, "a", [100, 100, 30])
    for order in (["a", "b"], ["b", "a"]):
        r = svc.handle({"op": "plan", "pallets": order, "items_cm": [[20, 20, 20]],
                        "pallet_choice": "best_fit"})
        assert r["ok"] and r["pallet"] == "a" and r["pos_cm"][2] == 30.0, r
    # the pallet not chosen keeps no target for a correction of this box
    assert svc.pallets["b"].planned is None
    assert svc.pallets["a"].planned["item_cm"] == [20.0, 20.0, 20.0]


def test_a_box_no_pallet_takes_names_the_one_to_close():
    svc = _svc("a", "b", "c")
    _put(svc, "a", [100, 100, 60])
    _put(svc, "b", [100, 100, 70])
    _put(svc, "c", [100, 100, 55])
    r = svc.handle({"op": "plan", "pallets": ["a", "b", "c"], "items_cm": [[100, 100, 50]],
                    "id": 7})
    assert not r["ok"] and r["code"] == "no_fit" and r["close"] == "b" and r["id"] == 7
    # closing it and opening a fresh pallet in its place: the box goes there
    assert svc.handle({"op": "close", "pallet": "b"})["ok"]
    assert svc.handle({"op": "open", "pallet": "d", "bin_cm": [100, 100, 100],
                       "cell_cm": 10})["ok"]
    r = svc.handle({"op": "plan", "pallets": ["a", "c", "d"], "items_cm": [[100, 100, 50]]})
    assert r["ok"] and r["pallet"] == "d"


def test_one_pallet_in_the_list_plans_as_plan_on_it():
    svc = _svc("a")
    _put(svc, "a", [40, 30, 20])
    one = svc.handle({"op": "plan", "pallet": "a", "items_cm": [[30, 20, 20]]})
    many = svc.handle({"op": "plan", "pallets": ["a"], "items_cm": [[30, 20, 20]]})
    for k in ("pos_cm", "orientation", "size_cm", "cell", "z_cell", "pallet"):
        assert one[k] == many[k]


@pytest.mark.parametrize("req, msg", [
    ({"pallets": "a"}, "pallets must be a list"),
    ({"pallets": []}, "pallets must be a list"),
    ({"pallets": ["a", 3]}, "pallets must be a list"),
    ({"pallets": ["a"] * 17}, "pallets must be a list"),
    ({"pallets": ["a", "a"]}, "names a pallet twice"),
    ({"pallets": ["a", "b"], "pallet": "a"}, "not both"),
    ({"pallets": ["a", "b"], "pallet_choice": "worst_fit"}, "pallet_choice must be"),
    ({"pallets": ["a", "zz"]}, "no open pallet 'zz'"),
    ({"pallets": ["a", "b"], "items_cm": [[-1, 2, 3]]}, "sides must be > 0"),
])
def test_bad_requests_get_one_line_errors_and_the_service_goes_on(req, msg):
    svc = _svc("a", "b")
    r = svc.handle({"op": "plan", "items_cm": [[20, 20, 20]], **req})
    assert not r["ok"] and msg in r["error"] and "\n" not in r["error"], r
    assert r["code"] in ("bad_request", "no_pallet")
    json.dumps(r)
    assert svc.handle({"op": "plan", "pallets": ["a", "b"], "items_cm": [[20, 20, 20]]})["ok"]


# -------------------------------------------------------------- the cell with several pallets
class _Direct:
    """The service's protocol without a socket, as :class:`ServiceClient` answers it."""

    def __init__(self, svc):
        self.svc = svc

    def call(self, op, **kw):
        from bpp3d.service.client import ServiceError

        r = self.svc.handle({"op": op, **kw})
        if not r.get("ok"):
            raise ServiceError(r["code"], r["error"], r)
        return r


def test_a_cell_stream_fills_several_pallets_through_the_service():
    """40 boxes, 2 open pallets: every box placed on some pallet, the pallets used at least
    the volume bound, each closed pallet replayed in Bullet, and the real poses recorded."""
    from bpp3d.service.cell import CellConfig, run_cell_pallets

    svc = PlanningService("br")
    res = run_cell_pallets(_Direct(svc), CellConfig(seed=2), 2, 40, record=True)
    assert res["boxes_placed"] + res["unplaced"] == 40 and res["unplaced"] == 0
    assert res["pallets_used"] >= res["lower_bound"] >= 1
    assert len(res["pallets"]) == len(res["placements"]) == res["pallets_used"]
    assert sum(len(r["placements"]) for r in res["placements"]) == 40
    assert all(ep["stable"] is not None for ep in res["pallets"])
    assert not svc.pallets  # every pallet closed at the end


def test_cell_cli_with_several_pallets(tmp_path):
    import subprocess

    from test_service import BPP3D, Server

    s = Server("--policy", "br")
    js = tmp_path / "cell.json"
    try:
        r = subprocess.run(BPP3D + ["cell", "--server", f"127.0.0.1:{s.port}", "--pallets", "2",
                                    "--stream", "40", "--no-physics", "--json", str(js)],
                           capture_output=True, text=True, timeout=300)
        bad = subprocess.run(BPP3D + ["cell", "--server", f"127.0.0.1:{s.port}", "--pallets",
                                      "2", "--pallet-choice", "worst_fit"],
                             capture_output=True, text=True, timeout=300)
    finally:
        s.kill()
    assert r.returncode == 0, r.stderr
    res = json.loads(js.read_text())
    assert res["boxes_placed"] == 40 and res["config"]["pallets"] == 2
    assert "40 boxes on 2 open pallets" in r.stdout
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "pallet-choice" in bad.stderr
