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
    if name.startswith("pretrained:"):
        from importlib import resources

        model = name.split(":", 1)[1]
        f = resources.files("bpp3d") / "models" / f"{model}.pt"
        if not f.is_file():
            raise ValueError(f"policy {name!r} is not available: no trained model {model!r} ships")
        from bpp3d.agents.policy import NetPolicy

        p = NetPolicy.load(f)
        p.name = name
        return p
    if name.endswith(".pt"):
        import os

        if not os.path.isfile(name):
            raise ValueError(f"no model file {name!r}")
        from bpp3d.agents.policy import NetPolicy

        try:
            return NetPolicy.load(name)
        except Exception as e:  # a broken or foreign file: one line, not a traceback
            raise ValueError(f"cannot load model {name!r}: {str(e).splitlines()[0]}") from None
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(policy_names())}")
