"""Registers ``bpp3d/OnlineBPP-v0`` with Gymnasium."""

ENV_ID = "bpp3d/OnlineBPP-v0"


def register_envs() -> None:
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="bpp3d.env.env:OnlineBPPEnv")
