"""Gymnasium environment (section 3.1), split Jumanji-style: types, generator, reward, viewer."""

from bpp3d.env.registration import ENV_ID, register_envs

register_envs()

__all__ = ["ENV_ID", "register_envs"]
