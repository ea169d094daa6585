"""Plain-Python reference versions of the rules: one LP at a time, straight from the text.

Slow on purpose: the oracle for tests (mask ⇔ feasibility) and the baseline in ``bpp3d bench``.
Contact is taken from the height map cell by cell; the hull is scipy's.
"""

from __future__ import annotations

import numpy as np

from bpp3d.core.bin import Bin, oriented


def _contact_cells(bin: Bin, x: int, y: int, a: int, b: int, z: int):
    patch = bin.heightmap[x:x + a, y:y + b]
    return [(x + i, y + j) for i in range(a) for j in range(b) if patch[i, j] == z]


def heuristic_ok(bin, item, o, x, y, r4=0.6, r3=0.8, r_any=0.95) -> bool:
    a, b, _ = oriented(item, o)
    z = bin.z_at(x, y, a, b)
    if z == 0:
        return True
    cells = _contact_cells(bin, x, y, a, b, z)
    ratio = len(cells) / (a * b)
    hm = bin.heightmap
    corners = sum(hm[i, j] == z for i, j in ((x, y), (x + a - 1, y), (x, y + b - 1),
                                               (x + a - 1, y + b - 1)))
    e = 1e-12
    return (ratio >= r4 - e and corners == 4) or (ratio >= r3 - e and corners >= 3) \
        or ratio >= r_any - e


def centroid_ok(bin, item, o, x, y, margin: float = 1e-6) -> bool:
    """Centroid inside the convex hull of the contact cells' squares by ``margin`` (or on floor)."""
    a, b, _ = oriented(item, o)
    z = bin.z_at(x, y, a, b)
    if z == 0:
        return True
    cells = _contact_cells(bin, x, y, a, b, z)
    pts = np.array([(i + di, j + dj) for i, j in cells for di in (0, 1) for dj in (0, 1)],
                   dtype=float)
    c = np.array([x + a / 2, y + b / 2])
    if len(np.unique(pts[:, 0])) < 2 or len(np.unique(pts[:, 1])) < 2:
        return False
    from scipy.spatial import ConvexHull

    hull = ConvexHull(pts)
    # every facet's plane equation (outward unit normals) at most -margin at c
    return bool(np.all(hull.equations[:, :2] @ c + hull.equations[:, 2] <= -margin + 1e-9))


def reference_mask(bin: Bin, item, rule: str = "none", **opts) -> np.ndarray:
    """M[o, x, y] by testing every LP one by one."""
    check = {"none": None, "heuristic": heuristic_ok, "centroid": centroid_ok}[rule]
    m = np.zeros((2, bin.L, bin.W), dtype=np.uint8)
    for o in (0, 1):
        a, b, _ = oriented(item, o)
        for x in range(bin.L - a + 1):
            for y in range(bin.W - b + 1):
                if bin.fits(item, o, x, y) and (check is None or check(bin, item, o, x, y, **opts)):
                    m[o, x, y] = 1
    return m
