"""Policies by name: the heuristics now, trained models (``pretrained:NAME`` or a path) later."""

from __future__ import annotations

from bpp3d.agents.heuristics import HEURISTICS, Policy


def policy_names() -> list[str]:
    return sorted(HEURISTICS)


def get_policy(name: str | Policy, seed: int | None = 0) -> Policy:
    """A policy instance by name. Unknown names raise ``ValueError`` with the choices."""
    if isinstance(name, Policy):
        return name
    if name in HEURISTICS:
        cls = HEURISTICS[name]
        return cls(seed) if name == "random" else cls()
    if name.startswith("pretrained:") or name.endswith(".pt"):
        raise ValueError(f"policy {name!r} is not available: no trained models ship yet")
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(policy_names())}")
