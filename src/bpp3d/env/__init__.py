"""Gymnasium environment (section 3.1), split Jumanji-style: types, generator, reward, viewer.

The ids (``bpp3d/OnlineBPP-v0``, ``bpp3d/OnlineBPP-flat-v0``) are registered by ``import
bpp3d`` (:mod:`bpp3d.env.registration`), so ``gym.make("bpp3d:bpp3d/OnlineBPP-v0")`` works
with nothing else imported.
"""

from bpp3d.env.registration import ENV_ID, ENV_IDS, FLAT_ENV_ID, register_envs

__all__ = ["ENV_ID", "ENV_IDS", "FLAT_ENV_ID", "register_envs"]
