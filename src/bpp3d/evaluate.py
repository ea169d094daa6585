"""Evaluation of a policy on a sequence set (section 5): utilization, items, decision time.

Episodes are independent and seeded by index, so ``workers > 1`` (processes) gives exactly
the results of a serial run.

The evaluation itself is :mod:`bpp3d.agents.evaluation` (the agents layer, where training
evaluates); this module adds the lookahead search (``search=``, section 3.4), which wraps the
policy in each process, and is where the commands, the app and the scripts import it from.
"""

from __future__ import annotations

from bpp3d.agents import evaluation as _evaluation
from bpp3d.agents.registry import get_policy
from bpp3d.agents.evaluation import (_MODELS, _WARMED, EpisodeResult, _model_key,  # noqa: F401
                                     placements_jsonl, run_episode, warm_up, write_atomic)

_SEARCH_POLICIES: dict = {}


def _policy(name, seed: int, rule: str, search: dict | None):
    """The episode's policy; a lookahead search wraps one base policy per process (its worker
    pool, if any, is kept), reset per episode. A model (stateless, greedy) is loaded once per
    process, not once per episode."""
    if name == "bph-reorder" or not search:
        return _evaluation._policy(name, seed, rule, None)
    from bpp3d.search.lookahead import LookaheadPolicy, SearchConfig

    key = (name if isinstance(name, str) else id(name), rule, tuple(sorted(search.items())))
    if key not in _SEARCH_POLICIES:
        _SEARCH_POLICIES[key] = LookaheadPolicy(get_policy(name, seed=seed),
                                                SearchConfig(**search), rule)
    return _SEARCH_POLICIES[key]


def _check_search(search: dict) -> None:
    from bpp3d.search.lookahead import SearchConfig

    SearchConfig(**search)


def _run_chunk(args) -> list[EpisodeResult]:
    return _evaluation.run_chunk(args, _policy, run_episode, warm_up)


def _run_chunk_ray(policy, seqset, *rest) -> list[EpisodeResult]:
    return _run_chunk((policy, seqset, *rest))


def evaluate(policy: str, seqset, *, rule: str = "stacking_tree", episodes: int | None = None,
             seed: int = 0, workers: int = 1, record: bool = False, progress=None,
             ray_address: str | None = None, lookahead: int = 1,
             search: dict | None = None, reorder: bool = False,
             warm: bool = True, drift_cm: float = 0.0, drift_prob: float = 0.0,
             density=None, fragile=None, threads: int = 1) -> dict:
    """Evaluate ``policy`` on the first ``episodes`` sequences of ``seqset``: in this process,
    in ``workers`` local processes, or as tasks on the Ray cluster at ``ray_address`` (with a
    root-parallel search, the episodes run here and the search workers are Ray actors).
    ``lookahead`` k > 1 shows the policy the next k items; ``search`` (SearchConfig fields)
    makes it decide by searching their virtual orders (section 3.4); ``reorder`` lets OnlineBPH
    place any of the k items (``policy="bph"``). ``warm``: run :func:`warm_up` in each process
    before its first timed decision (False only to show that it changes no result).
    ``drift_cm``, ``drift_prob``: the robot's placement drift, on the grid
    (:class:`~bpp3d.env.drift.DriftModel`, episode i's draws seeded by ``seed + i``).
    ``density`` ((lo, hi)) and ``fragile`` ((p, lo, hi)): per-box masses and load limits
    the env draws (:class:`~bpp3d.core.items.Density`, :class:`~bpp3d.core.items.Fragile`;
    seeded as the drift), recorded in the placements. ``threads``: torch's intra-op threads
    in each process (a model policy)."""
    return _evaluation.run(_run_chunk, _run_chunk_ray, policy, seqset, rule=rule,
                           episodes=episodes, seed=seed, workers=workers, record=record,
                           progress=progress, ray_address=ray_address, lookahead=lookahead,
                           search=search, check_search=_check_search, reorder=reorder,
                           warm=warm, drift_cm=drift_cm, drift_prob=drift_prob,
                           density=density, fragile=fragile, threads=threads)


#: Named suites of data kinds (:mod:`bpp3d.core.datasets`): ``transfer`` holds distributions
#: no shipped model was trained on.
SUITES = {"transfer": ("rs64", "rs-skew", "guillotine")}


def suite_policies(resolution: int = 10) -> list[str]:
    """The default policies of a suite: ``br`` (the strongest heuristic) and every shipped
    network of the R×R×R grid."""
    from bpp3d.agents.registry import pretrained_for

    return ["br", *pretrained_for((resolution,) * 3)]


def _paired(u, base) -> tuple[float, float]:
    """Mean of the paired differences ``u - base`` and its standard error (0 for one pair)."""
    import numpy as np

    d = np.asarray(u, dtype=np.float64) - np.asarray(base, dtype=np.float64)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
    return float(d.mean()), se


def evaluate_suite(suite: str, policies=None, *, episodes: int = 200, resolution: int = 10,
                   rule: str = "stacking_tree", seed: int = 0, workers: int = 1,
                   baseline: str = "br", progress=None) -> dict:
    """Evaluate each policy on the first ``episodes`` sequences of every data set of
    ``suite`` (its fixed test sets, :func:`bpp3d.core.datasets.test_set`) with
    :func:`evaluate`. Each row is one set × policy: utilization mean and standard error, and
    the paired difference against ``baseline`` on the same sequences with its standard error;
    ``below`` flags a policy under the baseline by more than one SE."""
    import numpy as np

    from bpp3d.agents.registry import get_policy
    from bpp3d.core import datasets

    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose from {', '.join(SUITES)}")
    policies = list(suite_policies(resolution) if policies is None else policies)
    if not policies:
        raise ValueError("no policies to evaluate")
    for p in dict.fromkeys([baseline, *policies]):
        get_policy(p)  # unknown names: one line before any work
    order = list(dict.fromkeys([baseline, *policies]))
    rows = []
    for kind in SUITES[suite]:
        ss = datasets.test_set(kind, resolution)
        n = min(int(episodes), len(ss))
        per = {}
        for p in order:
            s = evaluate(p, ss, rule=rule, episodes=n, seed=seed, workers=workers,
                         progress=progress)["summary"]
            per[p] = s
        base = per[baseline]["utilization_per_episode"]
        for p in order:
            s = per[p]
            u = np.asarray(s["utilization_per_episode"], dtype=np.float64)
            se = float(u.std(ddof=1) / np.sqrt(len(u))) if len(u) > 1 else 0.0
            diff, dse = _paired(u, base)
            rows.append({"dataset": kind, "policy": p, "episodes": n,
                         "utilization_mean": float(u.mean()), "utilization_se": se,
                         "diff_vs_baseline": diff, "diff_se": dse,
                         "below": bool(p != baseline and diff < -dse),
                         "items_mean": s["items_mean"],
                         "decision_ms_median": s["decision_ms_median"]})
    return {"suite": suite, "sets": list(SUITES[suite]), "policies": order,
            "baseline": baseline, "resolution": int(resolution), "stability": rule,
            "episodes": int(episodes), "seed": seed, "rows": rows,
            "below": [f"{r['policy']} on {r['dataset']}" for r in rows if r["below"]]}
