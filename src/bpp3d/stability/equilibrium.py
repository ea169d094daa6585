"""Static equilibrium of the stack under a placement, as a linear program: the second chance
the ``stacking_tree`` rule gives the LPs its tree rejects (``lp=2``, the default: every box of
the bin a body; ``lp=1``: the stack under the new item).

The stacking tree (section 3.2) fixes how each box's load splits among its supports (lever
rule, least squares). A rigid box on several supports is statically indeterminate, though:
its contact pressure may shift so that every box beneath stays balanced, and physics finds
that state when it exists. This module asks exactly that: is there a set of compressive
contact forces — each edge's force distributed over its contact rectangle, shrunk by the
rule's margin — that keeps the new item and every item under it in force and moment balance?
Loads from items not under the new one stay as the tree has them (they are not touched by
the placement). The rule runs this only on LPs the tree rejects.

Variables: four non-negative corner forces per contact edge (any distribution over a
rectangle is a convex combination of its corners). Rows: per body, vertical force and the
two moments. Feasibility by HiGHS: through the binding scipy bundles for the whole-bin LP (its
Farkas ray is the certificate below), :func:`scipy.optimize.linprog` otherwise.

With every box a body (``lp=2``) only the new item's rows and columns change from one LP to
the next, and the LPs a mask asks about are mostly infeasible. :class:`WholeBinEquilibrium`
builds the bin's part of the system once and keeps the *collapse certificates* of the LPs it
found infeasible: a Farkas vector y with Aᵀy ≤ 0 and bᵀy > 0 — physically, a virtual motion of
the bodies that opens every contact while the weights descend. Such a y stays a proof for any
other LP of the same bin state whose new-item columns it still opens and whose load still
descends; that check costs a few dot products, so HiGHS runs only for the LPs no stored
certificate settles. Before any solve, :func:`rescue` tries the simplest certificate of all on
every LP (``_group_collapse``): a box under the new item, with all that rests on it, tipping
as one rigid group about the edge of its contact hull.

Friction (``mu`` > 0, ``stacking_tree:lp=2,mu=0.25``): each corner force may also lean inside
a friction pyramid, |f_x| + |f_y| ≤ μ·f_z (four non-negative edge columns per corner; the
pyramid lies inside Coulomb's cone), and every body gets all six balance rows (force and
moment about x, y and z). Friction at a contact plane above a box's base puts a moment on it:
a box whose load alone would tip it can be held as one frame with the boxes it touches. The
physics reference combines two bodies' friction as Bullet does, by product: 0.5 · 0.5 = 0.25.
Farkas certificates stay exact; the rigid-group one only when every contact of the group with
the rest lies in the plane of its tipping axis (a tipping motion then moves those points
straight up, so friction does no work).
"""

from __future__ import annotations

import numpy as np

import numba as nb

from bpp3d.core import kernels as K
from bpp3d.core.bin import oriented


def _corners(rect, margin: float) -> np.ndarray:
    """The four corners of a contact rect ``[x0, y0, x1, y1]`` shrunk by ``margin`` (a side
    shorter than 2·margin collapses to its midline)."""
    pts = np.empty((4, 2))
    x0, y0, x1, y1 = (float(v) for v in rect)
    _add_corners(pts, 0, x0, y0, x1, y1, float(margin))
    return pts


def _pyramid(mu: float) -> np.ndarray:
    """Unit-normal force directions whose non-negative combinations make a corner's force:
    straight up without friction, else the four edges of |f_x| + |f_y| ≤ μ·f_z."""
    if mu <= 0:
        return np.array([[0.0, 0.0, 1.0]])
    return np.array([[mu, 0.0, 1.0], [-mu, 0.0, 1.0], [0.0, mu, 1.0], [0.0, -mu, 1.0]])


def _rows(mu: float) -> int:
    """Balance rows per body: (F_z, M_x, M_y) without friction, all six with it."""
    return 6 if mu > 0 else 3


@nb.njit(cache=True)
def _column(out, dirs, q, px, py, pz, R):
    """``out[:R]``: the rows a unit force along ``dirs[q]`` at point (px, py, pz) adds to the
    body it pushes. R = 3: (f_z, px·f_z, py·f_z); R = 6: the force, then r × f."""
    fx, fy, fz = dirs[q, 0], dirs[q, 1], dirs[q, 2]
    if R == 3:
        out[0], out[1], out[2] = fz, px * fz, py * fz
    else:
        out[0], out[1], out[2] = fx, fy, fz
        out[3] = py * fz - pz * fy
        out[4] = pz * fx - px * fz
        out[5] = px * fy - py * fx


@nb.njit(cache=True)
def _body_margin(margin, tilt, z, h):
    """How far a body's support contacts shrink: the rule's margin, or with ``tilt`` (tan of
    the lean the stack must tolerate) ``tilt·(z + h/2)`` for a box off the floor — the
    stacking tree's hull test for that box (``stacking_tree`` module docstring)."""
    return max(margin, tilt * (z + 0.5 * h))


def _load(R: int, m: float, cx: float, cy: float) -> tuple:
    """A body's right-hand side: what its contact forces must balance (its weight)."""
    return (m, m * cx, m * cy) if R == 3 else (0.0, 0.0, m, m * cy, -m * cx, 0.0)


def equilibrium_exists(bin, tree, item, o: int, x: int, y: int, mass: float,
                       margin: float, whole: bool = False, mu: float = 0.0,
                       tilt: float = 0.0) -> bool:
    """Whether the placement of ``item`` (mass ``mass``) at LP ``(x, y)`` admits a static
    equilibrium of compressive contact forces (see the module docstring). Friction (``mu``)
    only with ``whole``: one fresh :class:`WholeBinEquilibrium` solve. ``tilt`` shrinks each
    body's support contacts as :func:`_body_margin` says."""
    from scipy.optimize import linprog

    if mu > 0:
        if not whole:
            raise ValueError("friction needs the whole-bin LP (whole=True)")
        return WholeBinEquilibrium(bin, tree, margin, mu, tilt).exists(item, o, x, y, mass)

    n = bin.n
    boxes = bin.boxes
    sup, rects, z, a, b = _sup_rows(bin, item, o, x, y)
    if z == 0:
        return True
    if len(sup) == 0:
        return False
    # bodies: the new item (index n) and everything under it
    edges: list[tuple[int, int, np.ndarray]] = [(n, int(d), r) for d, r in zip(sup, rects)]
    active, todo = set(), [int(d) for d in sup]
    if whole:  # every box of the bin is a body: loads of items not under n may shift too
        todo = list(range(n))
    while todo:
        i = todo.pop()
        if i in active:
            continue
        active.add(i)
        if boxes[i, 2] == 0:
            bx = boxes[i]
            edges.append((i, -1, np.array([bx[0], bx[1], bx[0] + bx[3], bx[1] + bx[4]],
                                          dtype=float)))
            continue
        for j, r, _ in tree.supports(i):
            edges.append((i, j, np.array(r, dtype=float)))
            todo.append(j)
    bodies = sorted(active) + [n]
    row = {i: 3 * r for r, i in enumerate(bodies)}
    A = np.zeros((3 * len(bodies), 4 * len(edges)))
    rhs = np.zeros(3 * len(bodies))
    for i in bodies:
        if i == n:
            m, cx, cy = float(mass), x + 0.5 * a, y + 0.5 * b
        else:
            m = float(bin.mass[i])
            cx, cy = boxes[i, 0] + 0.5 * boxes[i, 3], boxes[i, 1] + 0.5 * boxes[i, 4]
        r = row[i]
        rhs[r:r + 3] += (m, m * cx, m * cy)
    # loads from items not under the new one, as the tree has them
    for u in range(n):
        if u in active:
            continue
        s, cnt = int(tree.e_start[u]), int(tree.e_cnt[u])
        for e in range(s, s + cnt):
            d = int(tree.e_dst[e])
            if d in active:
                r = row[d]
                rhs[r] += tree.e_F[e]
                rhs[r + 1] += tree.e_Q[e, 0]
                rhs[r + 2] += tree.e_Q[e, 1]
    h_new = oriented(item, o)[2]
    for c, (u, d, rect) in enumerate(edges):
        if u == n:
            mu_ = _body_margin(margin, tilt, float(z), float(h_new))
        elif d >= 0:
            mu_ = _body_margin(margin, tilt, float(boxes[u, 2]), float(boxes[u, 5]))
        else:  # the floor: the tree tests no hull there
            mu_ = margin
        pts = _corners(rect, mu_)
        cols = slice(4 * c, 4 * c + 4)
        r = row[u]  # the support pushes the upper body up ...
        A[r, cols] += 1.0
        A[r + 1, cols] += pts[:, 0]
        A[r + 2, cols] += pts[:, 1]
        if d >= 0:  # ... and the lower one down
            r = row[d]
            A[r, cols] -= 1.0
            A[r + 1, cols] -= pts[:, 0]
            A[r + 2, cols] -= pts[:, 1]
    res = linprog(np.zeros(A.shape[1]), A_eq=A, b_eq=rhs, bounds=(0, None), method="highs")
    return res.status == 0


def _sup_rows(bin, item, o: int, x: int, y: int):
    """The new item's contact edges at LP (x, y): lower box index per edge, rects, and z."""
    a, b, _ = oriented(item, o)
    n = bin.n
    z = bin.z_at(x, y, a, b)
    order, tops = K.sorted_tops(bin.boxes, n)
    sup = np.empty(n + 1, dtype=np.int64)
    rects = np.empty((n + 1, 4))
    k = K.contact_rects(x, y, a, b, z, bin.boxes, n, order, tops, sup, rects)
    return sup[:k].copy(), rects[:k].copy(), z, a, b


@nb.njit(cache=True)
def _base_system(boxes, n, bmass, e_start, e_cnt, e_dst, e_rect, margin, tilt, dirs, R):
    """The bin's part of the whole-bin LP: ``A`` (R·(n + 1) rows, the new item's last and
    left zero; one column per support corner × force direction, corners shrunk by
    :func:`_body_margin`) and the loads ``b``."""
    nd = dirs.shape[0]
    n_cols = 0
    for i in range(n):
        n_cols += 4 * nd * (1 if boxes[i, 2] == 0 else e_cnt[i])
    A = np.zeros((R * (n + 1), n_cols))
    b = np.zeros(R * (n + 1))
    pts = np.empty((4, 2))
    v = np.empty(6)
    c = 0
    for i in range(n):
        floor = boxes[i, 2] == 0
        mi = _body_margin(margin, tilt, float(boxes[i, 2]), float(boxes[i, 5]))
        for e in range(1 if floor else e_cnt[i]):
            if floor:
                d = -1
                _add_corners(pts, 0, boxes[i, 0], boxes[i, 1], boxes[i, 0] + boxes[i, 3],
                             boxes[i, 1] + boxes[i, 4], margin)
            else:
                g = e_start[i] + e
                d = e_dst[g]
                _add_corners(pts, 0, e_rect[g, 0], e_rect[g, 1], e_rect[g, 2], e_rect[g, 3], mi)
            for k in range(4):
                for q in range(nd):
                    _column(v, dirs, q, pts[k, 0], pts[k, 1], float(boxes[i, 2]), R)
                    for r in range(R):
                        A[R * i + r, c] += v[r]
                        if d >= 0:
                            A[R * d + r, c] -= v[r]
                    c += 1
        m = bmass[i]
        cx, cy = boxes[i, 0] + 0.5 * boxes[i, 3], boxes[i, 1] + 0.5 * boxes[i, 4]
        if R == 3:
            b[3 * i], b[3 * i + 1], b[3 * i + 2] = m, m * cx, m * cy
        else:
            b[6 * i + 2], b[6 * i + 3], b[6 * i + 4] = m, m * cy, -m * cx
    return A, b


@nb.njit(cache=True)
def _item_columns(n, sup, rects, k, z, margin, dirs, R):
    """The new item's columns (body n, pushing down on ``sup[e]``) for its k contacts."""
    nd = dirs.shape[0]
    cols = np.zeros((R * (n + 1), nd * 4 * k))
    pts = np.empty((4, 2))
    v = np.empty(6)
    for e in range(k):
        _add_corners(pts, 0, rects[e, 0], rects[e, 1], rects[e, 2], rects[e, 3], margin)
        d = sup[e]
        for c in range(4):
            for q in range(nd):
                j = nd * (4 * e + c) + q
                _column(v, dirs, q, pts[c, 0], pts[c, 1], float(z), R)
                for r in range(R):
                    cols[R * n + r, j] = v[r]
                    cols[R * d + r, j] -= v[r]
    return cols


@nb.njit(cache=True)
def _csc(A):
    """``A``'s nonzeros column by column: (start, row index, value), HiGHS's colwise format."""
    nr, nc = A.shape
    start = np.zeros(nc + 1, dtype=np.int32)
    for j in range(nc):
        c = 0
        for i in range(nr):
            if A[i, j] != 0.0:
                c += 1
        start[j + 1] = start[j] + c
    index = np.empty(start[nc], dtype=np.int32)
    value = np.empty(start[nc])
    k = 0
    for j in range(nc):
        for i in range(nr):
            if A[i, j] != 0.0:
                index[k] = i
                value[k] = A[i, j]
                k += 1
    return start, index, value


try:  # the HiGHS binding scipy ships (scipy ≥ 1.15): no linprog overhead, Farkas rays
    from scipy.optimize._highspy import _core as _highs
except ImportError:  # pragma: no cover - older scipy: linprog's phase 1 below
    _highs = None


def _highs_model(A: np.ndarray, b: np.ndarray):
    """A HiGHS instance holding {A f = b, f ≥ 0} (zero cost, no presolve: 2× faster on these
    small dense systems, and no output)."""
    nr, nc = A.shape
    h = _highs._Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("presolve", "off")
    lp = _highs.HighsLp()
    lp.num_col_, lp.num_row_ = nc, nr
    lp.col_cost_ = np.zeros(nc)
    lp.col_lower_ = np.zeros(nc)
    lp.col_upper_ = np.full(nc, _highs.kHighsInf)
    lp.row_lower_ = lp.row_upper_ = b
    mat = lp.a_matrix_
    mat.format_ = _highs.MatrixFormat.kColwise
    mat.num_col_, mat.num_row_ = nc, nr
    mat.start_, mat.index_, mat.value_ = _csc(A)
    h.passModel(lp)
    return h


def _highs_verdict(h, A: np.ndarray, rhs: np.ndarray, tol: float):
    """Run ``h`` (holding A f = rhs, scaled) and read ``(feasible, y)``: ``y`` a verified
    Farkas certificate (Aᵀy ≤ tol, rhsᵀy > 0) when infeasible, else None. ``feasible`` is
    None when HiGHS settles neither (the caller falls back to linprog)."""
    h.run()
    status = h.getModelStatus()
    if status == _highs.HighsModelStatus.kOptimal:
        return True, None
    if status == _highs.HighsModelStatus.kInfeasible:
        ray = h.getDualRay()
        if ray[1]:
            y = np.asarray(ray[-1], dtype=float)
            for yv in (y, -y):
                if (yv @ A).max() <= tol and rhs @ yv > 1e-7:
                    return False, yv
    return None, None


def _highs_feasible(A: np.ndarray, rhs: np.ndarray, tol: float):
    """``(feasible, y)`` for {A f = rhs, f ≥ 0} by one direct HiGHS call (see
    :func:`_highs_verdict`)."""
    scale = max(1.0, float(np.abs(rhs).max()))
    return _highs_verdict(_highs_model(A, rhs / scale), A, rhs, tol)


class WholeBinEquilibrium:
    """``equilibrium_exists(..., whole=True)`` for many LPs of one bin state (see the module
    docstring): the bin's columns built once, collapse certificates reused. ``mu`` > 0 adds
    friction (module docstring); ``tilt`` as in :func:`_body_margin`."""

    TOL = 1e-9
    # one HiGHS model across the mask's LPs, each solve starting from the last basis (~2.4×
    # faster on masks with many rescues, scripts/lp_warm_cost.py; same verdicts on 64,000
    # stored masks); False: a fresh model per LP, the reference the tests compare with
    warm = True

    def __init__(self, bin, tree, margin: float, mu: float = 0.0, tilt: float = 0.0):
        self.bin, self.margin, self.n, self.mu = bin, float(margin), bin.n, float(mu)
        self.tilt = float(tilt)
        self.R, self.dirs = _rows(mu), _pyramid(mu)
        self.A_base, self.b_base = _base_system(
            bin.boxes, bin.n, np.asarray(bin.mass, dtype=np.float64), tree.e_start, tree.e_cnt,
            tree.e_dst, tree.e_rect, self.margin, self.tilt, self.dirs, self.R)
        self.certs: list[np.ndarray] = []
        self.lp_solves = 0
        self._h = None    # HiGHS holding the bin's columns and the last LP's item columns
        self._k = 0       # how many item columns it holds
        self._scale = 1.0  # its rows are the loads divided by this (set by the first LP)

    def _warm_feasible(self, A: np.ndarray, cols: np.ndarray, rhs: np.ndarray):
        """:func:`_highs_feasible` for ``A`` = [the bin's columns, the new item's ``cols``],
        reusing one HiGHS model across the mask's LPs: only the item's columns and rows
        change, and the simplex starts from the previous LP's basis."""
        A_base, R, n = self.A_base, self.R, self.n
        if self._h is None:
            self._scale = max(1.0, float(np.abs(rhs).max()))
            self._h = _highs_model(A, rhs / self._scale)
        else:
            h = self._h
            nb = A_base.shape[1]
            h.deleteCols(self._k, np.arange(nb, nb + self._k, dtype=np.int32))
            k = cols.shape[1]
            start, index, value = _csc(cols)
            h.addCols(k, np.zeros(k), np.zeros(k), np.full(k, _highs.kHighsInf), len(value),
                      start[:-1], index, value)
            for r in range(R * n, R * n + R):
                v = rhs[r] / self._scale
                h.changeRowBounds(r, v, v)
        self._k = cols.shape[1]
        return _highs_verdict(self._h, A, rhs, self.TOL)

    def _new_columns(self, sup, rects, z, h) -> np.ndarray:
        return _item_columns(self.n, np.asarray(sup, dtype=np.int64),
                             np.asarray(rects, dtype=np.float64).reshape(-1, 4), len(sup),
                             int(z), _body_margin(self.margin, self.tilt, float(z), float(h)),
                             self.dirs, self.R)

    def exists(self, item, o: int, x: int, y: int, mass: float) -> bool:
        sup, rects, z, a, b = _sup_rows(self.bin, item, o, x, y)
        if z == 0:
            return True
        if len(sup) == 0:
            return False
        n, R = self.n, self.R
        cols = self._new_columns(sup, rects, z, oriented(item, o)[2])
        bn = np.array(_load(R, float(mass), x + 0.5 * a, y + 0.5 * b))  # the new item's
        for yv in self.certs:  # a stored collapse motion that still opens this LP's contacts
            if (yv @ cols).max() <= self.TOL and self.b_base @ yv + bn @ yv[R * n:] > 1e-7:
                return False
        A = np.hstack([self.A_base, cols])
        rhs = self.b_base.copy()
        rhs[R * n:] = bn
        self.lp_solves += 1
        if _highs is not None:
            ok, yv = (self._warm_feasible(A, cols, rhs) if self.warm else
                      _highs_feasible(A, rhs, self.TOL))
            if ok is not None:
                if yv is not None:
                    self.certs.append(yv)
                return ok
        from scipy.optimize import linprog

        m = len(rhs)
        # phase 1: min Σ(s⁺ + s⁻) s.t. A f + s⁺ − s⁻ = b; its duals are the certificate
        A1 = np.hstack([A, np.eye(m), -np.eye(m)])
        c1 = np.concatenate([np.zeros(A.shape[1]), np.ones(2 * m)])
        res = linprog(c1, A_eq=A1, b_eq=rhs, bounds=(0, None), method="highs")
        if res.status != 0:  # pragma: no cover - phase 1 is always feasible and bounded
            return False
        scale = max(1.0, float(np.abs(rhs).max()))
        if res.fun <= 1e-9 * scale:
            return True
        yv = np.asarray(res.eqlin.marginals, dtype=float)
        if (yv @ A).max() <= self.TOL and rhs @ yv > 1e-7:
            self.certs.append(yv)
        return False


@nb.njit(cache=True)
def _certified(lps, dims, z_at, mass, margin, tilt, h, boxes, n, order, tops, cert, cert_b,
               tol, dirs, R, out):
    """``out[i] = True`` where the collapse certificate ``cert`` (with ``cert_b`` = its dot
    with the bin's loads) proves LP ``lps[i] = (o, x, y)`` infeasible: every column of the new
    item's contacts (corner × force direction ``dirs``, R rows per body) satisfies
    ``yᵀA ≤ tol`` and its load descends (``yᵀb > 1e-7``)."""
    sup = np.empty(n + 1, dtype=np.int64)
    rects = np.empty((n + 1, 4))
    pts = np.empty((4, 2))
    v = np.empty(6)
    for i in range(lps.shape[0]):
        if out[i]:
            continue
        o, x, y = lps[i, 0], lps[i, 1], lps[i, 2]
        a, b = dims[o, 0], dims[o, 1]
        cx, cy = x + 0.5 * a, y + 0.5 * b
        if R == 3:
            descent = cert[3 * n] + cert[3 * n + 1] * cx + cert[3 * n + 2] * cy
        else:
            descent = cert[6 * n + 2] + cert[6 * n + 3] * cy - cert[6 * n + 4] * cx
        if cert_b + mass * descent <= 1e-7:
            continue
        k = K.contact_rects(x, y, a, b, z_at[i], boxes, n, order, tops, sup, rects)
        ok = k > 0
        mi = _body_margin(margin, tilt, float(z_at[i]), float(h))
        for e in range(k):
            _add_corners(pts, 0, rects[e, 0], rects[e, 1], rects[e, 2], rects[e, 3], mi)
            d = sup[e]
            for c in range(4):
                for q in range(dirs.shape[0]):
                    _column(v, dirs, q, pts[c, 0], pts[c, 1], float(z_at[i]), R)
                    w = 0.0
                    for r in range(R):
                        w += (cert[R * n + r] - cert[R * d + r]) * v[r]
                    if w > tol:
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                break
        out[i] = ok


@nb.njit(cache=True)
def _add_corners(pts, m, x0, y0, x1, y1, margin):
    """Writes the shrunk rect's corners into ``pts[m:m + 4]``; returns m + 4."""
    if x1 - x0 > 2 * margin:
        x0, x1 = x0 + margin, x1 - margin
    else:
        x0 = x1 = 0.5 * (x0 + x1)
    if y1 - y0 > 2 * margin:
        y0, y1 = y0 + margin, y1 - margin
    else:
        y0 = y1 = 0.5 * (y0 + y1)
    pts[m, 0], pts[m, 1] = x0, y0
    pts[m + 1, 0], pts[m + 1, 1] = x1, y0
    pts[m + 2, 0], pts[m + 2, 1] = x1, y1
    pts[m + 3, 0], pts[m + 3, 1] = x0, y1
    return m + 4


@nb.njit(cache=True)
def _group_collapse(lps, dims, z_at, mass, margin, boxes, n, bmass, e_start, e_cnt, e_dst,
                    e_rect, order, tops, delta, plane_only, out):
    """``out[i] = True`` where a *rigid group* tips at LP ``lps[i]``: some box j under the new
    item, with everything resting on it (directly or not, the new item included), has its
    combined centroid more than ``delta`` outside the hull of the group's contacts with the
    rest of the bin and the floor (shrunk by ``margin``). Tipping that group about the hull
    edge opens every one of those contacts while its weight descends — a collapse
    certificate of the whole-bin LP, so the LP is infeasible. (Groups whose contact hull has no
    area are left to the LP; with ``plane_only`` (friction), so are groups whose contacts lie
    at more than one height.)"""
    sup = np.empty(n + 1, dtype=np.int64)
    rects = np.empty((n + 1, 4))
    inS = np.zeros(n, dtype=np.bool_)
    under = np.zeros(n, dtype=np.bool_)
    stack = np.empty(n + 1, dtype=np.int64)
    n_pts = 4 * (n + 1)
    for u in range(n):
        n_pts += 4 * e_cnt[u]
    pts = np.empty((n_pts, 2))
    for i in range(lps.shape[0]):
        if out[i]:
            continue
        o, x, y = lps[i, 0], lps[i, 1], lps[i, 2]
        a, b = dims[o, 0], dims[o, 1]
        k = K.contact_rects(x, y, a, b, z_at[i], boxes, n, order, tops, sup, rects)
        # the boxes under the new item, directly or not
        under[:] = False
        top = 0
        for e in range(k):  # marked when pushed: each box enters the stack at most once
            if not under[sup[e]]:
                under[sup[e]] = True
                stack[top] = sup[e]
                top += 1
        while top > 0:
            top -= 1
            j = stack[top]
            for e in range(e_start[j], e_start[j] + e_cnt[j]):
                if e_dst[e] >= 0 and not under[e_dst[e]]:
                    under[e_dst[e]] = True
                    stack[top] = e_dst[e]
                    top += 1
        for j in range(n):
            if not under[j]:
                continue
            inS[:] = False
            inS[j] = True
            M = bmass[j]
            gx = bmass[j] * (boxes[j, 0] + 0.5 * boxes[j, 3])
            gy = bmass[j] * (boxes[j, 1] + 0.5 * boxes[j, 4])
            for u in range(j + 1, n):  # supports come before what they support
                for e in range(e_start[u], e_start[u] + e_cnt[u]):
                    if e_dst[e] >= 0 and inS[e_dst[e]]:
                        inS[u] = True
                        M += bmass[u]
                        gx += bmass[u] * (boxes[u, 0] + 0.5 * boxes[u, 3])
                        gy += bmass[u] * (boxes[u, 1] + 0.5 * boxes[u, 4])
                        break
            M += mass
            gx += mass * (x + 0.5 * a)
            gy += mass * (y + 0.5 * b)
            m = 0
            z0 = -1    # the height of the group's contacts with the rest ...
            flat = True  # ... and whether there is only one
            for u in range(n):
                if not inS[u]:
                    continue
                if boxes[u, 2] == 0:
                    m = _add_corners(pts, m, boxes[u, 0], boxes[u, 1], boxes[u, 0] + boxes[u, 3],
                                     boxes[u, 1] + boxes[u, 4], margin)
                for e in range(e_start[u], e_start[u] + e_cnt[u]):
                    if e_dst[e] < 0 or not inS[e_dst[e]]:
                        m = _add_corners(pts, m, e_rect[e, 0], e_rect[e, 1], e_rect[e, 2],
                                         e_rect[e, 3], margin)
                        flat &= z0 < 0 or z0 == boxes[u, 2]
                        z0 = boxes[u, 2]
                if boxes[u, 2] == 0:
                    flat &= z0 < 0 or z0 == 0
                    z0 = 0
            for e in range(k):
                if not inS[sup[e]]:
                    m = _add_corners(pts, m, rects[e, 0], rects[e, 1], rects[e, 2],
                                     rects[e, 3], margin)
                    flat &= z0 < 0 or z0 == z_at[i]
                    z0 = z_at[i]
            if plane_only and not flat:
                continue
            d = K.hull_depth(gx / M, gy / M, pts, m)
            if d < -delta:  # False for NaN (no area)
                out[i] = True
                break


def rescue(bin, tree, item, lps: np.ndarray, mass: float, margin: float,
           mu: float = 0.0, z: np.ndarray | None = None, tilt: float = 0.0) -> np.ndarray:
    """For LPs (rows ``(o, x, y)``) the tree rejected, whether a whole-bin equilibrium exists
    (``equilibrium_exists(..., whole=True)`` for each, via :class:`WholeBinEquilibrium`: each
    new collapse certificate is tried on every LP still open before HiGHS runs again), with
    friction coefficient ``mu`` (0: vertical forces only). ``z``: the LPs' resting heights
    where the caller has them (a mask's ``z_out``), else computed here; ``tilt`` as in
    :func:`_body_margin` (the rigid-group test keeps the plain margin: a group that tips past
    the larger hull tips past the smaller too)."""
    # C order whatever the caller's layout (np.argwhere gives F): one compiled signature of
    # the kernels below, which a warm-up (rules.warm_up) can cover
    lps = np.ascontiguousarray(np.asarray(lps, dtype=np.int64).reshape(-1, 3))
    res = np.zeros(len(lps), dtype=bool)
    if len(lps) == 0:
        return res
    l, w = int(item[0]), int(item[1])
    dims = np.array([[l, w], [w, l]], dtype=np.int64)
    if z is None:
        z = [bin.z_at(x, y, dims[o, 0], dims[o, 1]) for o, x, y in lps]
    z = np.asarray(z, dtype=np.int64)
    order, tops = K.sorted_tops(bin.boxes, bin.n)
    settled = np.zeros(len(lps), dtype=bool)
    _group_collapse(lps, dims, z, float(mass), float(margin), bin.boxes, bin.n,
                    np.asarray(bin.mass, dtype=np.float64), tree.e_start, tree.e_cnt, tree.e_dst,
                    tree.e_rect, order, tops, 1e-7, mu > 0, settled)
    eq = None
    for i in range(len(lps)):
        if settled[i]:
            continue
        if eq is None:
            eq = WholeBinEquilibrium(bin, tree, margin, mu, tilt)
        o, x, y = (int(v) for v in lps[i])
        before = len(eq.certs)
        res[i] = eq.exists(item, o, x, y, mass)
        settled[i] = True
        for yv in eq.certs[before:]:
            _certified(lps, dims, z, float(mass), float(margin), float(tilt), float(item[2]),
                       bin.boxes, bin.n, order, tops, yv, float(eq.b_base @ yv), eq.TOL,
                       eq.dirs, eq.R, settled)
    return res
