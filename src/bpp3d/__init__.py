"""bpp3d — online 3D bin packing for palletizing robots.

Implements Zhao et al., *Learning Practically Feasible Policies for Online 3D Bin Packing*:
the packing model (section 3.1), stability rules (section 3.2), benchmarks (section 4.2).

Importing the package registers its Gymnasium ids (``bpp3d/OnlineBPP-v0``,
``bpp3d/OnlineBPP-flat-v0``); that imports Gymnasium only, not the environment or torch.
``bpp3d.Packer`` (the library API, :mod:`bpp3d.packer`) is imported on first use.
"""

from bpp3d._version import __version__  # noqa: F401
from bpp3d.env.registration import register_envs as _register_envs

_register_envs()

_LAZY = ("Packer", "PackerError", "Placement", "PlaceResult", "Correction", "PackerState")


def __getattr__(name: str):
    """``bpp3d.Packer`` and its result types, imported on first access (``import bpp3d``
    stays cheap: no torch, no numba)."""
    if name in _LAZY:
        from bpp3d import packer

        return getattr(packer, name)
    raise AttributeError(f"module 'bpp3d' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_LAZY])
