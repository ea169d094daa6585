"""``bpp3d bench``: mask time per rule, env steps per second and a shipped model's forward
pass (medians, one core).

Each figure comes with a baseline measured in the same run: the plain-Python reference mask
(:mod:`bpp3d.stability.reference`, one LP at a time) for the mask; ``--quick`` times it at
10×10 only. The model's channels-last pass against its contiguous one.
"""

from __future__ import annotations

import time

import numpy as np

from bpp3d.core.bin import Bin


def bench_scene(resolution: int, items: int = 30, seed: int = 0) -> Bin:
    """A bin with ~``items`` boxes packed by DBLF under the centroid rule (RS items)."""
    from bpp3d.agents.heuristics import DBLF
    from bpp3d.env.env import OnlineBPPEnv

    R = resolution
    env = OnlineBPPEnv(bin_size=(R, R, R), sequences="rs", stability="centroid")
    rng = np.random.default_rng(seed)
    unit = R // 10
    # small items first so ~30 fit, then the usual mix
    seq = np.concatenate([rng.integers(1, 4, (items, 3)), rng.integers(1, 6, (200, 3))]) * unit
    obs, _ = env.reset(options={"sequence": seq})
    pol = DBLF()
    while env.state.bin.n < items:
        obs, _, term, _, _ = env.step(pol.act(obs))
        if term:
            break
    return env.state.bin


def _median_time(fn, repeats: int, min_time: float = 0.2) -> float:
    fn()
    ts = []
    t_end = time.perf_counter() + min_time
    while len(ts) < repeats or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        if len(ts) > 100 * repeats:
            break
    return float(np.median(ts))


def at_resolution(name: str, R: int) -> str:
    """A rule name for an R×R bin of 1 m: ``drift=5cm`` becomes ``drift`` in cells."""
    if "drift=" in name and name.endswith("cm"):
        head, _, v = name.rpartition("drift=")
        return f"{head}drift={float(v[:-2]) * R / 100:g}"
    return name


def mask_times(rules=("none", "heuristic", "centroid", "stacking_tree"), resolutions=(10, 100),
               reference_resolutions=(10, 100)) -> dict:
    from bpp3d.stability.reference import reference_mask
    from bpp3d.stability.rules import get_rule

    out: dict = {"mask_ms": {}, "reference_mask_ms": {}, "scene_items": {}}
    for R in resolutions:
        b = bench_scene(R)
        out["scene_items"][str(R)] = b.n
        item = np.array([3, 2, 2]) * (R // 10)
        for name in rules:
            rule = get_rule(at_resolution(name, R))
            m = np.zeros((2, R, R), np.uint8)
            z = np.empty((2, R, R), np.int32)
            t = _median_time(lambda: rule.mask(b, item, m, z), 200)
            out["mask_ms"].setdefault(name, {})[str(R)] = t * 1e3
            if R in reference_resolutions and name in ("none", "heuristic", "centroid"):
                tr = _median_time(lambda: reference_mask(b, item, name), 3, 0.0)
                out["reference_mask_ms"].setdefault(name, {})[str(R)] = tr * 1e3
    return out


def bin_ops_us(resolutions=(10, 100)) -> dict:
    """µs for Bin.copy() and for one place+undo on the bench scene, without and with the
    stacking tree attached (lookahead search does thousands of these per decision)."""
    from bpp3d.stability.rules import get_rule

    out: dict = {}
    for R in resolutions:
        b = bench_scene(R)
        b.tree = None
        item = np.array([2, 2, 1]) * (R // 10)
        x, y = 0, 0
        d = {"copy": _median_time(b.copy, 200) * 1e6,
             "place_undo": _median_time(lambda: (b.place(item, 0, x, y), b.undo()), 200) * 1e6}
        get_rule("stacking_tree").tree_of(b)
        d["copy_with_tree"] = _median_time(b.copy, 200) * 1e6
        d["place_undo_with_tree"] = _median_time(lambda: (b.place(item, 0, x, y), b.undo()),
                                                 200) * 1e6
        out[str(R)] = d
    return out


def env_steps_per_s(resolution: int, seconds: float = 2.0, stability="centroid") -> float:
    from bpp3d.env.env import OnlineBPPEnv

    R = resolution
    env = OnlineBPPEnv(bin_size=(R, R, R), sequences="rs", stability=stability)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        idx = np.flatnonzero(obs["mask"])
        a = np.unravel_index(idx[rng.integers(len(idx))], obs["mask"].shape)
        obs, _, term, trunc, _ = env.step(a)
        steps += 1
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def policy_ms(name: str = "pretrained:rs-10", batches=(1, 16, 160), repeats: int = 20) -> dict:
    """ms (median) for one greedy pass of a shipped model over B states on its own grid (random
    height maps and masks), one thread: ``nchw`` with contiguous weights and states, ``nhwc``
    channels-last, as :meth:`bpp3d.agents.policy.NetPolicy.load` keeps them. ``{}`` without
    torch. The lookahead search's batches are 10–20 states, the critic's ~150."""
    try:
        import torch
    except ImportError:
        return {}
    from bpp3d.agents.registry import get_policy

    pol = get_policy(name)
    model, cfg = pol.model, pol.model.cfg
    rng = np.random.default_rng(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out: dict = {"policy": name, "nchw": {}, "nhwc": {}}
    try:
        for fmt in ("nchw", "nhwc"):
            mf = torch.channels_last if fmt == "nhwc" else torch.contiguous_format
            model.to(memory_format=mf)
            for B in batches:
                s = torch.rand(B, 6, cfg.L, cfg.W, generator=torch.Generator().manual_seed(0))
                s = s.contiguous(memory_format=mf)
                m = torch.as_tensor(rng.random((B, 2, cfg.L, cfg.W)) < 0.3)
                with torch.no_grad():
                    out[fmt][str(B)] = 1e3 * _median_time(lambda: model.greedy(s, m), repeats)
    finally:
        model.to(memory_format=torch.channels_last if pol.channels_last
                 else torch.contiguous_format)
        torch.set_num_threads(threads)
    return out


DEFAULT_RULES = ("none", "heuristic", "centroid", "stacking_tree:lp=0", "stacking_tree",
                 "stacking_tree:drift=5cm")


def run(quick: bool = False, rules=DEFAULT_RULES) -> dict:
    res = mask_times(tuple(rules), reference_resolutions=(10,) if quick else (10, 100))
    secs = 0.5 if quick else 2.0
    res["env_steps_per_s"] = {str(R): env_steps_per_s(R, secs) for R in (10, 100)}
    res["bin_ops_us"] = bin_ops_us()
    res["policy_ms"] = policy_ms(repeats=5 if quick else 20)
    res["speedup_vs_reference"] = {
        rule: {R: res["reference_mask_ms"][rule][R] / v for R, v in d.items()
               if R in res["reference_mask_ms"][rule]}
        for rule, d in res["mask_ms"].items() if rule in res["reference_mask_ms"]}
    return res
