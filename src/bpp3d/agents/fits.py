"""One-step lookahead for a heuristic at k = 1 (``NAME+fits``): keep room for the next box.

The heuristic's ``top`` best placements (its own order, ``ranked``) are each played on a copy
of the bin, and each resulting bin s'_a is judged by what the next box can still do there:

    Q(a) = E_{next item j} [ vol(j) · (1(j fits on s'_a) + w · 1(a second j fits on s'_a + j)) ]

the expected volume packed at the next step, and, with weight w (``second``), whether there
is room for a second box like it once the first stands where ``feasible_lp`` places it:
a place that takes one box of a size but not two is a ragged hole, the kind that ends an
episode a few boxes later. The next item is unknown, so the expectation
runs over ``samples`` item types drawn uniformly from the item set, the same draws for every
candidate (common random numbers). The heuristic's order breaks ties, and it is most often a
tie: when every draw still fits after the heuristic's own pick, that pick is the answer and
the other candidates are not played.

Why: an episode ends at the first box that fits nowhere (section 4.2). With cartons whose
sides are not whole cells the tops are ragged, and episodes end early on a large box that
finds no stable place (docs/results/heuristics.md). This keeps such places open. Like the
critic lookahead (:mod:`bpp3d.agents.critic`), it sees only the current item and assumes
the item distribution; unlike it, it needs no network.

With ``after=`` an after-state network (:mod:`bpp3d.agents.afterstate`, trained by
``bpp3d train-after --fresh`` on the returns of its own choices among these candidates)
ranks the candidates by the bins they leave, in one batched pass; with ``keep=N`` its N best,
in its order, go on to the judge above. A bin a whole multiple of the network's grid is
valued on its coarse lattice (a 20×20 network at 100×100).

With a bound environment (``bind(env)``, which ``evaluate`` does) the candidates are played
on the environment's own bin under its rule; the planning service calls ``plan`` with its
pallet's bin. Unbound, ``act`` is the heuristic's own choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpp3d.agents.heuristics import Policy


class NextItemDraws:
    """Next items drawn uniformly from an item set, on any bin: for the one-step lookaheads
    (``+fits`` and ``+critic``). ``reset(seed)`` reseeds the draws."""

    items: str = "125"

    def __init__(self):
        self.rng = np.random.default_rng(0)
        self._types: dict = {}

    def reset_draws(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(0 if seed is None else int(seed))

    def _item_types(self, bin_size) -> np.ndarray:
        key = tuple(int(v) for v in bin_size)
        if key not in self._types:
            from bpp3d.core.items import get_spec, item_set, item_set_units

            try:
                types = item_set(self.items, key)
            except ValueError:  # sides the set's lattice does not divide (a pallet in the
                spec = get_spec(self.items)  # service): the same fractions, rounded up
                u = item_set_units(self.items).astype(np.float64)
                types = np.ceil(u * np.array(key) / spec.divisions - 1e-9)
            self._types[key] = np.unique(np.asarray(types, np.int32), axis=0)
        return self._types[key]

    def draw(self, bin_size, n: int) -> np.ndarray:
        """``n`` next items drawn uniformly from the item set's types, (n, 3)."""
        types = self._item_types(bin_size)
        return types[self.rng.integers(len(types), size=n)]


@dataclass(frozen=True)
class FitsConfig:
    """``top`` candidates of the heuristic, ``samples`` next-item draws, the item set. The
    defaults were chosen on 200 RS sequences at 10×10 and 200 non-unit ones at 100×100 that
    are not test sets (docs/results/heuristics.md). ``after``: an after-state network's file
    (:mod:`bpp3d.agents.afterstate`) ranks the candidates by the bins they leave and picks
    the best; ``keep``: its ``keep`` best, in its order, go on to the judge instead."""

    top: int = 16
    samples: int = 64
    items: str = "125"
    second: float = 0.0
    after: str = ""
    keep: int = 0

    def __post_init__(self):
        if int(self.top) < 1:
            raise ValueError(f"fits top must be ≥ 1, got {self.top}")
        if int(self.samples) < 1:
            raise ValueError(f"fits samples must be ≥ 1, got {self.samples}")
        if not 0 <= float(self.second) < float("inf"):
            raise ValueError(f"fits second must be a number ≥ 0, got {self.second}")
        if int(self.keep) < 0 or (self.keep and not self.after):
            raise ValueError(f"fits keep={self.keep}: the after-state network's best N "
                             "for the judge, N ≥ 1, with after=")
        from bpp3d.core.items import get_spec

        get_spec(self.items)  # fails on an unknown set

    def spec(self) -> str:
        v = f",after={self.after}" if self.after else ""
        v += f",keep={self.keep}" if self.keep else ""
        return (f"top={self.top},samples={self.samples},items={self.items},"
                f"second={self.second:g}{v}")


def parse_options(opts: str, kinds: dict, what: str, usage: str) -> dict:
    """``{"top": 8, ...}`` from ``"top=8,items=nonunit"``: each key of ``kinds`` (its type:
    int, float or str) at most once per part; an unknown key or a bad number is a one-line
    ``ValueError`` naming ``what`` and the ``usage``. Shared by ``+fits`` and ``+critic``."""
    kw: dict = {}
    for part in filter(None, (p.strip() for p in opts.split(","))):
        key, eq, val = part.partition("=")
        if not eq or key not in kinds:
            raise ValueError(f"bad {what} option {part!r}: use {usage}")
        try:
            kw[key] = kinds[key](val)
        except ValueError:
            number = "whole number" if kinds[key] is int else "number"
            raise ValueError(f"bad {what} option {part!r}: {val!r} is not a {number}") \
                from None
    return kw


def parse_fits(opts: str) -> FitsConfig:
    """``FitsConfig`` from ``"top=8,samples=16,items=nonunit,second=1"`` (any subset; "" =
    defaults)."""
    return FitsConfig(**parse_options(opts, {"top": int, "samples": int, "items": str,
                                             "second": float, "after": str, "keep": int},
                                      "fits", "top=N, samples=N, items=SET, second=W, "
                                      "after=FILE, keep=N"))


def play(b, item, placements: list, **place) -> list:
    """A copy of bin ``b`` for each (o, x, y) of ``placements``, with ``item`` placed there
    as the environment places it (``place``: its ``mass``/``volume``/``max_load``)."""
    bins = []
    for a in placements:
        c = b.copy()
        c.place(item, *a, **place)
        bins.append(c)
    return bins


class FitsLookahead(NextItemDraws, Policy):
    """A heuristic with ``ranked(obs, n)`` that picks among its ``top`` placements the one
    leaving the most room for the next box (module docstring). Named ``BASE+fits[:OPTIONS]``,
    e.g. ``brf+fits:items=nonunit``."""

    def __init__(self, base, cfg: FitsConfig | None = None, after=None):
        """``after``: the after-state network ``cfg.after`` names (default: the file
        ``cfg.after`` loaded; the registry resolves ``after=pretrained:NAME``)."""
        self.check_base(base)
        NextItemDraws.__init__(self)
        self.base, self.cfg = base, cfg or FitsConfig()
        self.items = self.cfg.items
        self.after = after
        if self.cfg.after and after is None:
            from bpp3d.agents.afterstate import AfterstateNet

            self.after = AfterstateNet.load(self.cfg.after)
        self.name = f"{getattr(base, 'name', 'heuristic')}+fits:{self.cfg.spec()}"
        self.env = None
        self._hints: dict = {}  # item type -> the last placement that stood (judge)

    @staticmethod
    def check_base(base) -> None:
        """Raise ``ValueError`` unless ``base`` ranks its placements (``ranked(obs, n)``)."""
        if not callable(getattr(base, "ranked", None)):
            raise ValueError(f"+fits needs a heuristic that ranks its placements (brf), not "
                             f"{getattr(base, 'name', base)!r}")

    def bind(self, env) -> None:
        self.env = env

    def reset(self, seed: int | None = None) -> None:
        self.base.reset(seed)
        self.reset_draws(seed)
        self._hints = {}

    def candidates(self, heightmap: np.ndarray, item, mask: np.ndarray) -> list:
        """The heuristic's ``top`` placements, best first, as ``(action, 0.0)`` (the shape of
        :meth:`~bpp3d.agents.critic.CriticLookahead.candidates`, for
        :func:`bpp3d.agents.afterstate.train_td`); none: its own fallback pick."""
        obs = {"heightmap": heightmap, "boxes": np.asarray(item, np.int32)[None], "mask": mask}
        return [(a, 0.0) for a in self.base.ranked(obs, self.cfg.top)] or \
            [(self.base.act(obs), 0.0)]

    @staticmethod
    def play(b, item, volume: float, placements: list) -> list:
        """:func:`play` with ``item``'s true ``volume`` as its mass (uniform density)."""
        return play(b, item, placements, volume=volume)

    def act(self, obs):
        env = self.env
        if env is None or self.cfg.top == 1 or env.state is None or env.state.done:
            return self.base.act(obs)
        s = env.state
        return self.plan(s.bin, s.sequence[s.index], s.mass(s.index),
                         np.asarray(obs["heightmap"]), np.asarray(obs["mask"]), env.rule,
                         max_load=s.max_load(s.index))

    def plan(self, b, item, mass: float, heightmap: np.ndarray, mask: np.ndarray, rule,
             max_load: float | None = None):
        """The placement of ``item`` (of ``mass``, carrying at most ``max_load``) on bin ``b``
        (its ``mask`` under ``rule``): the heuristic's first candidate that keeps the most
        next-item volume. A candidate ``b`` cannot hold (a mask from a finer twin than ``b``,
        as the planning service's with non-unit cartons) is not played; with none left, the
        heuristic's own pick is the answer."""
        obs = {"heightmap": heightmap, "boxes": np.asarray(item, np.int32)[None], "mask": mask}
        ranked = self.base.ranked(obs, self.cfg.top)
        cand = [a for a in ranked if b.fits(item, *a)]
        if len(cand) <= 1:
            return (cand or ranked or [self.base.act(obs)])[0]
        place = {"mass": mass, "max_load": max_load}  # as the environment places it
        bins = None
        if self.after is not None:  # the after-state network ranks them (stable on ties)
            bins = play(b, item, cand, **place)
            order = np.argsort(-self.after.score(bins), kind="stable")
            if not self.cfg.keep:
                return cand[int(order[0])]
            order = order[:self.cfg.keep]
            cand, bins = [cand[i] for i in order], [bins[i] for i in order]
        draws = self.draw((b.L, b.W, b.H), self.cfg.samples)
        w = float(self.cfg.second)
        full = float(np.prod(draws.astype(np.float64), axis=1).sum()) * (1.0 + w)
        best, best_v = cand[0], -1.0
        for k, a in enumerate(cand):
            c = bins[k] if bins is not None else play(b, item, [a], **place)[0]
            v = self.judge(c, draws, rule, self._hints, w, beat=best_v if best_v >= 0 else None)
            if v > best_v:
                best, best_v = a, v
            if v >= full:  # every draw fits: no later candidate can do better
                break
        return best

    @staticmethod
    def judge(b, draws: np.ndarray, rule, hints: dict | None = None,
              second: float = 0.0, beat: float | None = None) -> float:
        """The volume of the ``draws`` (n, 3) that have a feasible placement on bin ``b``
        under ``rule``, each weighing its volume (uniform density); plus ``second`` × the
        volume of those of them of which a second one fits once the first is placed at the
        placement :func:`~bpp3d.stability.rules.feasible_lp` finds for it on ``b``.
        ``hints``: item type → the last placement found for it, checked first (it most often
        still stands on the next candidate's bin; existence tests only); updated. ``beat``:
        stop once the value can no longer exceed it (the largest types are judged first);
        the value returned is then at most ``beat``."""
        from bpp3d.stability.rules import feasible_lp

        hints = {} if hints is None else hints
        types, counts = np.unique(np.asarray(draws, np.int32), axis=0, return_counts=True)
        vols = np.prod(types.astype(np.float64), axis=1)
        left = float((counts * vols).sum()) * (1.0 + second)  # the most the rest can add
        out = 0.0
        for i in np.argsort(-vols, kind="stable"):  # a type drawn twice is tested once
            it, n, v = types[i], int(counts[i]), float(vols[i])
            if beat is not None and out + left < beat - 1e-9 * (1.0 + abs(beat)):
                return out  # it cannot catch up (ties go to the earlier candidate anyway)
            left -= n * v * (1.0 + second)
            key = tuple(int(s) for s in it)
            # with second > 0 the first box stands where feasible_lp puts it on this bin
            # alone (no hint: the value must not depend on what was judged before)
            lp = feasible_lp(rule, b, it, mass=v, hint=None if second > 0 else hints.get(key))
            if lp is None:
                continue
            hints[key] = lp
            out += n * v  # whole numbers: the sum is exact in any order
            if second > 0:
                c = b.copy()
                c.place(it, *lp, mass=v)
                lp2 = feasible_lp(rule, c, it, mass=v, hint=hints.get(key + (2,)))
                if lp2 is not None:
                    hints[key + (2,)] = lp2
                    out += second * n * v
        return float(out)
