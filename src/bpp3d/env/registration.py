"""Registers the environment ids with Gymnasium; ``import bpp3d`` runs it.

Cheap on purpose: it imports Gymnasium only (the environment, numba and the stability rules
load at the first ``gym.make``), never torch.
"""

ENV_ID = "bpp3d/OnlineBPP-v0"
FLAT_ENV_ID = "bpp3d/OnlineBPP-flat-v0"
ENV_IDS = {  # id -> the keyword arguments it fixes
    ENV_ID: {},
    FLAT_ENV_ID: {"action_space": "flat"},
}


def register_envs() -> None:
    """Register every id in :data:`ENV_IDS` (again: a no-op)."""
    import gymnasium as gym

    for env_id, kwargs in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="bpp3d.env.env:OnlineBPPEnv", kwargs=kwargs)
