"""Heuristic baselines: each is a policy ``act(obs) -> (o, x, y)`` over feasible LPs only.

Every heuristic scores the feasible loading positions of the current item (``obs["mask"]``)
and takes the lexicographic minimum of its keys, so ties break the same way every time.

- ``random``: uniform over feasible LPs.
- ``dblf``: deepest-bottom-left-fill (Karabulut & İnceoğlu 2004): min (x, z, y).
- ``hm``: height-map minimization (Wang & Hauser 2019): min increase of Σ height map.
- ``br``: boundary rule (Zhao et al. 2020): place side by side with walls and packed boxes —
  max lateral contact area of the new box, then lowest, then DBL.
- ``brf``: the boundary rule for real-size cartons — lateral contact, plus the perimeter
  flush with the box's top, minus the volume trapped under it (ours; section 5.4's items).
- ``bph``: OnlineBPH (Ha et al. 2017) on the height map: candidate LPs are the corner points
  of empty maximal spaces (flush with a wall or a higher stack towards -x and -y); the space
  sorted deepest-bottom-left first, the orientation that fits it best.
- ``lsah``: least surface area (Hu et al. 2017): min surface area of the packed bounding box.
"""

from __future__ import annotations

from typing import Callable

import numba as nb
import numpy as np

from bpp3d.core.kernels import window_max
from bpp3d.env.types import visible


class Policy:
    """A packing policy. ``act`` gets a Gymnasium observation and returns ``(o, x, y)``.

    ``argmin_over_mask``: the policy picks the minimum of keys that depend on the height map
    and the items only, over the LPs the mask allows. Then it may be run on a cheap superset
    of the mask, dropping each pick an exact check rejects, and still choose exactly what it
    would choose on the full mask (:func:`bpp3d.stability.rules.lazy_act`)."""

    name = "policy"
    argmin_over_mask = False

    def reset(self, seed: int | None = None) -> None:  # noqa: B027 - optional hook
        pass

    def act(self, obs) -> tuple[int, int, int]:
        raise NotImplementedError


def decide(policy, b, item, mass: float, obs, rule) -> tuple[int, int, int]:
    """The policy's placement of ``item`` on bin ``b``, whose observation is ``obs``: a
    one-step lookahead (``+critic``, ``brf+fits``: it has ``plan``) simulates its candidates
    on ``b`` itself under ``rule``; any other policy acts on ``obs``. Outside an env (the
    planning service, several pallets) this is how a policy is asked."""
    plan = getattr(policy, "plan", None)
    if plan is None:
        return policy.act(obs)
    return plan(b, item, mass, np.asarray(obs["heightmap"]), np.asarray(obs["mask"]), rule)


def _candidates(obs):
    """Feasible LPs of the current item per orientation: list of (o, a, b, c, xs, ys, z)."""
    hm = obs["heightmap"]
    l, w, h = (int(v) for v in visible(obs)[0])
    mask = obs["mask"]
    out = []
    for o in (0, 1):
        if o == 1 and l == w and np.array_equal(mask[1], mask[0]):
            break  # a square item: the same placements (a mask from real, non-square
            #        sizes, e.g. the service's fine twin, can differ between the two)
        a, b = (l, w) if o == 0 else (w, l)
        if a > hm.shape[0] or b > hm.shape[1]:
            continue
        m = mask[o, : hm.shape[0] - a + 1, : hm.shape[1] - b + 1]
        # contiguous: np.nonzero's are strided views unless there is one LP, and each layout
        # is one more compiled signature of the kernels below (compiled mid-episode)
        xs, ys = (np.ascontiguousarray(v) for v in np.nonzero(m))
        if len(xs) == 0:
            continue
        z = window_max(hm, a, b)[xs, ys]
        out.append((o, a, b, h, xs, ys, z))
    return out


def _lexmin(cands, keyfn) -> tuple[int, int, int]:
    """Pick the candidate with the smallest keys (first key most significant)."""
    best = _lexbest(cands, keyfn, 1)
    return best[0] if best else (0, 0, 0)  # no feasible LP: any action ends the episode


def _lexbest(cands, keyfn, n: int) -> list[tuple[int, int, int]]:
    """The ``n`` candidates with the smallest keys, best first (ties: the lower orientation)."""
    keys, os_, xs, ys = [], [], [], []
    for c in cands:
        o, _, _, _, x, y, _ = c
        keys.append(keyfn(c))
        os_.append(np.full(len(x), o))
        xs.append(x)
        ys.append(y)
    if not keys:
        return []
    cols = [np.concatenate([k[i] for k in keys]) for i in range(len(keys[0]))]
    o = np.concatenate(os_)
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    order = np.lexsort(tuple(reversed(cols + [o])))[:n]
    return [(int(o[i]), int(x[i]), int(y[i])) for i in order]


def _sum_under(hm: np.ndarray):
    """``f(xs, ys, a, b)``: the height map's sum under each a×b footprint at (xs, ys), from
    one summed-area table (int64)."""
    S = np.zeros((hm.shape[0] + 1, hm.shape[1] + 1), dtype=np.int64)
    S[1:, 1:] = hm.astype(np.int64).cumsum(0).cumsum(1)
    return lambda x, y, a, b: S[x + a, y + b] - S[x, y + b] - S[x + a, y] + S[x, y]


class RandomPolicy(Policy):
    name = "random"

    def __init__(self, seed: int | None = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs):
        idx = np.flatnonzero(obs["mask"])
        if len(idx) == 0:
            return (0, 0, 0)
        o, x, y = np.unravel_index(idx[self.rng.integers(len(idx))], obs["mask"].shape)
        return int(o), int(x), int(y)


class DBLF(Policy):
    """Deepest (min x), then bottom (min z), then left (min y)."""

    name = "dblf"
    argmin_over_mask = True

    def act(self, obs):
        return _lexmin(_candidates(obs), lambda c: (c[4], c[6], c[5]))


class HeightMapMin(Policy):
    """Wang & Hauser 2019: minimise the increase of the height map's sum, then DBL."""

    name = "hm"
    argmin_over_mask = True

    def act(self, obs):
        under_of = _sum_under(obs["heightmap"])

        def key(c):
            _, a, b, h, x, y, z = c
            under = under_of(x, y, a, b)
            return (a * b * (z + h) - under, z, x, y)

        return _lexmin(_candidates(obs), key)


@nb.njit(cache=True)
def side_contact(hm, xs, ys, z, a, b, c):
    """Lateral contact area of a box (a×b×c at (x, y, z)) with walls and packed stacks."""
    L, W = hm.shape
    out = np.zeros(len(xs), dtype=np.int64)
    for k in range(len(xs)):
        x, y, zz = xs[k], ys[k], z[k]
        s = 0
        for side in range(4):
            if side == 0:
                wall, fixed, lo, hi, alongx = x == 0, x - 1, y, y + b, False
            elif side == 1:
                wall, fixed, lo, hi, alongx = x + a == L, x + a, y, y + b, False
            elif side == 2:
                wall, fixed, lo, hi, alongx = y == 0, y - 1, x, x + a, True
            else:
                wall, fixed, lo, hi, alongx = y + b == W, y + b, x, x + a, True
            if wall:
                s += (hi - lo) * c
                continue
            for t in range(lo, hi):
                hh = hm[t, fixed] if alongx else hm[fixed, t]
                d = hh - zz
                if d > 0:
                    s += min(d, c)
        out[k] = s
    return out


class BoundaryRule(Policy):
    """Zhao et al. 2020: side by side with what is there — max lateral contact, low, DBL."""

    name = "br"
    argmin_over_mask = True

    def act(self, obs):
        hm = obs["heightmap"]

        def key(c):
            _, a, b, h, x, y, z = c
            return (-side_contact(hm, x, y, z, a, b, h), z, x, y)

        return _lexmin(_candidates(obs), key)


@nb.njit(cache=True)
def flush_top(hm, xs, ys, z, a, b, c):
    """Cells along a box's outside perimeter (a×b×c at (x, y, z)) whose height equals its top."""
    L, W = hm.shape
    out = np.zeros(len(xs), dtype=np.int64)
    for k in range(len(xs)):
        x, y, top = xs[k], ys[k], z[k] + c
        s = 0
        if x > 0:
            for t in range(y, y + b):
                s += hm[x - 1, t] == top
        if x + a < L:
            for t in range(y, y + b):
                s += hm[x + a, t] == top
        if y > 0:
            for t in range(x, x + a):
                s += hm[t, y - 1] == top
        if y + b < W:
            for t in range(x, x + a):
                s += hm[t, y + b] == top
        out[k] = s
    return out


class FlatBoundaryRule(Policy):
    """The boundary rule for cartons whose heights are not whole levels (section 5.4's items).

    Score = C − 2·V/h + 0.75·h·F, the largest wins (then lowest, then DBL): C is the lateral
    contact area (as ``br``), V the volume trapped under the box (footprint × z minus the
    height map under it), F the cells along the box's outside perimeter whose height equals its
    top. With heights on a 5 cm lattice a box rarely lands level with its neighbours; ``br``
    alone leaves a ragged surface that later boxes cannot bridge (a box on two stacks of
    different heights rests on the higher one only). The weights (``trapped``, ``level``)
    were chosen on 200 non-unit RS sequences that are not a test set
    (docs/results/heuristics.md)."""

    name = "brf"
    argmin_over_mask = True

    def __init__(self, trapped: float = 2.0, level: float = 0.75):
        self.trapped, self.level = float(trapped), float(level)

    def _key(self, obs):
        hm = obs["heightmap"]
        under_of = _sum_under(hm)
        wv, wf = self.trapped, self.level

        def key(c):
            _, a, b, h, x, y, z = c
            trapped = a * b * z.astype(np.int64) - under_of(x, y, a, b)
            contact = side_contact(hm, x, y, z, a, b, h)
            flush = flush_top(hm, x, y, z, a, b, h)
            # h × the score (exact in floats for the default weights: multiples of 1/4)
            return (-(h * contact - wv * trapped + wf * h * h * flush), z, x, y)

        return key

    def act(self, obs):
        return _lexmin(_candidates(obs), self._key(obs))

    def ranked(self, obs, n: int) -> list[tuple[int, int, int]]:
        """Its ``n`` best feasible placements, best first (``act`` is the first)."""
        return _lexbest(_candidates(obs), self._key(obs), n)


class OnlineBPH(Policy):
    """Ha et al. 2017 on a height map: EMS corner points sorted deepest-bottom-left, best fit.

    A corner point is a feasible LP flush towards -x and -y (a wall, or a stack higher than
    the LP's z along the footprint's back and left edges). The empty maximal space there
    extends to the first higher stack along +x and +y; among orientations the one leaving the
    smallest margin in that space is taken. Without a corner point it falls back to DBL.
    """

    name = "bph"
    argmin_over_mask = True

    def act(self, obs):
        return self.best(obs)[1]

    def best(self, obs):
        """(key, action): the chosen LP and its sort key (z, x, y, margin, o); key None when
        no corner point exists (the action is then DBL's)."""
        hm = obs["heightmap"]
        L, W = hm.shape
        cands = _candidates(obs)
        best, best_key = None, None
        for o, a, b, h, xs, ys, z in cands:
            back = (xs == 0) | (hm[np.maximum(xs - 1, 0), ys] > z)
            left = (ys == 0) | (hm[xs, np.maximum(ys - 1, 0)] > z)
            corner = back & left
            for k in np.flatnonzero(corner):
                x, y, zz = int(xs[k]), int(ys[k]), int(z[k])
                ex = x
                while ex < L and hm[ex, y] <= zz:
                    ex += 1
                ey = y
                while ey < W and hm[x, ey] <= zz:
                    ey += 1
                margin = min(ex - x - a, ey - y - b)
                margin = margin if margin >= 0 else L + W  # footprint crosses a higher stack
                key = (zz, x, y, margin, o)
                if best_key is None or key < best_key:
                    best, best_key = (o, x, y), key
        if best is None:
            return None, DBLF().act(obs)
        return best_key, best


class ReorderBPH(Policy):
    """OnlineBPH allowed to pick any of the k visible items (Ha et al. 2017's BPP-k, the
    comparison of section 5.6): empty spaces deepest-bottom-left first, then the item that
    fits best there. ``choose`` needs the environment (masks of the other items)."""

    name = "bph-reorder"
    reorders = True

    def __init__(self):
        self._bph = OnlineBPH()

    def choose(self, obs, env):
        """(j, action) for the best visible item j, or (None, None) when none fits."""
        items = np.asarray(visible(obs))
        best = None
        for j in range(len(items)):
            if not items[j].any():
                break
            if j == 0:
                mask = obs["mask"]
            else:  # the env's own rule and mass, so the env agrees after reorder(j)
                st = env.state
                mask = env.rule.mask(st.bin, items[j], mass=st.mass(st.index + j))
            if not mask.any():
                continue
            o = {"heightmap": obs["heightmap"], "boxes": items[j:j + 1], "mask": mask}
            key, act = self._bph.best(o)
            key = (1, 0, 0, 0, 0) if key is None else (0,) + tuple(key)  # corners before DBL
            if best is None or key + (j,) < best[0]:
                best = (key + (j,), j, act)
        return (None, None) if best is None else (best[1], best[2])

    def act(self, obs):  # without re-ordering it is OnlineBPH
        return self._bph.act(obs)


class LSAH(Policy):
    """Hu et al. 2017: least surface area of the packed items' bounding box, then DBL."""

    name = "lsah"
    argmin_over_mask = True

    def act(self, obs):
        hm = obs["heightmap"]
        occ_x = np.flatnonzero(hm.any(axis=1))
        occ_y = np.flatnonzero(hm.any(axis=0))
        X = occ_x[-1] + 1 if len(occ_x) else 0
        Y = occ_y[-1] + 1 if len(occ_y) else 0
        Z = int(hm.max())

        def key(c):
            _, a, b, h, x, y, z = c
            bx = np.maximum(X, x + a)
            by = np.maximum(Y, y + b)
            bz = np.maximum(Z, z + h)
            return (bx * by + by * bz + bx * bz, z, x, y)

        return _lexmin(_candidates(obs), key)


HEURISTICS: dict[str, Callable[..., Policy]] = {
    "random": RandomPolicy,
    "dblf": DBLF,
    "hm": HeightMapMin,
    "br": BoundaryRule,
    "brf": FlatBoundaryRule,
    "bph": OnlineBPH,
    "lsah": LSAH,
}
