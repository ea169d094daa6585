"""Adaptive stacking tree (section 3.2): supported-centroid stability with mass propagation.

Each placed item ``i`` keeps its supports (the items whose top face touches its bottom, with
the clipped contact rectangle of each), the load it carries from above (mass ``L_i`` and
moment ``Q_i = Σ F·p``, p the contact centre the load acts at) and the force ``F_e`` it
passes down each support edge. Its *group* has mass ``G_i = m_i + L_i`` and XY centroid
``g_i = (m_i c_i + Q_i) / G_i`` (eq. 1). It is stable when it stands on the floor or ``g_i``
lies strictly inside the convex hull of its contact rectangles (by ``margin`` cells; 0 admits
the boundary, an unstable equilibrium). ``tilt`` (tan of an angle) widens an item's margin to
``tilt·(z + h/2)``: its centroid must stay supported if the stack beneath leans by that angle.

Placing item ``n`` sends its mass to its supports — all of it to a single support; by the
lever rule between two (eq. 2–3); among more, by least squares over the C(k,2) pairwise lever
constraints plus total mass — and the change flows down the *active* subgraph only (the items
under ``n``, visited top-down: every support of an item was placed before it, so decreasing
index is a topological order). The flow stops at the floor; the placement is unstable at the
first item whose loaded centroid leaves its hull. Items not under ``n`` are not touched.

An item is *robust* when the hull of its contact covers its whole footprint and its supports
are robust (or it is on the floor): no load put on it can tip it or anything beneath it, so
the mask skips the tree for LPs resting only on robust items.

Masses are the bin's per-box ``Bin.mass`` (uniform density by default). ``L_i`` is the load
box ``i`` carries on its top; with load limits (``lim``, the rule's ``load_limits``) an LP is
also rejected when the flow would raise some ``L_i`` past ``Bin.max_load[i]`` — the walk then
goes on past a tipping item, so that a tipped LP the equilibrium LP may rescue has had its
loads checked too. Robust items are not skipped then: a box that cannot tip can be crushed.

That split is one choice among the many a box on several supports admits (it is statically
indeterminate), and physics picks another. ``U_i`` (``StackingTree.upper``) bounds ``L_i``
over every split: the total mass of the boxes that rest on ``i``, directly or through
others. Any set of boxes closed upwards (each box resting on a member is a member) feels,
besides gravity, only upward contact forces from below, so what ``i`` carries of it is at
most its weight. With ``bound`` the limits are checked on ``U`` (a safe bound for normal
contact forces, exact for a single column) instead of on the tree's split.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from bpp3d.core import kernels as K

_TINY = 1e-12


# ---------------------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _over_limit(load, limit):
    """A box's load past its limit, with a relative and an absolute tolerance for float sums
    (the one comparison of ``propagate`` and the load bound of ``tree_mask_one``)."""
    return load > limit * (1.0 + 1e-9) + 1e-12


@nb.njit(cache=True)
def distribute(gx: float, gy: float, G: float, px: np.ndarray, py: np.ndarray, k: int,
               out: np.ndarray) -> None:
    """Split a group of mass ``G`` at ``(gx, gy)`` among ``k`` supports at ``(px, py)``."""
    if k == 1:
        out[0] = G
        return
    if k == 2:
        ux = px[1] - px[0]
        uy = py[1] - py[0]
        uu = ux * ux + uy * uy
        t = 0.5 if uu < _TINY else ((gx - px[0]) * ux + (gy - py[0]) * uy) / uu
        t = min(1.0, max(0.0, t))
        out[0] = G * (1.0 - t)
        out[1] = G * t
        return
    rows = k * (k - 1) // 2 + 1
    A = np.zeros((rows, k))
    bvec = np.zeros(rows)
    r = 0
    for i in range(k):
        for j in range(i + 1, k):
            ux = px[j] - px[i]
            uy = py[j] - py[i]
            uu = ux * ux + uy * uy
            if uu < _TINY:
                continue
            t = ((gx - px[i]) * ux + (gy - py[i]) * uy) / uu
            t = min(1.0, max(0.0, t))
            # lever about the projection g' = p_i + t u: F_i t = F_j (1 - t)
            A[r, i] = t
            A[r, j] = -(1.0 - t)
            r += 1
    wgt = float(k)  # total-mass row weighted so the split keeps G
    for i in range(k):
        A[r, i] = wgt
    bvec[r] = wgt * G
    r += 1
    sol = np.linalg.lstsq(A[:r], bvec[:r])[0]
    s = 0.0
    for i in range(k):
        v = sol[i] if sol[i] > 0.0 else 0.0
        out[i] = v
        s += v
    if s <= _TINY:
        for i in range(k):
            out[i] = G / k
    else:
        for i in range(k):
            out[i] *= G / s


@nb.njit(cache=True)
def load_points(gx: float, gy: float, G: float, px: np.ndarray, py: np.ndarray, rects, r0: int,
                k: int, F: np.ndarray, qx: np.ndarray, qy: np.ndarray, cop: bool) -> None:
    """Where each support force acts. With ``cop``: the contact centres ``p`` shifted by the
    one offset that restores the group's moment balance ``Σ F q = G g`` (the lever split only
    balances it along the support line), clamped into each contact rectangle — a single
    support then carries its load at the group centroid itself, as eq. 1 has it. Without:
    the contact centres (``rects[r0:r0+k]`` are the rectangles)."""
    dx = 0.0
    dy = 0.0
    if cop and G > 0.0:
        sx = 0.0
        sy = 0.0
        for e in range(k):
            sx += F[e] * px[e]
            sy += F[e] * py[e]
        dx = gx - sx / G
        dy = gy - sy / G
    for e in range(k):
        qx[e] = min(max(px[e] + dx, rects[r0 + e, 0]), rects[r0 + e, 2])
        qy[e] = min(max(py[e] + dy, rects[r0 + e, 1]), rects[r0 + e, 3])


@nb.njit(cache=True)
def _covers_footprint(x, y, a, b, rects, k) -> bool:
    """The contact hull is the whole footprint: each footprint corner lies in some rect."""
    for c in range(4):
        cx = float(x + a) if c & 1 else float(x)
        cy = float(y + b) if c & 2 else float(y)
        ok = False
        for e in range(k):
            if rects[e, 0] <= cx <= rects[e, 2] and rects[e, 1] <= cy <= rects[e, 3]:
                ok = True
                break
        if not ok:
            return False
    return True


@nb.njit(cache=True)
def _clear_below(s, dirty, dL, dQ) -> None:
    """Drop the pending load changes of boxes ``s - 1`` down to 0 (an early return of
    :func:`propagate` leaves its scratch arrays clean)."""
    for t in range(s - 1, -1, -1):
        if dirty[t]:
            dirty[t] = False
            dL[t] = 0.0
            dQ[t, 0] = 0.0
            dQ[t, 1] = 0.0


@nb.njit(cache=True)
def below(sup, k, e_start, e_cnt, e_dst, seen, stamp, out) -> int:
    """The boxes under supports ``sup[:k]``, directly or through others, into ``out``; returns
    their count. ``seen`` marks visited boxes with ``stamp`` (a fresh value each call, so the
    array is never cleared). Every support of a box was placed before it: a box's index is
    larger than its supports', so the walk ends."""
    n = 0
    for e in range(k):
        t = sup[e]
        if seen[t] != stamp:
            seen[t] = stamp
            out[n] = t
            n += 1
    j = 0
    while j < n:
        s = out[j]
        j += 1
        e0 = e_start[s]
        for e in range(e_cnt[s]):
            t = e_dst[e0 + e]
            if seen[t] != stamp:
                seen[t] = stamp
                out[n] = t
                n += 1
    return n


@nb.njit(cache=True)
def add_upper(i, m, e_start, e_cnt, e_dst, upper) -> None:
    """Add ``m`` to ``U`` of every box under box ``i`` (its supports, directly or through
    others; ``m`` < 0 takes it back). Box ``i``'s own edges must be registered."""
    under = np.empty(i + 1, dtype=np.int64)
    e0, k = e_start[i], e_cnt[i]
    n = below(e_dst[e0:e0 + k], k, e_start, e_cnt, e_dst, np.zeros(i + 1, dtype=np.int64), 1,
              under)
    for j in range(n):
        upper[under[j]] += m


@nb.njit(cache=True)
def propagate(n_items, boxes, mass, load, moment, e_start, e_cnt, e_dst, e_rect, e_F, e_Q,
              sup, F0, q0x, q0y, k, dL, dQ, dirty, pts, Fbuf, pxb, pyb, qxb, qyb,
              commit, log_items, log_edges, log_F, log_Q, margin, tilt, cop,
              max_load, lim, over):
    """Push a new item's forces ``F0`` (to supports ``sup[:k]``, acting at ``q0``) down the
    active tree. ``e_Q`` holds each edge's moment ``F·q`` (see ``load_points``).

    Returns (stable, n_logged_items, n_logged_edges). With ``commit`` the loads and edge
    forces are written back (old values logged for undo); otherwise nothing is modified.
    The walk continues after an instability only when committing or with ``lim``.

    ``lim``: load limits. ``over[0]`` is set to 1 when some item's new load exceeds its
    ``max_load`` (without ``commit`` the walk then stops there: the LP is rejected anyway).
    """
    hi = -1
    for e in range(k):
        t = sup[e]
        dL[t] += F0[e]
        dQ[t, 0] += F0[e] * q0x[e]
        dQ[t, 1] += F0[e] * q0y[e]
        if not dirty[t]:
            dirty[t] = True
        if t > hi:
            hi = t
    stable = True
    nli = 0
    nle = 0
    s = hi
    while s >= 0:
        if not dirty[s]:
            s -= 1
            continue
        dirty[s] = False
        newL = load[s] + dL[s]
        newQx = moment[s, 0] + dQ[s, 0]
        newQy = moment[s, 1] + dQ[s, 1]
        dL[s] = 0.0
        dQ[s, 0] = 0.0
        dQ[s, 1] = 0.0
        if lim and _over_limit(newL, max_load[s]):
            over[0] = 1
            if not commit:
                _clear_below(s, dirty, dL, dQ)
                return False, 0, 0
        if commit:
            log_items[nli, 0] = s
            log_items[nli, 1] = load[s]
            log_items[nli, 2] = moment[s, 0]
            log_items[nli, 3] = moment[s, 1]
            nli += 1
            load[s] = newL
            moment[s, 0] = newQx
            moment[s, 1] = newQy
        ks = e_cnt[s]
        if ks == 0:  # on the floor
            s -= 1
            continue
        m = mass[s]
        G = m + newL
        cxs = boxes[s, 0] + 0.5 * boxes[s, 3]
        cys = boxes[s, 1] + 0.5 * boxes[s, 4]
        gx = (m * cxs + newQx) / G
        gy = (m * cys + newQy) / G
        e0 = e_start[s]
        ms = max(margin, tilt * (boxes[s, 2] + 0.5 * boxes[s, 5]))
        if not K.inside_contact(gx, gy, e_rect[e0:e0 + ks], ks, ms, pts):
            stable = False
            if not commit and not lim:
                # clear what is left before returning
                _clear_below(s, dirty, dL, dQ)
                return False, 0, 0
        for e in range(ks):
            pxb[e] = 0.5 * (e_rect[e0 + e, 0] + e_rect[e0 + e, 2])
            pyb[e] = 0.5 * (e_rect[e0 + e, 1] + e_rect[e0 + e, 3])
        distribute(gx, gy, G, pxb, pyb, ks, Fbuf)
        load_points(gx, gy, G, pxb, pyb, e_rect, e0, ks, Fbuf, qxb, qyb, cop)
        for e in range(ks):
            d = Fbuf[e] - e_F[e0 + e]
            nqx = Fbuf[e] * qxb[e]
            nqy = Fbuf[e] * qyb[e]
            dqx = nqx - e_Q[e0 + e, 0]
            dqy = nqy - e_Q[e0 + e, 1]
            tol = 1e-15 * (1.0 + G)
            if abs(d) <= tol and abs(dqx) <= 100.0 * tol and abs(dqy) <= 100.0 * tol:
                continue
            t = e_dst[e0 + e]
            dL[t] += d
            dQ[t, 0] += dqx
            dQ[t, 1] += dqy
            dirty[t] = True
            if commit:
                log_edges[nle] = e0 + e
                log_F[nle] = e_F[e0 + e]
                log_Q[nle, 0] = e_Q[e0 + e, 0]
                log_Q[nle, 1] = e_Q[e0 + e, 1]
                nle += 1
                e_F[e0 + e] = Fbuf[e]
                e_Q[e0 + e, 0] = nqx
                e_Q[e0 + e, 1] = nqy
        s -= 1
    return stable, nli, nle


@nb.njit(cache=True)
def tree_mask_one(hm, boxes, n, a, b, h, H, m_new, mask, zout, robust, mass, load, moment,
                  e_start, e_cnt, e_dst, e_rect, e_F, e_Q, margin, tilt, cop,
                  max_load, lim, lbad, upper, bound):
    """Refine a centroid-screened mask (one orientation) with the stacking tree, in place.

    With ``lim`` (load limits) an LP is also rejected when the load would put more than
    ``max_load`` on some packed item — the tree's load flow, or with ``bound`` the bound
    ``upper`` (each box's ``U_i``, the module docstring) plus the new mass on every box
    under the LP; ``lbad[x, y]`` is set to 1 there (an LP rejected for its load is not one
    the equilibrium LP may rescue)."""
    L, W = hm.shape
    if a > L or b > W or h > H:
        return 0
    order, tops_sorted = K.sorted_tops(boxes, n)
    cap = n + 1
    sup = np.empty(cap, dtype=np.int64)
    rects = np.empty((cap, 4))
    pts = np.empty((4 * cap + 4, 2))
    F0 = np.empty(cap)
    Fbuf = np.empty(cap)
    pxb = np.empty(cap)
    pyb = np.empty(cap)
    qxb = np.empty(cap)
    qyb = np.empty(cap)
    q0x = np.empty(cap)
    q0y = np.empty(cap)
    dL = np.zeros(cap)
    dQ = np.zeros((cap, 2))
    dirty = np.zeros(cap, dtype=np.bool_)
    dummy_i = np.empty((1, 4))
    dummy_e = np.empty(1, dtype=np.int64)
    dummy_f = np.empty(1)
    dummy_q = np.empty((1, 2))
    over = np.zeros(1, dtype=np.int64)
    seen = np.zeros(cap, dtype=np.int64)
    under = np.empty(cap, dtype=np.int64)
    split_lim = lim and not bound
    count = 0
    for x in range(L - a + 1):
        for y in range(W - b + 1):
            if mask[x, y] == 0:
                continue
            z = zout[x, y]
            if z == 0:
                count += 1
                continue
            k = K.contact_rects(x, y, a, b, z, boxes, n, order, tops_sorted, sup, rects)
            if lim and bound:
                nb_ = below(sup, k, e_start, e_cnt, e_dst, seen, x * W + y + 1, under)
                crushed = False
                for j in range(nb_):
                    d = under[j]
                    if _over_limit(upper[d] + m_new, max_load[d]):
                        crushed = True
                        break
                if crushed:
                    mask[x, y] = 0
                    lbad[x, y] = 1
                    continue
            cx = x + 0.5 * a
            cy = y + 0.5 * b
            if tilt > 0.0:  # the new item itself, with its height-dependent margin
                if not K.inside_contact(cx, cy, rects, k, max(margin, tilt * (z + 0.5 * h)),
                                        pts):
                    mask[x, y] = 0
                    continue
            # robust items hold any load put on their top face: their own mass keeps the group
            # centroid strictly inside; exact for a vanishing margin only (loads may act at
            # an edge of the face)
            all_robust = margin <= 1e-4 and tilt * z <= 1e-4 and not split_lim
            for e in range(k):
                if not robust[sup[e]]:
                    all_robust = False
                    break
            if all_robust:
                count += 1
                continue
            for e in range(k):
                pxb[e] = 0.5 * (rects[e, 0] + rects[e, 2])
                pyb[e] = 0.5 * (rects[e, 1] + rects[e, 3])
            distribute(cx, cy, m_new, pxb, pyb, k, F0)
            load_points(cx, cy, m_new, pxb, pyb, rects, 0, k, F0, q0x, q0y, cop)
            over[0] = 0
            ok, _, _ = propagate(n, boxes, mass, load, moment, e_start, e_cnt, e_dst, e_rect,
                                 e_F, e_Q, sup, F0, q0x, q0y, k, dL, dQ, dirty, pts, Fbuf,
                                 pxb, pyb, qxb, qyb, False, dummy_i, dummy_e, dummy_f, dummy_q,
                                 margin, tilt, cop, max_load, split_lim, over)
            if ok:
                count += 1
            else:
                mask[x, y] = 0
                if over[0]:
                    lbad[x, y] = 1
    return count


@nb.njit(cache=True)
def add_item(i, boxes, mass, load, moment, robust, e_start, e_cnt, e_dst, e_rect, e_F, e_Q,
             n_edges, log_items, log_edges, log_F, log_Q, margin, tilt, cop):
    """Register box ``i`` (its supports among boxes < i) and commit its mass flow.

    Edge arrays must have room for ``i`` more edges past ``n_edges``.
    Returns (n_edges_after, stable, n_logged_items, n_logged_edges).
    """
    x, y, z = np.int64(boxes[i, 0]), np.int64(boxes[i, 1]), np.int64(boxes[i, 2])
    a, b = np.int64(boxes[i, 3]), np.int64(boxes[i, 4])
    load[i] = 0.0
    moment[i, 0] = 0.0
    moment[i, 1] = 0.0
    e_start[i] = n_edges
    cap = i + 1
    sup = np.empty(cap, dtype=np.int64)
    rects = np.empty((cap, 4))
    k = 0
    if z > 0:
        order, tops_sorted = K.sorted_tops(boxes, i)
        k = K.contact_rects(x, y, a, b, z, boxes, i, order, tops_sorted, sup, rects)
    e_cnt[i] = k
    if z == 0:
        robust[i] = True
        return n_edges, True, 0, 0
    rb = _covers_footprint(x, y, a, b, rects, k)
    for e in range(k):
        e_dst[n_edges + e] = sup[e]
        e_rect[n_edges + e, 0] = rects[e, 0]
        e_rect[n_edges + e, 1] = rects[e, 1]
        e_rect[n_edges + e, 2] = rects[e, 2]
        e_rect[n_edges + e, 3] = rects[e, 3]
        if not robust[sup[e]]:
            rb = False
    robust[i] = rb
    pts = np.empty((4 * cap + 4, 2))
    cx = x + 0.5 * a
    cy = y + 0.5 * b
    self_ok = k > 0 and K.inside_contact(cx, cy, rects, k,
                                         max(margin, tilt * (z + 0.5 * boxes[i, 5])), pts)
    pxb = np.empty(cap)
    pyb = np.empty(cap)
    F0 = np.empty(cap)
    Fbuf = np.empty(cap)
    for e in range(k):
        pxb[e] = 0.5 * (rects[e, 0] + rects[e, 2])
        pyb[e] = 0.5 * (rects[e, 1] + rects[e, 3])
    if k == 0:
        return n_edges, False, 0, 0
    q0x = np.empty(cap)
    q0y = np.empty(cap)
    qxb = np.empty(cap)
    qyb = np.empty(cap)
    distribute(cx, cy, mass[i], pxb, pyb, k, F0)
    load_points(cx, cy, mass[i], pxb, pyb, rects, 0, k, F0, q0x, q0y, cop)
    for e in range(k):
        e_F[n_edges + e] = F0[e]
        e_Q[n_edges + e, 0] = F0[e] * q0x[e]
        e_Q[n_edges + e, 1] = F0[e] * q0y[e]
    dL = np.zeros(cap)
    dQ = np.zeros((cap, 2))
    dirty = np.zeros(cap, dtype=np.bool_)
    over = np.zeros(1, dtype=np.int64)
    ok, nli, nle = propagate(i, boxes, mass, load, moment, e_start, e_cnt, e_dst, e_rect, e_F,
                             e_Q, sup, F0, q0x, q0y, k, dL, dQ, dirty, pts, Fbuf, pxb, pyb,
                             qxb, qyb, True, log_items, log_edges, log_F, log_Q, margin, tilt,
                             cop, mass, False, over)
    return n_edges + k, ok and self_ok, nli, nle


# ---------------------------------------------------------------------------------------------
# incremental state
# ---------------------------------------------------------------------------------------------
class StackingTree:
    """Loads and support edges of a bin's boxes, updated incrementally on place/undo."""

    __slots__ = ("load", "upper", "moment", "robust", "e_start", "e_cnt", "e_dst", "e_rect",
                 "e_F", "e_Q", "n_edges", "n", "stable", "margin", "tilt", "cop", "_undo")

    def __init__(self, cap: int = 64, margin: float = 1e-6, tilt: float = 0.0, cop: bool = True):
        self.margin = float(margin)
        self.tilt = float(tilt)
        self.cop = bool(cop)
        self.load = np.zeros(cap)
        self.upper = np.zeros(cap)  # U_i: the mass resting on box i, directly or not
        self.moment = np.zeros((cap, 2))
        self.robust = np.zeros(cap, dtype=np.bool_)
        self.e_start = np.zeros(cap, dtype=np.int64)
        self.e_cnt = np.zeros(cap, dtype=np.int64)
        ecap = 4 * cap
        self.e_dst = np.zeros(ecap, dtype=np.int64)
        self.e_rect = np.zeros((ecap, 4))
        self.e_F = np.zeros(ecap)
        self.e_Q = np.zeros((ecap, 2))
        self.n_edges = 0
        self.n = 0
        self.stable = True  # every committed placement kept the stack stable
        self._undo: list = []

    @classmethod
    def build(cls, bin, margin: float = 1e-6, tilt: float = 0.0,
              cop: bool = True) -> "StackingTree":
        """From scratch: replay the bin's placements in order."""
        t = cls(max(64, bin.boxes.shape[0]), margin, tilt, cop)
        for i in range(bin.n):
            t.add(bin, i)
        return t

    def _ensure(self, n_items: int) -> None:
        cap = self.load.shape[0]
        if n_items > cap:
            new = max(2 * cap, n_items)
            for name in ("load", "upper", "moment", "robust", "e_start", "e_cnt"):
                old = getattr(self, name)
                arr = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
                arr[:cap] = old
                setattr(self, name, arr)
        need = self.n_edges + n_items
        ecap = self.e_dst.shape[0]
        if need > ecap:
            new = max(2 * ecap, need)
            for name in ("e_dst", "e_rect", "e_F", "e_Q"):
                old = getattr(self, name)
                arr = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
                arr[:ecap] = old
                setattr(self, name, arr)

    def add(self, bin, i: int) -> bool:
        """Commit box ``i`` of ``bin``; returns whether the stack stayed stable."""
        self._ensure(i + 1)
        log_items = np.empty((i + 1, 4))
        log_edges = np.empty(self.n_edges + 1, dtype=np.int64)
        log_F = np.empty(self.n_edges + 1)
        log_Q = np.empty((self.n_edges + 1, 2))
        n_edges, ok, nli, nle = add_item(
            i, bin.boxes, bin.mass, self.load, self.moment, self.robust, self.e_start,
            self.e_cnt, self.e_dst, self.e_rect, self.e_F, self.e_Q, self.n_edges, log_items,
            log_edges, log_F, log_Q, self.margin, self.tilt, self.cop)
        m = float(bin.mass[i])
        self.upper[i] = 0.0
        add_upper(i, m, self.e_start, self.e_cnt, self.e_dst, self.upper)
        self._undo.append((self.n_edges, self.stable, log_items[:nli].copy(),
                           log_edges[:nle].copy(), log_F[:nle].copy(), log_Q[:nle].copy(), m))
        self.n_edges = n_edges
        self.n = i + 1
        self.stable = self.stable and bool(ok)
        return bool(ok)

    def undo(self) -> None:
        n_edges, stable, li, le, lf, lq, m = self._undo.pop()
        add_upper(self.n - 1, -m, self.e_start, self.e_cnt, self.e_dst, self.upper)
        for row in li[::-1]:
            s = int(row[0])
            self.load[s] = row[1]
            self.moment[s] = row[2:4]
        self.e_F[le[::-1]] = lf[::-1]
        self.e_Q[le[::-1]] = lq[::-1]
        self.n_edges = n_edges
        self.stable = stable
        self.n -= 1

    def copy(self) -> "StackingTree":
        c = StackingTree.__new__(StackingTree)
        for name in ("load", "upper", "moment", "robust", "e_start", "e_cnt", "e_dst", "e_rect",
                     "e_F", "e_Q"):
            setattr(c, name, getattr(self, name).copy())
        c.n_edges, c.n, c.stable = self.n_edges, self.n, self.stable
        c.margin, c.tilt, c.cop = self.margin, self.tilt, self.cop
        c._undo = list(self._undo)
        return c

    def group(self, bin, i: int) -> tuple[float, float, float]:
        """(G, gx, gy): group mass and loaded XY centroid of box ``i`` (eq. 1)."""
        x, y, _, a, b, _ = bin.boxes[i]
        m = bin.mass[i]
        G = m + self.load[i]
        return (G, (m * (x + a / 2) + self.moment[i, 0]) / G,
                (m * (y + b / 2) + self.moment[i, 1]) / G)

    def supports(self, i: int) -> list[tuple[int, tuple[float, float, float, float], float]]:
        """(support index, contact rect, force) for each support edge of box ``i``."""
        s, k = int(self.e_start[i]), int(self.e_cnt[i])
        return [(int(self.e_dst[e]), tuple(float(v) for v in self.e_rect[e]), float(self.e_F[e]))
                for e in range(s, s + k)]
