"""bpp3d — online 3D bin packing for palletizing robots.

Implements Zhao et al., *Learning Practically Feasible Policies for Online 3D Bin Packing*:
the packing model (section 3.1), stability rules (section 3.2), benchmarks (section 4.2).
"""

__version__ = "0.1.0"
