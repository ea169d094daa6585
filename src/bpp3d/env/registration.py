"""Registers the environment ids with Gymnasium; ``import bpp3d`` runs it.

Cheap on purpose: it imports Gymnasium only (the environment, numba and the stability rules
load at the first ``gym.make``), never torch.
"""

ENV_ID = "bpp3d/OnlineBPP-v0"
FLAT_ENV_ID = "bpp3d/OnlineBPP-flat-v0"
MULTI_ENV_ID = "bpp3d/MultiPallet-v0"
MULTI_FLAT_ENV_ID = "bpp3d/MultiPallet-flat-v0"
ENV_IDS = {  # id -> (entry point, the keyword arguments it fixes)
    ENV_ID: ("bpp3d.env.env:OnlineBPPEnv", {}),
    FLAT_ENV_ID: ("bpp3d.env.env:OnlineBPPEnv", {"action_space": "flat"}),
    MULTI_ENV_ID: ("bpp3d.env.pallets:MultiPalletEnv", {}),
    MULTI_FLAT_ENV_ID: ("bpp3d.env.pallets:MultiPalletEnv", {"action_space": "flat"}),
}


def register_envs() -> None:
    """Register every id in :data:`ENV_IDS` (again: a no-op)."""
    import gymnasium as gym

    for env_id, (entry, kwargs) in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, kwargs=kwargs)
