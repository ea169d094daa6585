"""Weights and load limits in the planning service: ``items_kg`` in ``plan``, ``kg`` and
``max_load_kg`` in ``place``, the journal keeping them, the ``Packer`` passing them, and
one-line errors for bad weights."""

from __future__ import annotations

import pytest

from bpp3d import Packer, PackerError
from bpp3d.service.pallet import REF_DENSITY_KG_M3
from bpp3d.service.server import PlanningService

SLAB = [100, 100, 10]   # covers the whole 1 m pallet: everything else goes on top of it
CUBE = [50, 50, 50]     # 0.125 m³: 25 kg at the reference density


def _svc(**kw) -> PlanningService:
    svc = PlanningService("bph", **kw)
    assert svc.handle({"op": "open", "pallet": "a", "bin_cm": [100, 100, 100],
                       "cell_cm": 10})["ok"]
    return svc


def _fragile_floor(svc, max_load_kg=1.0):
    r = svc.handle({"op": "plan", "pallet": "a", "items_cm": [SLAB], "items_kg": [5]})
    assert r["ok"] and r["pos_cm"] == [0.0, 0.0, 0.0]
    r = svc.handle({"op": "place", "pallet": "a", "item_cm": SLAB, "pos_cm": r["pos_cm"],
                    "orientation": r["orientation"], "kg": 5, "max_load_kg": max_load_kg})
    assert r["ok"] and r["stable"]


def _plan(svc, kg):
    return svc.handle({"op": "plan", "pallet": "a", "items_cm": [CUBE],
                       **({} if kg is ... else {"items_kg": [kg]})})


def test_the_reference_density_is_the_physics_default():
    assert REF_DENSITY_KG_M3 == 200.0


@pytest.mark.parametrize("kg, fits", [(20.0, False), (0.5, True), (..., False), (None, False)])
def test_a_fragile_box_carries_only_what_its_limit_allows(kg, fits):
    """On a slab that carries at most 1 kg, a 0.5 kg cube has a place, a 20 kg one has none,
    and one sent without a weight weighs its volume at 200 kg/m³ (25 kg): none either."""
    svc = _svc()
    _fragile_floor(svc)
    r = _plan(svc, kg)
    assert r["ok"] is fits, r
    if fits:
        assert r["pos_cm"][2] == 10.0
    else:
        assert r["code"] == "no_fit"


def test_without_a_limit_the_slab_carries_the_heavy_cube():
    svc = _svc()
    r = svc.handle({"op": "plan", "pallet": "a", "items_cm": [SLAB]})
    svc.handle({"op": "place", "pallet": "a", "item_cm": SLAB, "pos_cm": r["pos_cm"],
                "orientation": r["orientation"], "kg": 5})
    assert _plan(svc, 20.0)["ok"]


def test_a_heavy_box_reported_on_a_fragile_one_is_unstable():
    svc = _svc()
    _fragile_floor(svc)
    r = svc.handle({"op": "place", "pallet": "a", "item_cm": CUBE, "pos_cm": [0, 0, 10],
                    "orientation": 0, "kg": 20})
    # unstable: the slab would carry 20 kg; and no correction, for the slab covers the
    # pallet and nothing else is left for the cube
    assert r["ok"] and r["stable"] is False
    assert r["corrections"] == 0 and "correction" not in r
    light = _svc()
    _fragile_floor(light)
    r = light.handle({"op": "place", "pallet": "a", "item_cm": CUBE, "pos_cm": [0, 0, 10],
                      "orientation": 0, "kg": 0.5})
    assert r["ok"] and r["stable"] is True and "correction" not in r


def test_the_journal_keeps_weights_and_limits_across_a_restart(tmp_path):
    j = str(tmp_path / "j.db")
    svc = _svc(journal=j)
    _fragile_floor(svc)
    again = PlanningService("bph", journal=j)  # a restart replays the open pallets
    box = again.pallets["a"].boxes[0]
    assert (box.kg, box.max_load_kg) == (5.0, 1.0)
    assert _plan(again, 20.0)["code"] == "no_fit" and _plan(again, 0.5)["ok"]


@pytest.mark.parametrize("req, words", [
    ({"op": "plan", "items_cm": [CUBE], "items_kg": [-1]}, "kg must be a number > 0"),
    ({"op": "plan", "items_cm": [CUBE], "items_kg": [1, 2]}, "one for each of items_cm"),
    ({"op": "plan", "items_cm": [CUBE, SLAB], "items_kg": [1, "x"]}, "items_kg[1]: kg must be"),
    ({"op": "plan", "items_cm": [CUBE], "items_kg": 3}, "items_kg must be a list"),
    ({"op": "place", "item_cm": CUBE, "pos_cm": [0, 0, 0], "orientation": 0, "kg": "x"},
     "kg must be a number > 0"),
    ({"op": "place", "item_cm": CUBE, "pos_cm": [0, 0, 0], "orientation": 0,
      "max_load_kg": -2}, "max_load_kg must be a number ≥ 0"),
    ({"op": "place", "item_cm": CUBE, "pos_cm": [0, 0, 0], "orientation": 0,
      "kg": float("inf")}, "kg must be a number > 0"),
])
def test_bad_weights_are_one_line_bad_requests_and_the_pallet_is_untouched(req, words):
    svc = _svc()
    r = svc.handle({**req, "pallet": "a"})
    assert not r["ok"] and r["code"] == "bad_request" and words in r["error"], r
    assert "\n" not in r["error"] and svc.pallets["a"].boxes == []


def test_the_packer_passes_weights_and_limits():
    packer = Packer(policy="bph", warm_up=False)
    plan = packer.plan(SLAB, kg=5)
    packer.place(SLAB, plan, kg=5, max_load_kg=1)
    with pytest.raises(PackerError) as e:
        packer.plan(CUBE, kg=20)
    assert e.value.code == "no_fit"
    assert packer.plan(CUBE, kg=0.5).pos_cm[2] == 10.0
    with pytest.raises(PackerError, match="kg must be a number"):
        packer.plan([CUBE, SLAB], kg=-3)


# ------------------------------------------------------------------- pallet limits
BOX = [50, 50, 20]  # 10 kg at the reference density


def _fill(svc, pid, kg=None, limit=50):
    """Plan and place BOX until the pallet says no_fit; the placed poses."""
    poses = []
    for _ in range(limit):
        r = svc.handle({"op": "plan", "pallet": pid, "items_cm": [BOX],
                        **({} if kg is None else {"items_kg": [kg]})})
        if not r["ok"]:
            assert r["code"] == "no_fit", r
            return poses
        assert svc.handle({"op": "place", "pallet": pid, "item_cm": BOX, "pos_cm": r["pos_cm"],
                           "orientation": r["orientation"],
                           **({} if kg is None else {"kg": kg})})["ok"]
        poses.append(r["pos_cm"])
    raise AssertionError("the pallet never filled")


def _open(svc, pid, limits=None, journal_ok=True):
    r = svc.handle({"op": "open", "pallet": pid, "bin_cm": [100, 100, 100], "cell_cm": 10,
                    **({} if limits is None else {"limits": limits})})
    assert r["ok"], r
    return r


def test_height_and_weight_limits_close_the_pallet_where_they_say():
    svc = PlanningService("bph")
    assert _open(svc, "h", {"max_height_cm": 30})["limits"] == {"max_height_cm": 30.0}
    poses = _fill(svc, "h")
    assert len(poses) == 4 and all(z + BOX[2] <= 30 for _, _, z in poses)
    _open(svc, "free")
    assert len(_fill(svc, "free")) == 20  # without limits: five layers of four
    _open(svc, "w", {"max_kg": 60})
    assert len(_fill(svc, "w", kg=25)) == 2  # a third would make 75 kg
    _open(svc, "w10", {"max_kg": 60})
    assert len(_fill(svc, "w10")) == 6  # no kg: 10 kg each at 200 kg/m³


def test_the_centre_of_mass_stays_in_its_window():
    svc = PlanningService("bph")
    _open(svc, "c", {"com_cm": [35, 65, 35, 65]})
    poses = _fill(svc, "c")
    assert poses
    for n in range(1, len(poses) + 1):  # after every placement, every box of equal weight
        cx = sum(x + BOX[0] / 2 for x, _, _ in poses[:n]) / n
        cy = sum(y + BOX[1] / 2 for _, y, _ in poses[:n]) / n
        assert 35 - 1e-6 <= cx <= 65 + 1e-6 and 35 - 1e-6 <= cy <= 65 + 1e-6, (n, cx, cy)
    _open(svc, "free")
    assert len(_fill(svc, "free")) > len(poses)  # the window costs placements


def test_limits_survive_a_restart_and_reach_the_packer(tmp_path):
    j = str(tmp_path / "j.db")
    svc = PlanningService("bph", journal=j)
    _open(svc, "h", {"max_height_cm": 30})
    again = PlanningService("bph", journal=j)
    assert again.pallets["h"].spec.max_height_cm == 30.0
    assert len(_fill(again, "h")) == 4
    packer = Packer(policy="bph", warm_up=False, limits={"max_height_cm": 30})
    for _ in range(4):
        packer.place(BOX, packer.plan(BOX))
    with pytest.raises(PackerError) as e:
        packer.plan(BOX)
    assert e.value.code == "no_fit"


@pytest.mark.parametrize("limits, words", [
    ({"max_kg": -1}, "limits.max_kg must be a number > 0"),
    ({"max_height_cm": 0}, "limits.max_height_cm must be a number > 0"),
    ({"com_cm": [60, 40, 0, 100]}, "x0 ≤ x1"),
    ({"com_cm": [0, 1]}, "limits.com_cm must be"),
    ({"height": 3}, "limits must be an object with"),
    ([1, 2], "limits must be an object with"),
])
def test_bad_limits_are_one_line_bad_requests(limits, words):
    svc = PlanningService("bph")
    r = svc.handle({"op": "open", "pallet": "x", "bin_cm": [100, 100, 100], "cell_cm": 10,
                    "limits": limits})
    assert not r["ok"] and r["code"] == "bad_request" and words in r["error"], r
    assert "x" not in svc.pallets


def test_limits_need_the_stacking_tree_rule():
    svc = PlanningService("bph", stability="centroid")
    r = svc.handle({"op": "open", "pallet": "x", "bin_cm": [100, 100, 100], "cell_cm": 10,
                    "limits": {"max_kg": 10}})
    assert not r["ok"] and "need a stacking_tree rule" in r["error"]
