"""The one-step critic lookahead (``NAME+critic``), re-exported from its home,
:mod:`bpp3d.agents.critic`: it is a network policy's own decoding, built from agents alone, and
the policy registry (agents) names it, so it lives a layer below search."""

from bpp3d.agents.critic import CriticConfig, CriticLookahead, parse_critic

__all__ = ["CriticConfig", "CriticLookahead", "parse_critic"]
