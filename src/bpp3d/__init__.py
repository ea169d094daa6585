"""bpp3d — online 3D bin packing for palletizing robots.

Implements Zhao et al., *Learning Practically Feasible Policies for Online 3D Bin Packing*:
the packing model (section 3.1), stability rules (section 3.2), benchmarks (section 4.2).

Importing the package registers its Gymnasium ids (``bpp3d/OnlineBPP-v0``,
``bpp3d/OnlineBPP-flat-v0``); that imports Gymnasium only, not the environment or torch.
"""

__version__ = "0.1.0"

from bpp3d.env.registration import register_envs as _register_envs  # noqa: E402

_register_envs()
