"""``bpp3d audit-stability``: the paper's stability table (section 5.3) against physics.

Part 1 — packing: a policy packs under each rule's mask; PyBullet replays every bin item by
item and counting stops at the first placement physics finds unstable (the paper's rule).
Part 2 — accuracy: random reachable bin states (packed under ``stacking_tree`` by a random
policy, kept only if physics finds the state itself at rest), candidate LPs of the next item
drawn uniformly among the in-bin LPs that are *not on the floor* (floor LPs are trivially
stable and would inflate agreement), each labelled by physics; every rule's mask verdict is
compared with the label on the same samples.
"""

from __future__ import annotations

import time

import numpy as np

from bpp3d.agents.registry import get_policy
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.env.generator import sequence_with_volumes
from bpp3d.evaluate import run_episode
from bpp3d.stability.rules import get_rule


def packing_audit(rule: str, policy: str, seqset, episodes: int, checker, seed: int = 0,
                  progress=None) -> dict:
    """Pack ``episodes`` sequences under ``rule``; physics counts up to the first failure."""
    bin_size = tuple(int(v) for v in seqset.bin_size)
    env = OnlineBPPEnv(bin_size=bin_size, sequences=seqset, stability=rule)
    vol_bin = float(np.prod(bin_size))
    utils, items, ok_place, n_place, ok_bins, phys_ms = [], [], 0, 0, 0, []
    raw_util = []
    for i in range(episodes):
        pol = get_policy(policy, seed=seed + i)
        pol.reset(seed + i)
        seq, vol = sequence_with_volumes(seqset, i)
        res = run_episode(env, pol, seq, vol, record=True)
        boxes = env.state.bin.boxes[: env.state.bin.n].copy()
        phys = checker.check(boxes)
        phys_ms.extend(1e3 * s for s in phys.step_seconds)
        k = res.items if phys.first_unstable is None else phys.first_unstable
        utils.append(float(env.state.bin.volume[:k].sum()) / vol_bin)
        raw_util.append(res.utilization)
        items.append(k)
        ok_place += k
        n_place += res.items
        ok_bins += phys.first_unstable is None
        if progress:
            progress(1)
    return {
        "utilization_mean": float(np.mean(utils)),
        "items_mean": float(np.mean(items)),
        "utilization_uncounted_mean": float(np.mean(raw_util)),
        "physics_stable_placements": ok_place / max(1, n_place),
        "physics_stable_bins": ok_bins / episodes,
        "episodes": episodes,
        "placements": n_place,
        "physics_ms_per_placement_median": float(np.median(phys_ms)) if phys_ms else 0.0,
    }


# The rule the random reachable states are packed under: the plain tree, as for every stored
# draw (so a seed reproduces its draw), independent of the rules under audit.
_STATES_RULE = "stacking_tree:lp=0,margin=0.05"


def estimator_time_us(rule: str, seqset, states: int = 20, seed: int = 0) -> dict:
    """Median µs for the rule's full mask of one item (all 2·L·W LPs) on packed states."""
    bin_size = tuple(int(v) for v in seqset.bin_size)
    r = get_rule(rule)
    rng = np.random.default_rng(seed)
    env = OnlineBPPEnv(bin_size=bin_size, sequences=seqset, stability=_STATES_RULE)
    pol = get_policy("dblf")
    ts = []
    for i in range(states):
        seq, vol = sequence_with_volumes(seqset, i)
        obs, _ = env.reset(options={"sequence": seq, "volumes": vol})
        steps = int(rng.integers(5, 25))
        for _ in range(steps):
            obs, _, term, _, _ = env.step(pol.act(obs))
            if term:
                break
        b = env.state.bin
        item = obs["boxes"][0] if obs["boxes"][0].any() else np.array([2, 2, 2])
        c = b.copy()
        r.mask(c, item)
        t0 = time.perf_counter()
        reps = 20
        for _ in range(reps):
            r.mask(c, item)
        ts.append((time.perf_counter() - t0) / reps * 1e6)
    lps = 2 * bin_size[0] * bin_size[1]
    med = float(np.median(ts))
    return {"us_per_mask": med, "us_per_lp": med / lps}


def lifted_candidates(none, b, item) -> list[tuple[int, int, int]]:
    """The placements ``(o, x, y)`` of ``item`` on ``b`` that fit (``none``: the rule
    without stability) off the floor (z > 0), a square item's two orientations counted once:
    the candidates a stability audit samples from."""
    z = np.empty((2, b.L, b.W), dtype=np.int32)
    free = none.mask(b, item, z_out=z)  # the mask also gives each LP's height
    return [(int(o), int(x), int(y)) for o, x, y in np.argwhere(free & (z > 0))
            if not (o == 1 and item[0] == item[1])]


def sample_candidates(seqset, n_samples: int, checker, rules, seed: int = 0,
                      per_state: int = 8, progress=None) -> dict:
    """Physics-labelled candidate LPs on random reachable states; every rule's verdicts."""
    bin_size = tuple(int(v) for v in seqset.bin_size)
    rng = np.random.default_rng(seed)
    env = OnlineBPPEnv(bin_size=bin_size, sequences=seqset, stability=_STATES_RULE)
    rule_objs = {name: get_rule(name) for name in rules}
    none = get_rule("none")
    labels, verdicts, label_ms, skipped = [], {name: [] for name in rules}, [], 0
    cases = []
    i = 0
    while len(labels) < n_samples:
        seq, vol = sequence_with_volumes(seqset, i % len(seqset))
        i += 1
        pol = get_policy("random", seed=seed + i)
        pol.reset(seed + i)
        obs, _ = env.reset(options={"sequence": seq, "volumes": vol})
        steps = int(rng.integers(3, 30))
        term = False
        for _ in range(steps):
            obs, _, term, _, _ = env.step(pol.act(obs))
            if term:
                break
        b = env.state.bin
        if term or b.n == 0:
            continue
        item = np.asarray(obs["boxes"][0])
        cand = lifted_candidates(none, b, item)
        if not cand:
            continue
        sc = checker.scene(b)
        if not sc.base_label.stable:
            skipped += 1
            continue
        masks = {name: r.mask(b.copy(), item) for name, r in rule_objs.items()}
        pick = rng.permutation(len(cand))[:per_state]
        for j in pick:
            o, x, y = cand[j]
            lab = sc.label((item, o, x, y))
            label_ms.append(lab.seconds * 1e3)
            labels.append(lab.stable)
            for name in rules:
                verdicts[name].append(bool(masks[name][o, x, y]))
            cases.append({"state": i - 1, "boxes": b.boxes[: b.n].tolist(),
                          "item": [int(v) for v in item],
                          "o": o, "x": x, "y": y, "physics": lab.stable,
                          "moved_item": lab.moved_item,
                          "displacement": round(lab.max_displacement, 4),
                          "tilt_deg": round(lab.max_tilt_deg, 3)})
            if progress:
                progress(1)
            if len(labels) >= n_samples:
                break
    lab = np.array(labels)
    acc = {}
    for name in rules:
        v = np.array(verdicts[name])
        fs = (v & ~lab).sum()
        fu = (~v & lab).sum()
        acc[name] = {
            "agreement": float((v == lab).mean()),
            "false_stable_rate": float(fs / len(lab)),
            "false_unstable_rate": float(fu / len(lab)),
            "false_stable": int(fs),
            "false_unstable": int(fu),
            "predicted_stable": int(v.sum()),
            "samples": int(len(lab)),
        }
        for c, vv in zip(cases, v):
            c[name] = bool(vv)
    return {"accuracy": acc, "physics_stable_samples": int(lab.sum()),
            "physics_ms_per_label_median": float(np.median(label_ms)),
            "states_skipped_unstable_base": skipped, "cases": cases}


def run_audit(rules, policy: str, seqset, episodes: int, samples: int, seed: int = 0,
              progress=None) -> dict:
    from bpp3d.stability.physics import PhysicsChecker

    out: dict = {"policy": policy, "dataset": getattr(seqset, "kind", "file"),
                 "bin": [int(v) for v in seqset.bin_size], "episodes": episodes,
                 "rules": {}}
    with PhysicsChecker.for_bin(int(seqset.bin_size[0])) as ck:
        out["physics"] = {k: getattr(ck, k) for k in ("cell_size", "pos_tol", "tilt_tol_deg",
                                                       "edge_margin", "settle_steps",
                                                       "time_step", "friction")}
        for rule in rules:
            r = packing_audit(rule, policy, seqset, episodes, ck, seed, progress)
            r.update({"estimator_" + k: v for k, v in estimator_time_us(rule, seqset).items()})
            r["estimator_us_per_eval"] = r["estimator_us_per_mask"]
            out["rules"][rule] = r
        if samples > 0:
            acc = sample_candidates(seqset, samples, ck, rules, seed, progress=progress)
            out["accuracy"] = acc.pop("accuracy")
            out["accuracy_details"] = {k: v for k, v in acc.items() if k != "cases"}
            out["cases"] = acc["cases"]
        ms = [r["physics_ms_per_placement_median"] for r in out["rules"].values()]
        out["physics_ms_per_check"] = float(np.median(ms)) if ms else None
        if samples > 0:
            out["physics_ms_per_label"] = out["accuracy_details"]["physics_ms_per_label_median"]
    for rule, r in out["rules"].items():
        pm = out["physics_ms_per_check"] or 0.0
        r["speedup_vs_physics"] = pm * 1e3 / r["estimator_us_per_eval"] if pm else None
    return out
