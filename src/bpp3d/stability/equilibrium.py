"""Static equilibrium of the stack under a placement, as a linear program (an option of the
``stacking_tree`` rule: ``stacking_tree:lp=1``).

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
two moments. Feasibility by HiGHS (:func:`scipy.optimize.linprog`).
"""

from __future__ import annotations

import numpy as np

from bpp3d.core import kernels as K
from bpp3d.core.bin import oriented


def _corners(rect, margin: float) -> np.ndarray:
    x0, y0, x1, y1 = (float(v) for v in rect)
    if x1 - x0 > 2 * margin:
        x0, x1 = x0 + margin, x1 - margin
    else:
        x0 = x1 = 0.5 * (x0 + x1)
    if y1 - y0 > 2 * margin:
        y0, y1 = y0 + margin, y1 - margin
    else:
        y0 = y1 = 0.5 * (y0 + y1)
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def equilibrium_exists(bin, tree, item, o: int, x: int, y: int, mass: float,
                       margin: float, whole: bool = False) -> bool:
    """Whether the placement of ``item`` (mass ``mass``) at LP ``(x, y)`` admits a static
    equilibrium of compressive contact forces (see the module docstring)."""
    from scipy.optimize import linprog

    a, b, h = oriented(item, o)
    n = bin.n
    boxes = bin.boxes
    z = bin.z_at(x, y, a, b)
    if z == 0:
        return True
    order, tops = K.sorted_tops(boxes, n)
    sup = np.empty(n + 1, dtype=np.int64)
    rects = np.empty((n + 1, 4))
    k = K.contact_rects(x, y, a, b, z, boxes, n, order, tops, sup, rects)
    if k == 0:
        return False
    # bodies: the new item (index n) and everything under it
    edges: list[tuple[int, int, np.ndarray]] = [(n, int(sup[e]), rects[e].copy())
                                                for e in range(k)]
    active, todo = set(), [int(sup[e]) for e in range(k)]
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
    for c, (u, d, rect) in enumerate(edges):
        pts = _corners(rect, margin)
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
