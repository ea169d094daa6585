"""Rendering of a bin: text height map and a matplotlib 3D picture."""

from __future__ import annotations

import numpy as np


def ansi(bin) -> str:
    """The height map as text, x down, y across."""
    rows = [" ".join(f"{int(v):3d}" for v in row) for row in bin.heightmap]
    return f"{bin!r}\n" + "\n".join(rows)


def draw(bin_size, placements, ax=None, title: str | None = None):
    """Draw boxes (dicts with ``pos`` and ``size``) on a matplotlib 3D axis."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if ax is None:
        fig = plt.figure(figsize=(6, 6))
        ax = fig.add_subplot(111, projection="3d")
    L, W, H = bin_size
    cmap = plt.get_cmap("tab20")
    for i, p in enumerate(placements):
        (x, y, z), (a, b, c) = p["pos"], p["size"]
        v = np.array([[x, y, z], [x + a, y, z], [x + a, y + b, z], [x, y + b, z],
                      [x, y, z + c], [x + a, y, z + c], [x + a, y + b, z + c], [x, y + b, z + c]])
        faces = [[v[0], v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]], [v[0], v[1], v[5], v[4]],
                 [v[2], v[3], v[7], v[6]], [v[1], v[2], v[6], v[5]], [v[0], v[3], v[7], v[4]]]
        ax.add_collection3d(Poly3DCollection(faces, facecolor=cmap(i % 20), edgecolor="k",
                                             linewidths=0.4, alpha=0.9))
    ax.set_xlim(0, L)
    ax.set_ylim(0, W)
    ax.set_zlim(0, H)
    ax.set_box_aspect((L, W, H))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if title:
        ax.set_title(title)
    return ax


def rgb_array(bin) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    ax = draw(bin.size, [p.to_dict() for p in bin.placements()])
    fig = ax.figure
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def save_png(bin_size, placements, path, title: str | None = None) -> None:
    """Write a PNG picture of a packed bin (atomically)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from bpp3d.io import atomic_write

    ax = draw(bin_size, placements, title=title)
    try:
        atomic_write(path, lambda f: ax.figure.savefig(f, format="png", dpi=110,
                                                      bbox_inches="tight"))
    finally:
        plt.close(ax.figure)
