"""Several pallets at once (mixed-case palletizing): each box of a stream goes to one of N open
pallets, at the placement the per-pallet policy picks there.

The cell has N pallet places, each holding an open pallet (a :class:`~bpp3d.core.bin.Bin`
under the env's rule, ``stacking_tree`` by default). For every box the *pallet choice* picks
among the open pallets where the policy has a feasible placement:

- ``first_fit``: the first in opening order.
- ``best_fit``: the best score of the placement the policy picks there. A network policy with
  a critic (``pretrained:NAME``): the largest change of the pallet's value,
  E V(s'_p) − E V(s_p), over a fixed draw of next items (common random numbers, an item that
  fits nowhere scoring 0; :meth:`~bpp3d.search.critic.CriticLookahead.judge`). Placing the
  box on p changes p's value only and its reward is the same everywhere, so this is the
  pallet where the box costs the least future. A heuristic: the pallet left fullest, the
  volume the box traps under itself (cells of its footprint below its bottom) counted as
  lost — classic Best Fit with the waste of the placement; then opening order. The
  heuristics' own keys (``br``'s lateral contact) rank placements within one bin only.
- ``best_fit_height``: the lowest top of the pallet after the placement, then opening order.

When no open pallet can take the box, one open pallet is closed and a fresh one opened in
its place, which takes the box. Which one (``close``, :func:`bpp3d.env.pallets.close_key`,
shared with the ``bpp3d/MultiPallet-v0`` env): ``space`` (default), the one with the least
room left above its height map; ``fullest``, the most packed volume. The first opened wins
a remaining tie. A box that fits no empty pallet is *not placed*, and no pallet closes for
it. At the end of the stream every pallet is closed; pallets that
never got a box are not counted. With N = 1 and ``first_fit`` the first pallet gets exactly
the placements of a plain single-bin episode on the stream (the env's episode ends at the
first box that does not fit; here that box opens the next pallet).

The per-pallet policy may be a one-step lookahead (``brf+fits``, ``rs-10+critic``): it plays
its candidates on the pallet's own bin (its ``plan``, as in the planning service).

This sits in the search layer: it decides by trying the policy on several states and
comparing them, with the critic's judge of :mod:`bpp3d.search.critic`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from bpp3d.agents.heuristics import Policy, decide
from bpp3d.core.bin import Bin, check_bin_size, oriented
from bpp3d.env.env import item_mask, observation
from bpp3d.env.pallets import check_close, close_key
from bpp3d.stability.rules import Rule, get_rule


PALLET_CHOICES = ("first_fit", "best_fit", "best_fit_height")
CRITIC_SAMPLES = 4  # next-item draws of a network's best_fit (fixed for the whole stream)


def check_choice(choice: str) -> str:
    """``choice`` if it is a pallet choice, else ``ValueError`` naming them."""
    if choice not in PALLET_CHOICES:
        raise ValueError(f"unknown pallet choice {choice!r}; choose from "
                         f"{', '.join(PALLET_CHOICES)}")
    return choice


def fit_key(bin: Bin, item, o: int, x: int, y: int, z: int, choice: str = "best_fit") -> float:
    """The heuristic pallet choices' key of placing ``item`` at ``(o, x, y)``, level ``z``, on
    ``bin`` (smaller is better), in shares of the pallet's volume so that pallets of other
    sizes compare: ``best_fit`` the volume the box traps under itself (cells of its footprint
    below its bottom) less the packed volume — the pallet left fullest, the trapped volume
    counted as lost; ``best_fit_height`` the pallet's top after the placement."""
    a, b, h = oriented(item, o)
    hm = bin.heightmap
    if choice == "best_fit_height":
        return max(int(hm.max()), z + h) / bin.H
    trapped = a * b * z - int(hm[x:x + a, y:y + b].sum())
    return (trapped - bin.packed_volume) / (bin.L * bin.W * bin.H)


def check_pallets(n) -> int:
    """The number of open pallets, an integer ≥ 1."""
    try:
        v = int(n)
    except (TypeError, ValueError):
        raise ValueError(f"pallets must be an integer ≥ 1, got {n!r}") from None
    if v < 1 or float(v) != float(n):
        raise ValueError(f"pallets must be an integer ≥ 1, got {n!r}")
    return v


@dataclass
class Pallet:
    """One pallet: its opening order ``id``, the cell place ``slot`` it stands on, its bin and
    the boxes it got (indices into the stream, in placement order)."""

    id: int
    slot: int
    bin: Bin
    boxes: list[int] = field(default_factory=list)
    value: float | None = None  # E V(s) of the critic, cached until the pallet changes

    @property
    def utilization(self) -> float:
        return self.bin.utilization


@dataclass(frozen=True)
class Assignment:
    """Where box ``box`` of the stream went: pallet ``pallet`` (its id; -1: not placed) at
    ``action`` (o, x, y); ``closed``: the pallet closed to make room for it, if any."""

    box: int
    pallet: int
    action: tuple[int, int, int] | None
    closed: int | None = None


@dataclass
class _Candidate:
    pallet: Pallet
    action: tuple[int, int, int]
    z: int


class MultiPalletPlanner:
    """N open pallets, a per-pallet ``policy`` (``act(obs)`` on the env's observation) and a
    pallet ``choice`` and a closing rule ``close`` (module docstring). :meth:`place` one box
    at a time, then :meth:`finish`; ``closed`` lists the closed pallets in closing order."""

    def __init__(self, policy: Policy, pallets: int = 2, choice: str = "first_fit",
                 bin_size=(10, 10, 10), rule: str | Rule = "stacking_tree",
                 samples: int = CRITIC_SAMPLES, seed: int = 0, close: str = "space"):
        if getattr(policy, "reorders", False) or (hasattr(policy, "bind")
                                                   and not hasattr(policy, "plan")):
            raise ValueError(f"policy {getattr(policy, 'name', policy)!r} needs the env bound "
                             "to it (re-ordering); give a per-pallet policy")
        self.policy = policy
        self.n = check_pallets(pallets)
        self.choice = check_choice(choice)
        self.close = check_close(close)
        self.bin_size = check_bin_size(bin_size)
        self.rule = get_rule(rule)
        self.samples, self.seed = int(samples), int(seed)
        self._judge = None
        if choice == "best_fit" and hasattr(policy, "values") and hasattr(policy, "model"):
            from bpp3d.search.critic import CriticConfig, CriticLookahead

            self._judge = CriticLookahead(policy, CriticConfig(top=1, samples=self.samples))
        L, W, _ = self.bin_size
        self._mask = np.zeros((2, L, W), dtype=np.uint8)
        self._z = np.empty((2, L, W), dtype=np.int32)
        self._fits_empty: dict = {}
        self.reset()

    # -- life cycle --------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """N fresh pallets, nothing closed; the critic's next-item draw from ``seed``."""
        if seed is not None:
            self.seed = int(seed)
        self.opened = 0
        self.open: list[Pallet] = [self._new(s) for s in range(self.n)]
        self.closed: list[Pallet] = []
        self.policy.reset(self.seed)
        if self._judge is not None:
            self._judge.reset(self.seed)
            self._next_items = self._judge.draw(self.bin_size, self.samples)

    def _new(self, slot: int) -> Pallet:
        p = Pallet(self.opened, slot, Bin(*self.bin_size))
        self.opened += 1
        return p

    def _close(self, p: Pallet) -> None:
        self.open.remove(p)
        if p.bin.n:
            self.closed.append(p)

    def finish(self) -> list[Pallet]:
        """Close every open pallet (in opening order); the closed pallets with boxes."""
        for p in sorted(self.open, key=lambda q: q.id):
            self._close(p)
        return self.closed

    # -- one box -----------------------------------------------------------------------
    def _candidate(self, p: Pallet, item, volume: float) -> _Candidate | None:
        """The policy's placement of ``item`` on pallet ``p``, None when nothing is feasible."""
        m = item_mask(self.rule, p.bin, item, volume, self._mask, self._z)
        if not m.any():
            return None
        obs = observation(p.bin, np.asarray(item, np.int32)[None], m)
        o, x, y = (int(v) for v in decide(self.policy, p.bin, item, volume, obs, self.rule))
        if not m[o, x, y]:
            raise RuntimeError(f"policy {getattr(self.policy, 'name', '?')!r} chose an "
                               f"infeasible placement {(o, x, y)}")
        a, b, _ = oriented(item, o)
        return _Candidate(p, (o, x, y), p.bin.z_at(x, y, a, b))

    def _score(self, c: _Candidate, item) -> tuple:
        """best_fit/best_fit_height key of a candidate heuristic placement, smallest best."""
        return (fit_key(c.pallet.bin, item, *c.action, c.z, self.choice), c.pallet.id)

    def _value_gain(self, cands: list[_Candidate], item, volume: float) -> np.ndarray:
        """E V(s'_p) − E V(s_p) of each candidate (the network's critic)."""
        bins = []
        for c in cands:
            b = c.pallet.bin.copy()
            b.place(item, *c.action, volume=volume)
            bins.append(b)
        stale = [c.pallet for c in cands if c.pallet.value is None]
        v = self._judge.judge(bins + [p.bin for p in stale], self._next_items, self.rule)
        for p, val in zip(stale, v[len(cands):]):
            p.value = float(val)
        return v[:len(cands)] - np.array([c.pallet.value for c in cands])

    def _to_close(self) -> Pallet:
        """The pallet to close when no open one takes the box (``close``, module docstring)."""
        return max(self.open, key=lambda q: (close_key(q.bin, self.close), -q.id))

    def _fits_fresh(self, item, volume: float) -> bool:
        key = (tuple(int(v) for v in item), float(volume))
        if key not in self._fits_empty:
            m = item_mask(self.rule, Bin(*self.bin_size), item, volume)
            self._fits_empty[key] = bool(m.any())
        return self._fits_empty[key]

    def place(self, item, volume: float | None = None, box: int = -1) -> Assignment:
        """Put ``item`` (its true ``volume``, the grid volume by default; ``box``: its index
        in the stream) on a pallet; close and open pallets as needed."""
        item = np.asarray(item, np.int32)
        vol = float(np.prod(item.astype(np.float64))) if volume is None else float(volume)
        by_id = sorted(self.open, key=lambda q: q.id)
        chosen = None
        if self.choice == "first_fit":
            for p in by_id:
                chosen = self._candidate(p, item, vol)
                if chosen is not None:
                    break
        else:
            cands = [c for c in (self._candidate(p, item, vol) for p in by_id) if c is not None]
            if len(cands) == 1:  # nothing to compare
                chosen = cands[0]
            elif cands and self._judge is not None:
                gain = self._value_gain(cands, item, vol)
                chosen = cands[int(np.argmax(gain))]  # ties: the first opened
            elif cands:
                chosen = min(cands, key=lambda c: self._score(c, item))
        closed = None
        if chosen is None:
            if not self._fits_fresh(item, vol):
                return Assignment(box, -1, None)
            full = self._to_close()
            closed = full.id
            self._close(full)
            fresh = self._new(full.slot)
            self.open.append(fresh)
            chosen = self._candidate(fresh, item, vol)
        p = chosen.pallet
        p.bin.place(item, *chosen.action, volume=vol)
        p.boxes.append(box)
        p.value = None
        return Assignment(box, p.id, chosen.action, closed)


# -- streams and their report ------------------------------------------------------------

@dataclass
class StreamResult:
    """One stream packed: the closed pallets, where each box went, each box's decision time
    (ms: the masks, the policy's picks and the pallet choice, closing included)."""

    pallets: list[Pallet]
    assignments: list[Assignment]
    decision_ms: list[float]
    pallet_volume: float

    @property
    def placed_volume(self) -> float:
        return float(sum(p.bin.packed_volume for p in self.pallets))

    @property
    def lower_bound(self) -> int:
        """ceil(placed volume / pallet volume): no packing of these boxes uses fewer."""
        return max(1, math.ceil(self.placed_volume / self.pallet_volume - 1e-9))

    @property
    def unplaced(self) -> list[int]:
        return [a.box for a in self.assignments if a.pallet < 0]


def pack_stream(planner: MultiPalletPlanner, items: np.ndarray, volumes: np.ndarray,
                seed: int | None = None) -> StreamResult:
    """Pack a stream of boxes with ``planner`` (reset first), timing each decision."""
    planner.reset(seed)
    out, times = [], []
    for i, (item, vol) in enumerate(zip(items, volumes)):
        t0 = time.perf_counter()
        out.append(planner.place(item, vol, box=i))
        times.append((time.perf_counter() - t0) * 1e3)
    pallets = planner.finish()
    L, W, H = planner.bin_size
    return StreamResult(list(pallets), out, times, float(L * W * H))


def _mean_se(v) -> tuple[float, float]:
    v = np.asarray(v, dtype=np.float64)
    if len(v) == 0:
        return 0.0, 0.0
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0


def evaluate_pallets(policy: str, pallets: int = 2, choice: str = "first_fit", *,
                     streams: int = 3, length: int = 1000, kind: str = "rs",
                     resolution: int = 10, seed: int = 0, rule: str = "stacking_tree",
                     close: str = "space", warm: bool = True) -> dict:
    """Pack ``streams`` streams of ``length`` boxes (stream i seeded ``seed + i``) on
    ``pallets`` open pallets, closing by ``close``; the report of ``bpp3d pallets`` (its
    ``summary`` is JSON).

    Per stream: pallets used, the volume lower bound and their ratio; over all streams: the
    utilization of every closed pallet (mean ± SE), of the pallets closed *during* the stream
    (full ones: the last N closed at the end are partly filled), decision time median/p99."""
    from bpp3d.agents.registry import get_policy
    from bpp3d.env.generator import draw_stream

    check_pallets(pallets)
    check_choice(choice)
    check_close(close)
    if int(streams) < 1:
        raise ValueError(f"streams must be ≥ 1, got {streams}")
    bin_size = (int(resolution),) * 3
    pol = get_policy(policy, seed=seed)
    if hasattr(pol, "factor"):
        pol.factor(bin_size)
    planner = MultiPalletPlanner(pol, pallets, choice, bin_size, rule, seed=seed, close=close)
    data = [draw_stream(kind, length, bin_size, seed + i) for i in range(int(streams))]
    if warm:  # compile the kernels and the policy's first call before any timed decision
        from bpp3d.stability.rules import warm_up

        warm_up(planner.rule)
        pack_stream(planner, data[0][0][:40], data[0][1][:40])
    import sys

    if "torch" in sys.modules:  # one small forward pass a decision: intra-op threads contend
        sys.modules["torch"].set_num_threads(1)
    results = [pack_stream(planner, items, vols, seed + i)
               for i, (items, vols) in enumerate(data)]
    used = [len(r.pallets) for r in results]
    lb = [r.lower_bound for r in results]
    ratio = [u / b for u, b in zip(used, lb)]
    util = [p.utilization for r in results for p in r.pallets]
    k = int(pallets)
    full = [[p.utilization for p in r.pallets[:max(0, len(r.pallets) - k)]] for r in results]
    util_full = [u for f in full for u in f]
    dms = np.concatenate([np.asarray(r.decision_ms) for r in results])
    rm, rse = _mean_se(ratio)
    um, use = _mean_se(util)
    fm, fse = _mean_se(util_full)
    summary = {
        "policy": policy, "pallets": k, "pallet_choice": choice, "close": close,
        "dataset": kind,
        "resolution": int(resolution), "bin": list(bin_size), "stability": str(rule),
        "streams": int(streams), "stream_length": int(length), "seed": int(seed),
        "pallets_used": used, "lower_bound": lb, "ratio": [round(v, 6) for v in ratio],
        "ratio_mean": rm, "ratio_se": rse,
        "pallets_used_mean": float(np.mean(used)), "lower_bound_mean": float(np.mean(lb)),
        "utilization_mean": um, "utilization_se": use, "closed_pallets": len(util),
        "utilization_full_mean": fm if util_full else None,
        "utilization_full_se": fse if util_full else None,
        "full_pallets": len(util_full),
        "utilization_full_streams": [float(np.mean(f)) if f else None for f in full],
        "unplaced": int(sum(len(r.unplaced) for r in results)),
        "decision_ms_median": float(np.median(dms)),
        "decision_ms_p99": float(np.percentile(dms, 99)),
    }
    return {"summary": summary, "streams": results}
