"""Evaluation of a policy on a sequence set (section 5): utilization, items, decision time.

Episodes are independent and seeded by index, so ``workers > 1`` (processes) gives exactly
the results of a serial run.

This is the evaluation of a policy as it is, at the agents layer (training's held-out
evaluation runs here). :func:`bpp3d.evaluate.evaluate` is the same evaluation with the
lookahead search (``search=``) on top: it hands :func:`run` its own chunk functions, which
wrap the policy in the search in each process.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import numpy as np

from bpp3d.agents.registry import get_policy
from bpp3d.env.env import OnlineBPPEnv
from bpp3d.io import write_text_atomic


@dataclass
class EpisodeResult:
    utilization: float
    items: int
    decision_ms: list[float]
    placements: list[dict] = field(default_factory=list)
    fallbacks: int = 0  # lookahead decisions left to the plain policy (no order scored)
    simulations: list[int] = field(default_factory=list)  # per lookahead search
    drifted: int = 0      # boxes that landed off their planned LP (the env's drift)
    corrections: int = 0  # times a drifted box was taken back and placed again


def run_episode(env: OnlineBPPEnv, policy, seq, vol, record: bool = False,
                seed: int | None = None) -> EpisodeResult:
    """Pack one sequence. A decision's time is the item's mask computation plus ``act``.
    ``seed`` seeds the env's ``np_random`` (its drift, if any) for this episode.

    A policy with ``reorders = True`` (BPP-k with re-ordering) picks one of the visible items
    and its placement by ``choose(obs, env)``; the episode then ends when no visible item
    fits."""
    if hasattr(policy, "bind"):  # a search policy simulates on the env's own bin
        policy.bind(env)
    obs, info = env.reset(seed=seed, options={"sequence": seq, "volumes": vol})
    times, drifted, corrections = [], 0, 0
    reorders = getattr(policy, "reorders", False)
    fb0 = getattr(policy, "fallbacks", 0)
    sims0 = len(getattr(policy, "simulations", ()))
    terminated = not reorders and not obs["mask"].any()
    while not terminated:
        t0 = time.perf_counter()
        if reorders:
            j, action = policy.choose(obs, env)
            if j is None:
                break
            obs = env.reorder(j)
        else:
            action = policy.act(obs)
        times.append((time.perf_counter() - t0) * 1e3 + env.mask_ms)
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("invalid"):
            raise RuntimeError(f"policy {policy.name!r} chose an infeasible action {action}")
        drifted += info.get("drift", [0, 0]) != [0, 0]
        corrections += info.get("corrections", 0)
        terminated = (env.state.done if reorders else terminated) or truncated
    placements = [p.to_dict() for p in env.state.bin.placements()] if record else []
    if env.state.masses is None:  # uniform density: the mass is the volume, left out
        for p in placements:
            p.pop("mass", None)
    return EpisodeResult(env.state.bin.utilization, env.state.bin.n, times, placements,
                         getattr(policy, "fallbacks", 0) - fb0,
                         list(getattr(policy, "simulations", [])[sims0:]), drifted, corrections)


_WARMED: set = set()
_MODELS: dict = {}


def _model_key(name):
    """A cache key for a model policy named by string (with the mtimes of the files it
    names: a model path, a lookahead's ``after=FILE``), else None (a heuristic, or a file
    that is not there: ``get_policy`` says so)."""
    import os
    import re

    if not isinstance(name, str):
        return None
    files = [f for f in re.findall(r"after=([^,]+)", name) if not f.startswith("pretrained:")]
    if name.startswith("sb3:") or (name.endswith(".pt") and "+" not in name):
        files.append(name.removeprefix("sb3:"))
    if not files:
        return name if name.startswith("pretrained:") else None
    if not all(os.path.isfile(f) for f in files):
        return None
    return (name, tuple(os.stat(f).st_mtime_ns for f in files))


def _policy(name, seed: int, rule: str, search: dict | None):
    """The episode's policy. A model (stateless, greedy) is loaded once per process, not once
    per episode. ``rule`` and ``search`` are for :func:`bpp3d.evaluate._policy`, which wraps
    the policy in a lookahead search; here there is none."""
    if name == "bph-reorder":
        from bpp3d.agents.heuristics import ReorderBPH

        return ReorderBPH()
    if search:
        raise ValueError("a lookahead search needs bpp3d.evaluate.evaluate")
    key = _model_key(name)
    if key is None:
        return get_policy(name, seed=seed)
    if key not in _MODELS:
        _MODELS[key] = get_policy(name, seed=seed)
    return _MODELS[key]


def warm_up(env: OnlineBPPEnv, policy, seq, vol) -> None:
    """Compile (or load) the kernels before the first timed decision: the rule's on scratch
    bins, every path (:func:`bpp3d.stability.rules.warm_up`), then the policy's on the first
    items of ``seq`` (JIT dispatch, torch's first forward pass, caches). Changes no result:
    every episode resets the env and the policy."""
    from bpp3d.stability.rules import warm_up as warm_rule

    warm_rule(env.rule)
    n = max(3, env.k + 2)
    run_episode(env, policy, seq[:n], vol[:n])


def run_chunk(args, make_policy, play_episode, warm_policy) -> list[EpisodeResult]:
    """One chunk of episodes (a job of :func:`run`) in this process: ``make_policy(name, seed,
    rule, search)`` gives each episode's policy, ``warm_policy`` (:func:`warm_up`) runs once
    per process and policy before the first timed decision, ``play_episode``
    (:func:`run_episode`) plays each episode."""
    (policy_name, seqset, indices, bin_size, rule, seed, record, lookahead, search,
     warm, drift, threads) = args
    # the env plays the set's sequences (its own generator would check the bin against the
    # default item set, which a non-unit set at an odd resolution does not divide)
    env = OnlineBPPEnv(bin_size=bin_size, sequences=seqset, stability=rule, lookahead=lookahead,
                       **drift)
    from bpp3d.env.generator import sequence_with_volumes

    key = (policy_name if isinstance(policy_name, str) else id(policy_name), bin_size, rule,
           lookahead, str(search))
    if warm and indices and key not in _WARMED:  # once per process, so that the first
        _WARMED.add(key)                         # timed decision is not an outlier
        seq, vol = sequence_with_volumes(seqset, indices[0])
        warm_policy(env, make_policy(policy_name, seed, rule, search), seq, vol)
    import sys

    if "torch" in sys.modules:  # a model policy: one tiny forward pass a decision, so
        sys.modules["torch"].set_num_threads(threads)  # intra-op threads only contend
        # (default 1; a batched search on an otherwise idle machine may use more)
    out = []
    for i in indices:
        policy = make_policy(policy_name, seed + i, rule, search)
        policy.reset(seed + i)
        seq, vol = sequence_with_volumes(seqset, i)
        out.append(play_episode(env, policy, seq, vol, record, seed=seed + i))
    return out


def _run_chunk(args) -> list[EpisodeResult]:
    return run_chunk(args, _policy, run_episode, warm_up)


def _run_chunk_ray(policy, seqset, *rest) -> list[EpisodeResult]:
    return _run_chunk((policy, seqset, *rest))


def evaluate(policy: str, seqset, *, rule: str = "stacking_tree", episodes: int | None = None,
             seed: int = 0, workers: int = 1, record: bool = False, progress=None,
             ray_address: str | None = None, lookahead: int = 1, reorder: bool = False,
             warm: bool = True, drift_cm: float = 0.0, drift_prob: float = 0.0,
             density=None, fragile=None, threads: int = 1) -> dict:
    """Evaluate ``policy`` (a name or a policy) on the first ``episodes`` sequences of
    ``seqset``: in this process, in ``workers`` local processes, or as tasks on the Ray cluster
    at ``ray_address``. ``lookahead`` k > 1 shows the policy the next k items; ``reorder`` lets
    OnlineBPH place any of the k items (``policy="bph"``). ``warm``: run :func:`warm_up` in each
    process before its first timed decision (False only to show that it changes no result).
    ``drift_cm``, ``drift_prob``: the robot's placement drift, on the grid
    (:class:`~bpp3d.env.drift.DriftModel`, episode i's draws seeded by ``seed + i``).
    ``density`` ((lo, hi)) and ``fragile`` ((p, lo, hi)): per-box masses and load limits
    the env draws (:class:`~bpp3d.core.items.Density`, :class:`~bpp3d.core.items.Fragile`;
    seeded as the drift), recorded in the placements. ``threads``: torch's intra-op threads
    in each process (a model policy).
    With a lookahead search: :func:`bpp3d.evaluate.evaluate`."""
    return run(_run_chunk, _run_chunk_ray, policy, seqset, rule=rule, episodes=episodes,
               seed=seed, workers=workers, record=record, progress=progress,
               ray_address=ray_address, lookahead=lookahead, reorder=reorder, warm=warm,
               drift_cm=drift_cm, drift_prob=drift_prob,
               density=density, fragile=fragile, threads=threads)


def run(run_job, run_job_ray, policy, seqset, *, rule: str = "stacking_tree",
        episodes: int | None = None, seed: int = 0, workers: int = 1, record: bool = False,
        progress=None, ray_address: str | None = None, lookahead: int = 1,
        search: dict | None = None, check_search=None, reorder: bool = False,
        warm: bool = True, drift_cm: float = 0.0, drift_prob: float = 0.0,
        density=None, fragile=None, threads: int = 1) -> dict:
    """:func:`evaluate`, its jobs (chunks of episodes) run by ``run_job(job)`` (here, or in a
    local process: a module-level function) or ``run_job_ray(policy, seqset, *rest)`` (a Ray
    task).
    ``search`` rides along in the jobs, to the chunk functions, and is reported in the
    summary; ``check_search(search)`` raises on bad options before anything runs (with a
    root-parallel search on Ray, the episodes run here and the search workers are Ray
    actors)."""
    from bpp3d.env.drift import DriftModel

    if not 1 <= int(threads) <= 256:
        raise ValueError(f"threads must be in [1, 256], got {threads}")
    dm = DriftModel(drift_cm, drift_prob)  # fail early on bad values
    drift = {"drift_cm": dm.drift_cm, "drift_prob": dm.drift_prob} if dm.active else {}
    from bpp3d.core.items import Density, Fragile

    dens, frag = Density.of(density), Fragile.of(fragile)  # fail early on bad values
    if dens is not None:  # (env options that ride along with the drift's)
        drift["density"] = (dens.lo, dens.hi)
    if frag is not None:
        drift["fragile"] = (frag.p, frag.lo, frag.hi)
    if search and check_search:
        check_search(search)  # fail early on bad options
    base = get_policy(policy, seed=seed)  # fail early on an unknown name
    if search and hasattr(base, "plan"):  # its act() needs the real bin, not a virtual one
        raise ValueError(f"{policy!r} is itself a one-item search (+critic, +fits); with "
                         "--search give the plain policy")
    if hasattr(base, "factor"):  # and on a model whose grid does not divide the bin's
        base.factor(seqset.bin_size)
    if reorder:  # BPP-k with re-ordering: OnlineBPH's relaxed setting
        if policy != "bph" or search:
            raise ValueError("re-ordering is OnlineBPH's setting: use --policy bph --reorder "
                             "(without --search)")
        policy = "bph-reorder"
    n = len(seqset) if episodes is None else min(int(episodes), len(seqset))
    if n <= 0:
        raise ValueError("nothing to evaluate: 0 episodes")
    bin_size = tuple(int(v) for v in seqset.bin_size)
    chunk = max(1, min(25, n // max(1, 4 * workers)))
    # root-parallel search on Ray: the episodes run here, one at a time, and each decision's
    # search workers are actors on the cluster (section 3.4)
    ray_search = bool(ray_address and search and int(search.get("workers", 1)) > 1)
    if ray_search:
        search = dict(search, ray=True)
    jobs = [(policy, seqset, list(range(s, min(n, s + chunk))), bin_size, rule, seed, record,
             int(lookahead), search, bool(warm), drift, int(threads))
            for s in range(0, n, chunk)]
    results: list[EpisodeResult] = []
    if ray_address:
        from bpp3d.agents.vec import ray_init

        ray = ray_init(ray_address)
    if ray_address and not ray_search:
        task = ray.remote(num_cpus=1)(run_job_ray)
        pol_ref, ss_ref = ray.put(policy), ray.put(seqset)
        refs = [task.remote(pol_ref, ss_ref, *job[2:]) for job in jobs]
        for ref in refs:  # in order: the same results as a serial run
            res = ray.get(ref)
            results.extend(res)
            if progress:
                progress(len(res))
    elif workers <= 1 or ray_search:
        for job in jobs:
            results.extend(run_job(job))
            if progress:
                progress(len(job[2]))
    else:
        import multiprocessing as mp
        import sys

        # fork is fast, but a process that has run torch (a model policy) deadlocks its forked
        # children in the OpenMP pool: spawn fresh interpreters then
        ctx = mp.get_context("spawn" if "torch" in sys.modules else "fork")
        with ctx.Pool(workers) as pool:
            for res in pool.imap(run_job, jobs):
                results.extend(res)
                if progress:
                    progress(len(res))
    util = np.array([r.utilization for r in results])
    items = np.array([r.items for r in results])
    dms = np.concatenate([np.asarray(r.decision_ms) for r in results]) if results else np.zeros(1)
    summary = {
        "policy": policy if isinstance(policy, str) else getattr(policy, "name", "policy"),
        "dataset": getattr(seqset, "kind", "file"),
        "resolution": bin_size[0],
        "bin": list(bin_size),
        "stability": rule,
        "lookahead": int(lookahead),
        "search": search or None,
        "episodes": n,
        "threads": int(threads),
        "seed": seed,
        "drift_cm": dm.drift_cm,
        "drift_prob": dm.drift_prob,
        "density": None if dens is None else [dens.lo, dens.hi],
        "fragile": None if frag is None else [frag.p, frag.lo, frag.hi],
        "utilization_mean": float(util.mean()),
        "utilization_std": float(util.std()),
        "items_mean": float(items.mean()),
        "items_std": float(items.std()),
        "decision_ms_median": float(np.median(dms)) if len(dms) else 0.0,
        "decision_ms_p99": float(np.percentile(dms, 99)) if len(dms) else 0.0,
        # per sequence, in order: paired comparisons of two runs on the same sequences
        "utilization_per_episode": [round(float(u), 6) for u in util],
        "items_per_episode": [int(v) for v in items],
    }
    if dm.active:
        boxes = max(1, int(items.sum()))
        summary["drifted_share"] = sum(r.drifted for r in results) / boxes
        summary["corrections_per_episode"] = float(np.mean([r.corrections for r in results]))
    if search:
        summary["fallbacks"] = int(sum(r.fallbacks for r in results))
        sims = [n for r in results for n in r.simulations]
        summary["simulations_median"] = float(np.median(sims)) if sims else 0.0
    return {"summary": summary, "episodes": results}


def write_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically: never a partial file."""
    write_text_atomic(path, text)


def placements_jsonl(results: list[EpisodeResult], bin_size) -> str:
    lines = [json.dumps({"bin": list(bin_size), "placements": r.placements,
                         "utilization": r.utilization}) for r in results]
    return "\n".join(lines) + "\n"
