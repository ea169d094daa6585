"""Feasibility rules (:mod:`~bpp3d.stability.rules`, the registry) and their physics reference.

The rule registry imports no rule beyond its own; :mod:`~bpp3d.stability.physics` registers
the ``physics`` rule itself, and is imported here so that the name resolves wherever
``bpp3d.stability.rules`` is used (pybullet itself is only imported on the first simulation).
"""

from bpp3d.stability import physics as _physics  # noqa: F401 - registers the "physics" rule
