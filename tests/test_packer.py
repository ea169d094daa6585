"""``bpp3d.Packer``, the library API on the planning service (plans, reports, corrections,
typed one-line errors, the placements file), the lazy import that keeps ``import bpp3d``
free of torch, and the warm-up that keeps numba's compilation out of timed decisions."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from bpp3d import Packer, PackerError
from bpp3d.packer import Correction, Placement, PlaceResult
from bpp3d.service.server import PlanningService

BOXES = [[40, 30, 20], [20, 20, 30], [50, 50, 10], [30, 30, 30], [60, 40, 20], [20, 10, 40],
         [40, 40, 20], [30, 20, 10], [50, 30, 30], [20, 20, 20]]


def _run_py(code: str, timeout: int = 300) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter (nothing compiled or imported yet)."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=timeout)


def _pack(packer: Packer, boxes) -> list[Placement]:
    """Plan and place each box where planned, until one has no place left."""
    out = []
    for i, b in enumerate(boxes):
        try:
            pl = packer.plan(boxes[i:])
        except PackerError as e:
            assert e.code == "no_fit"
            break
        r = packer.place(b, pl)
        assert r.seq == i and r.items == i + 1
        out.append(pl)
    return out


# -------------------------------------------------------------------------- the import
def test_import_bpp3d_stays_free_of_torch_and_packer_is_lazy():
    p = _run_py("""
        import sys
        import bpp3d
        assert "torch" not in sys.modules and "bpp3d.packer" not in sys.modules
        from bpp3d import Packer, PackerError, Placement
        assert Packer.__module__ == "bpp3d.packer" and issubclass(PackerError, ValueError)
        assert "torch" not in sys.modules and "Packer" in dir(bpp3d)
        try:
            bpp3d.NoSuchThing
        except AttributeError as e:
            assert "NoSuchThing" in str(e)
        else:
            raise SystemExit("no AttributeError")
        Packer(policy="bph", warm_up=False)   # a heuristic: the planner needs no torch
        assert "torch" not in sys.modules
        print("ok")
    """)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr


# ------------------------------------------------------------- the service's planner
def test_packer_plans_exactly_what_the_service_replies():
    """The Packer is the service: the same requests to a bare PlanningService get the same
    plans and verdicts, field by field."""
    packer = Packer(policy="bph", warm_up=False)
    assert isinstance(packer.service, PlanningService)
    svc = PlanningService("bph")
    assert svc.handle({"op": "open", "pallet": "x", "bin_cm": [100, 100, 100],
                       "cell_cm": 10})["ok"]
    for i, b in enumerate(BOXES[:6]):
        pl = packer.plan(BOXES[i:i + 1])
        r = svc.handle({"op": "plan", "pallet": "x", "items_cm": [b]})
        assert r["ok"]
        assert isinstance(pl, Placement) and pl.seq == i and pl.item_cm == tuple(map(float, b))
        assert (list(pl.pos_cm), pl.orientation, list(pl.size_cm), list(pl.cell), pl.z_cell,
                pl.k) == (r["pos_cm"], r["orientation"], r["size_cm"], r["cell"], r["z_cell"],
                          r["k"])
        assert [list(pl.robot.center_cm), pl.robot.yaw_deg] == [r["robot"]["center_cm"],
                                                                  r["robot"]["yaw_deg"]]
        assert (pl.tree_checks, pl.vetoed) == (r.get("tree_checks"), r.get("vetoed"))
        got = packer.place(b, pl)
        ref = svc.handle({"op": "place", "pallet": "x", "item_cm": b, "pos_cm": r["pos_cm"],
                          "orientation": r["orientation"]})
        assert isinstance(got, PlaceResult)
        assert (got.seq, got.stable, got.items, got.utilization) == (
            ref["seq"], ref["stable"], ref["items"], ref["utilization"])
    assert packer.utilization == pytest.approx(svc.handle(
        {"op": "status", "pallet": "x"})["utilization"])


def test_default_packer_packs_with_the_shipped_model_and_its_file_passes_physics_check(
        tmp_path):
    pytest.importorskip("torch")
    packer = Packer()  # pretrained:rs-10 on a 1 m pallet of 10 cm cells
    placed = _pack(packer, BOXES)
    assert len(placed) >= 5
    s = packer.state
    assert s.items == len(placed) and s.grid == (10, 10, 10) and s.pending is None
    vol = sum(np.prod(b) for b in BOXES[:len(placed)]) / 1e6
    assert s.utilization == pytest.approx(vol, abs=1e-6) == packer.utilization
    assert [b.pos_cm for b in s.boxes] == [p.pos_cm for p in placed]
    # the placements file: real poses in cm, as `bpp3d cell --save-placements` writes them
    from bpp3d.stability.physics import parse_placements_jsonl

    line = packer.to_jsonl()
    assert line.endswith("\n") and line.count("\n") == 1
    (rec,) = parse_placements_jsonl([line])  # validated: inside, no overlap, supported
    assert rec["cell_m"] == 0.01 and rec["bin"] == (100.0, 100.0, 100.0)
    assert [p["pos"] for p in rec["placements"]] == [list(b.pos_cm) for b in s.boxes]
    pytest.importorskip("pybullet")
    f = tmp_path / "pallet.jsonl"
    f.write_text(line)
    r = subprocess.run([sys.executable, "-m", "bpp3d.cli", "physics-check", str(f), "--json",
                        str(tmp_path / "r.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (row,) = json.loads((tmp_path / "r.json").read_text())["bins"]
    assert row["placements"] == len(placed) and row["first_unstable"] is None


def test_reset_empties_the_pallet_and_plans_the_same_again():
    packer = Packer(policy="br", warm_up=False)
    first = _pack(packer, BOXES[:4])
    packer.reset()
    assert packer.state.items == 0 and packer.utilization == 0.0
    again = _pack(packer, BOXES[:4])
    assert [p.pos_cm for p in again] == [p.pos_cm for p in first]


def test_lookahead_searches_the_visible_boxes():
    packer = Packer(policy="br", lookahead=3, simulations=8, warm_up=False)
    pl = packer.plan(BOXES[:5])          # the planner sees the first three
    assert pl.k == 3 and pl.search is not None and pl.item_cm == (40.0, 30.0, 20.0)
    assert Packer(policy="br", warm_up=False).plan(BOXES[:5]).k == 1


def test_numpy_inputs_and_a_single_box():
    packer = Packer(policy="dblf", warm_up=False)
    a = packer.plan(np.array([40, 30, 20], dtype=np.int64))
    b = packer.plan([[40.0, 30.0, 20.0]])
    assert a.pos_cm == b.pos_cm and a.k == 1
    r = packer.place(np.array([40, 30, 20]), {"pos_cm": np.array(a.pos_cm),
                                               "orientation": np.int64(a.orientation)})
    assert r.stable and r.items == 1
    assert packer.place([20, 20, 20], ([60.0, 0.0, 0.0], 0)).items == 2


# ---------------------------------------------------------------------- corrections
def test_an_unstable_report_gets_a_correction_and_replacing_there_settles_it():
    packer = Packer(policy="bph", warm_up=False)
    assert packer.place([50, 30, 20], ([0, 70, 0], 0)).stable
    plan = packer.plan([50, 20, 10])
    r = packer.place([50, 20, 10], ([0, 54.7, 20], 0))  # came down on the first one's edge
    assert r.stable is False and r.items == 2 and r.corrections == 1
    c = r.correction
    assert isinstance(c, Correction) and (c.seq, c.attempt, c.reason) == (1, 1, "unstable")
    assert (c.pos_cm, c.orientation) == (plan.pos_cm, plan.orientation)
    assert packer.state.pending == c
    r2 = packer.place([50, 20, 10], c)  # a Correction of a kept box: re-placed (replace)
    assert r2.seq == 1 and r2.stable is True and r2.correction is None and r2.items == 2
    assert packer.state.pending is None and packer.state.boxes[1].pos_cm == plan.pos_cm
    r3 = packer.place([50, 20, 10], c)  # the same report again: a retry, not applied twice
    assert r3.duplicate and r3.stable is None and r3.items == 2
    with pytest.raises(PackerError) as e:  # elsewhere: but nothing is pending any more
        packer.place([50, 20, 10], ([0, 0, 0], 0), replace=True)
    assert e.value.code == "no_correction"


def test_a_refused_report_raises_with_its_code_and_a_correction():
    packer = Packer(policy="bph", warm_up=False)
    with pytest.raises(PackerError) as e:
        packer.place([40, 30, 20], ([0, 0, 35], 0))  # in the air
    assert e.value.code == "floating" and "\n" not in str(e.value)
    c = e.value.correction
    assert c is not None and c.attempt == 0 and c.reason == "floating"
    r = packer.place([40, 30, 20], c)  # attempt 0: the box never entered the twin, a new place
    assert r.seq == 0 and r.stable and r.items == 1


# -------------------------------------------------------------------------- errors
@pytest.mark.parametrize("kwargs, code, words", [
    ({"bin_cm": (105, 100, 100)}, "bad_request", "whole number"),
    ({"cell_cm": 0}, "bad_request", "cell_cm"),
    ({"policy": "nope"}, "bad_request", "unknown policy"),
    ({"stability": "wobbly"}, "bad_request", "unknown stability rule"),
    ({"lookahead": 0}, "bad_request", "lookahead"),
    ({"lookahead": 2, "search": "guess"}, "bad_request", "unknown search"),
    ({"plan_on": "moon"}, "bad_request", "plan_on"),
    ({"bin_cm": "big"}, "bad_request", "bin_cm"),
])
def test_bad_options_are_one_line_packer_errors(kwargs, code, words):
    kwargs = {"policy": "bph", "warm_up": False, **kwargs}
    with pytest.raises(PackerError) as e:
        Packer(**kwargs)
    assert e.value.code == code and words in str(e.value) and "\n" not in str(e.value)


def test_bad_requests_are_one_line_packer_errors():
    packer = Packer(bin_cm=(50, 50, 50), policy="bph", warm_up=False)
    cases = [
        (lambda: packer.plan([500, 10, 10]), "too_big"),
        (lambda: packer.plan([]), "bad_request"),
        (lambda: packer.plan([[10, 10]]), "bad_request"),
        (lambda: packer.plan([-1, 10, 10]), "bad_request"),
        (lambda: packer.plan("box"), "bad_request"),
        (lambda: packer.place([10, 10, 10], "here"), "bad_request"),
        (lambda: packer.place([10, 10, 10], {"pos_cm": [0, 0, 0]}), "bad_request"),
        (lambda: packer.place([10, 10, 10], ([0, 0, 0], 2)), "bad_request"),
        (lambda: packer.place([10, 10, 10], ([45, 0, 0], 0)), "out_of_bin"),
    ]
    for call, code in cases:
        with pytest.raises(PackerError) as e:
            call()
        assert e.value.code == code, (code, str(e.value))
        assert str(e.value) and "\n" not in str(e.value)
    packer.place([50, 50, 50], packer.plan([50, 50, 50]))  # full
    with pytest.raises(PackerError) as e:
        packer.plan([10, 10, 10])
    assert e.value.code == "no_fit" and "no stable placement" in str(e.value)
    with pytest.raises(PackerError) as e:
        packer.place([10, 10, 10], ([0, 0, 0], 0))
    assert e.value.code == "overlap"


# ------------------------------------------------- no compile stall in timed decisions
# Counts each numba kernel's compiled signatures in bpp3d's modules: one compiled, or loaded
# from numba's cache, inside a timed decision is the stall (seconds on a fresh machine).
_KERNELS = """
import sys
from numba.core.registry import CPUDispatcher

def kernels():
    out = {}
    for name, mod in list(sys.modules.items()):
        if name.startswith("bpp3d"):
            for k, v in list(vars(mod).items()):
                if isinstance(v, CPUDispatcher):
                    out[v.py_func.__module__ + "." + v.py_func.__qualname__] = len(v.overloads)
    return out

def new(before, after):
    return sorted(k for k, v in after.items() if v > before.get(k, 0))
"""


def test_evaluate_warms_every_kernel_up_before_the_first_timed_decision():
    """In a fresh process: the warm-up runs before the first timed episode, and no kernel
    gets a compiled signature inside a timed episode (without the rule's warm-up, the
    stacking tree's LP second chance compiled there: a 3.9 s first-run p99 for dblf)."""
    p = _run_py(_KERNELS + """
import bpp3d.evaluate as E
from bpp3d.core import datasets

log, run, warm = [], E.run_episode, E.warm_up
def warm_up(*a, **k):
    log.append("warm-up")
    warm(*a, **k)
    log.append("warmed")
def run_episode(*a, **k):
    before = kernels()
    r = run(*a, **k)
    if log and log[-1] != "warm-up":  # a timed episode
        log.append(("timed", new(before, kernels())))
    return r
E.warm_up, E.run_episode = warm_up, run_episode
ss = datasets.test_set("rs", 10)
for policy in ("dblf", "br"):
    E.evaluate(policy, ss, episodes=4)
print(repr(log))
""")
    assert p.returncode == 0, p.stderr
    log = eval(p.stdout.strip().splitlines()[-1])
    assert log[:2] == ["warm-up", "warmed"] and log.count("warm-up") == 2
    timed = [e for e in log if isinstance(e, tuple)]
    assert len(timed) == 8
    assert all(not compiled for _, compiled in timed), timed


def test_packer_warms_every_kernel_up_before_its_first_plan():
    p = _run_py(_KERNELS + f"""
from bpp3d import Packer, PackerError
packer = Packer(policy="br")
before = kernels()
boxes = {BOXES * 3!r}
for i, b in enumerate(boxes):
    try:
        pl = packer.plan(boxes[i:i + 1])
    except PackerError:
        break
    packer.place(b, pl)
print(i, new(before, kernels()))
""")
    assert p.returncode == 0, p.stderr
    n, compiled = p.stdout.strip().split(" ", 1)
    assert int(n) >= 8 and compiled == "[]", p.stdout


def test_the_warm_up_changes_no_result():
    import bpp3d.evaluate as E
    from bpp3d.core import datasets

    ss = datasets.test_set("rs", 10)
    for policy in ("random", "br"):
        E._WARMED.clear()
        cold = E.evaluate(policy, ss, episodes=3, seed=7, record=True, warm=False)
        assert not E._WARMED
        warm = E.evaluate(policy, ss, episodes=3, seed=7, record=True)
        assert E._WARMED
        for k in ("utilization_per_episode", "items_per_episode"):
            assert cold["summary"][k] == warm["summary"][k]
        assert [r.placements for r in cold["episodes"]] == \
            [r.placements for r in warm["episodes"]]
    a = _pack(Packer(policy="br", warm_up=False), BOXES)
    b = _pack(Packer(policy="br"), BOXES)
    assert [(p.pos_cm, p.orientation) for p in a] == [(p.pos_cm, p.orientation) for p in b]
