"""Numba kernels for the packing model's hot paths (section 3.1, 3.2).

All kernels work on one orientation of the current item: a footprint of ``a`` cells along x
and ``b`` cells along y, height ``h``. A loading position (LP) ``(x, y)`` is the front-left-bottom
corner of the footprint; the item rests at ``z = max(heightmap[x:x+a, y:y+b])``.

Boxes are rows ``[x, y, z, l, w, h]`` of placed sizes (an int32 array with ``n`` valid rows).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

RULE_NONE = 0
RULE_HEURISTIC = 1
RULE_CENTROID = 2

_EPS = 1e-9


@nb.njit(cache=True, inline="always")
def _sliding_max_1d(src: np.ndarray, k: int, dst: np.ndarray) -> None:
    """Max over every window of length ``k`` (van Herk / Gil-Werman, O(n))."""
    n = src.shape[0]
    m = n - k + 1
    if k == 1:
        for i in range(m):
            dst[i] = src[i]
        return
    g = np.empty(n, dtype=src.dtype)  # prefix max inside blocks of k
    s = np.empty(n, dtype=src.dtype)  # suffix max inside blocks of k
    for i in range(n):
        if i % k == 0:
            g[i] = src[i]
        else:
            g[i] = max(g[i - 1], src[i])
    for i in range(n - 1, -1, -1):
        if i == n - 1 or (i + 1) % k == 0:
            s[i] = src[i]
        else:
            s[i] = max(s[i + 1], src[i])
    for i in range(m):
        dst[i] = max(s[i], g[i + k - 1])


@nb.njit(cache=True)
def window_max(hm: np.ndarray, a: int, b: int) -> np.ndarray:
    """``z[x, y] = max(hm[x:x+a, y:y+b])`` for every LP, shape (L-a+1, W-b+1)."""
    L, W = hm.shape
    mx = L - a + 1
    my = W - b + 1
    tmp = np.empty((mx, W), dtype=hm.dtype)
    col = np.empty(L, dtype=hm.dtype)
    out_col = np.empty(mx, dtype=hm.dtype)
    for y in range(W):
        for x in range(L):
            col[x] = hm[x, y]
        _sliding_max_1d(col, a, out_col)
        for x in range(mx):
            tmp[x, y] = out_col[x]
    out = np.empty((mx, my), dtype=hm.dtype)
    for x in range(mx):
        _sliding_max_1d(tmp[x], b, out[x])
    return out


@nb.njit(cache=True)
def hull_depth(px: float, py: float, pts: np.ndarray, m: int) -> float:
    """Signed distance of (px, py) into the convex hull of ``pts[:m]``: the least distance to
    an edge, positive inside, negative outside; NaN when the hull has no area (fewer than
    three points, or all on a line). Andrew's monotone chain."""
    if m < 3:
        return np.nan
    idx = np.argsort(pts[:m, 0] * 1e6 + pts[:m, 1])
    hull = np.empty((2 * m, 2))
    k = 0
    for t in range(m):  # lower hull
        i = idx[t]
        while k >= 2 and ((hull[k - 1, 0] - hull[k - 2, 0]) * (pts[i, 1] - hull[k - 2, 1])
                          - (hull[k - 1, 1] - hull[k - 2, 1]) * (pts[i, 0] - hull[k - 2, 0])) <= _EPS:
            k -= 1
        hull[k, 0] = pts[i, 0]
        hull[k, 1] = pts[i, 1]
        k += 1
    lo = k + 1
    for t in range(m - 2, -1, -1):  # upper hull
        i = idx[t]
        while k >= lo and ((hull[k - 1, 0] - hull[k - 2, 0]) * (pts[i, 1] - hull[k - 2, 1])
                           - (hull[k - 1, 1] - hull[k - 2, 1]) * (pts[i, 0] - hull[k - 2, 0])) <= _EPS:
            k -= 1
        hull[k, 0] = pts[i, 0]
        hull[k, 1] = pts[i, 1]
        k += 1
    k -= 1  # last point repeats the first
    if k < 3:
        return np.nan
    depth = np.inf
    for e in range(k):
        ax, ay = hull[e, 0], hull[e, 1]
        bx, by = hull[(e + 1) % k, 0], hull[(e + 1) % k, 1]
        ex, ey = bx - ax, by - ay
        ln = math.sqrt(ex * ex + ey * ey)
        if ln < _EPS:
            continue
        depth = min(depth, (ex * (py - ay) - ey * (px - ax)) / ln)
    return depth


@nb.njit(cache=True)
def inside_hull(px: float, py: float, pts: np.ndarray, m: int, margin: float) -> bool:
    """Is (px, py) inside the convex hull of ``pts[:m]`` by at least ``margin``?

    ``margin = 0`` admits the boundary (a centroid exactly over a support edge is in
    equilibrium, as the physics reference finds); ``margin > 0`` asks for a safety band.
    A hull without area holds nothing.
    """
    return hull_depth(px, py, pts, m) >= margin - _EPS  # False for NaN


@nb.njit(cache=True)
def inside_contact(gx: float, gy: float, rects: np.ndarray, k: int, margin: float,
                   pts: np.ndarray) -> bool:
    """Supported-centroid test (fig. 3): (gx, gy) in one contact rect, or in their hull,
    by at least ``margin`` cells. ``rects`` rows are [x0, y0, x1, y1]."""
    m = 0
    for e in range(k):
        x0, y0, x1, y1 = rects[e, 0], rects[e, 1], rects[e, 2], rects[e, 3]
        if (x0 + margin - _EPS <= gx <= x1 - margin + _EPS
                and y0 + margin - _EPS <= gy <= y1 - margin + _EPS):
            return True
        pts[m, 0] = x0
        pts[m, 1] = y0
        pts[m + 1, 0] = x1
        pts[m + 1, 1] = y0
        pts[m + 2, 0] = x1
        pts[m + 2, 1] = y1
        pts[m + 3, 0] = x0
        pts[m + 3, 1] = y1
        m += 4
    if k < 2:
        return False
    return inside_hull(gx, gy, pts, m, margin)


@nb.njit(cache=True)
def sorted_tops(boxes: np.ndarray, n: int):
    """Indices of the first ``n`` boxes sorted by top height, and those tops."""
    tops = np.empty(n, dtype=np.int64)
    for i in range(n):
        tops[i] = boxes[i, 2] + boxes[i, 5]
    order = np.argsort(tops, kind="mergesort")
    return order, tops[order]


@nb.njit(cache=True)
def contact_rects(x: int, y: int, a: int, b: int, z: int, boxes: np.ndarray, n: int,
                  order: np.ndarray, tops_sorted: np.ndarray, sup: np.ndarray,
                  rects: np.ndarray) -> int:
    """Supports of an LP: boxes with top ``z`` overlapping the footprint, their clipped
    contact rects ``[x0, y0, x1, y1]`` (into ``sup``/``rects``); returns their count."""
    lo = np.searchsorted(tops_sorted, z, side="left")
    hi = np.searchsorted(tops_sorted, z, side="right")
    k = 0
    for t in range(lo, hi):
        j = order[t]
        if j >= n:
            continue
        rx0 = max(x, boxes[j, 0])
        rx1 = min(x + a, boxes[j, 0] + boxes[j, 3])
        if rx1 <= rx0:
            continue
        ry0 = max(y, boxes[j, 1])
        ry1 = min(y + b, boxes[j, 1] + boxes[j, 4])
        if ry1 <= ry0:
            continue
        sup[k] = j
        rects[k, 0] = rx0
        rects[k, 1] = ry0
        rects[k, 2] = rx1
        rects[k, 3] = ry1
        k += 1
    return k


@nb.njit(cache=True)
def centroid_supported(x: int, y: int, a: int, b: int, z: int, boxes: np.ndarray, n: int,
                       order: np.ndarray, tops_sorted: np.ndarray, sup: np.ndarray,
                       rects: np.ndarray, pts: np.ndarray, margin: float) -> bool:
    """Supported-centroid test for one LP (section 3.2): on the floor, or the centroid's
    projection inside the contact with the items at the max height beneath."""
    if z == 0:
        return True
    k = contact_rects(x, y, a, b, z, boxes, n, order, tops_sorted, sup, rects)
    return inside_contact(x + 0.5 * a, y + 0.5 * b, rects, k, margin, pts)


@nb.njit(cache=True)
def support_stats(
    x: int, y: int, a: int, b: int, z: int,
    boxes: np.ndarray, order: np.ndarray, tops_sorted: np.ndarray,
) -> int:
    """Supported bottom area (cells) of the LP: footprint covered by top faces at height z."""
    lo = np.searchsorted(tops_sorted, z, side="left")
    hi = np.searchsorted(tops_sorted, z, side="right")
    area = 0
    for t in range(lo, hi):
        j = order[t]
        rx = min(x + a, boxes[j, 0] + boxes[j, 3]) - max(x, boxes[j, 0])
        if rx <= 0:
            continue
        ry = min(y + b, boxes[j, 1] + boxes[j, 4]) - max(y, boxes[j, 1])
        if ry <= 0:
            continue
        area += rx * ry
    return area


@nb.njit(cache=True, inline="always")
def heuristic_supported(hm: np.ndarray, x: int, y: int, a: int, b: int, z: int,
                        boxes: np.ndarray, order: np.ndarray, tops_sorted: np.ndarray,
                        params: np.ndarray) -> bool:
    """Zhao 2020's rule for one LP at height ``z > 0``: supported share of the bottom ≥
    params[0] with all 4 corners, ≥ params[1] with 3, or ≥ params[2]."""
    corners = 0
    if hm[x, y] == z:
        corners += 1
    if hm[x + a - 1, y] == z:
        corners += 1
    if hm[x, y + b - 1] == z:
        corners += 1
    if hm[x + a - 1, y + b - 1] == z:
        corners += 1
    ratio = support_stats(x, y, a, b, z, boxes, order, tops_sorted) / (a * b)
    return ((ratio >= params[0] - 1e-12 and corners == 4)
            or (ratio >= params[1] - 1e-12 and corners >= 3)
            or ratio >= params[2] - 1e-12)


@nb.njit(cache=True)
def mask_one(
    hm: np.ndarray, boxes: np.ndarray, n: int, a: int, b: int, h: int, H: int,
    rule: int, params: np.ndarray, mask: np.ndarray, zout: np.ndarray,
) -> int:
    """Fill ``mask[x, y]`` (uint8) and ``zout[x, y]`` for one orientation; return #feasible.

    ``params`` for the heuristic rule: [r4, r3, r_any] support ratios (Zhao 2020: 0.6, 0.8, 0.95)
    needing 4 corners, 3 corners, or none; for the centroid rule: [margin, -, -]. Cells where the footprint leaves the bin get mask 0
    and z = -1.
    """
    L, W = hm.shape
    mask[:, :] = 0
    zout[:, :] = -1
    if a > L or b > W or h > H:
        return 0
    z = window_max(hm, a, b)
    order, tops_sorted = sorted_tops(boxes, n)
    pts = np.empty((4 * n + 4, 2), dtype=np.float64)
    sup = np.empty(n + 1, dtype=np.int64)
    rects = np.empty((n + 1, 4), dtype=np.float64)
    mx = L - a + 1
    my = W - b + 1
    count = 0
    for x in range(mx):
        for y in range(my):
            zz = z[x, y]
            zout[x, y] = zz
            if zz + h > H:
                continue
            ok = True
            if zz > 0:
                if rule == RULE_HEURISTIC:
                    ok = heuristic_supported(hm, x, y, a, b, zz, boxes, order, tops_sorted,
                                             params)
                elif rule == RULE_CENTROID:
                    ok = centroid_supported(x, y, a, b, zz, boxes, n, order, tops_sorted,
                                            sup, rects, pts, params[0])
            if ok:
                mask[x, y] = 1
                count += 1
    return count


@nb.njit(cache=True)
def full_mask(
    hm: np.ndarray, boxes: np.ndarray, n: int, l: int, w: int, h: int, H: int,
    rule: int, params: np.ndarray, mask: np.ndarray, zout: np.ndarray,
) -> int:
    """Mask M[o, x, y] for both horizontal orientations (o=0: l along x; o=1: w along x)."""
    c0 = mask_one(hm, boxes, n, l, w, h, H, rule, params, mask[0], zout[0])
    if l == w:
        mask[1, :, :] = mask[0]
        zout[1, :, :] = zout[0]
        return 2 * c0
    c1 = mask_one(hm, boxes, n, w, l, h, H, rule, params, mask[1], zout[1])
    return c0 + c1


@nb.njit(cache=True)
def drift_lattice_and(out: np.ndarray, fine_mask: np.ndarray, fine_z: np.ndarray, k: int,
                      J: int, hx: int, hy: int, landing: bool = False) -> None:
    """Drift-robust feasibility (``stacking_tree:drift=D``), one orientation, in place: LP
    ``(x, y)`` of ``out`` stays feasible only if ``fine_mask`` (the plain mask on the grid
    ``k``× finer) holds at every fine LP ``(kx + jx, ky + jy)``, ``|jx|, |jy| ≤ J``, that
    lies inside the bin (``≤ hx, hy``) and where the box comes down at the same height
    (``landing``: at whatever height it comes down there)."""
    L, W = out.shape
    for x in range(L):
        for y in range(W):
            if out[x, y] == 0:
                continue
            fx, fy = k * x, k * y
            if fx > hx or fy > hy:
                continue
            z0 = fine_z[fx, fy]
            ok = True
            for jx in range(-J, J + 1):
                X = fx + jx
                if X < 0 or X > hx:
                    continue
                for jy in range(-J, J + 1):
                    Y = fy + jy
                    if Y < 0 or Y > hy:
                        continue
                    if fine_mask[X, Y] == 0 and (landing or fine_z[X, Y] == z0):
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                out[x, y] = 0
