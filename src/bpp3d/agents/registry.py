"""Policies by name: the heuristics, trained models (``pretrained:NAME`` or a ``.pt`` path) and
Stable-Baselines3 models (``sb3:PATH.zip``)."""

from __future__ import annotations

import dataclasses

from bpp3d.agents.heuristics import HEURISTICS, Policy
from bpp3d.extras import requires


def policy_names() -> list[str]:
    return sorted(HEURISTICS)


def _models_dir():
    from importlib import resources

    return resources.files("bpp3d") / "models"


def _models_table(name: str) -> dict[str, str]:
    """A name → name table shipped beside the models (``models/NAME``; {} when absent)."""
    import json

    f = _models_dir() / name
    return json.loads(f.read_text()) if f.is_file() else {}


def _aliases() -> dict[str, str]:
    """Shipped names that are the same network as another (models/aliases.json): one file."""
    return _models_table("aliases.json")


def _critics() -> dict[str, str]:
    """Shipped models whose ``+critic`` lookahead scores with another model's critic
    (models/critics.json): a network distilled by imitation has a worse judge than its
    teacher's (docs/results/what-did-not-work.md, critic lookahead)."""
    return _models_table("critics.json")


def pretrained_names() -> list[str]:
    """``pretrained:NAME`` for every shipped model, aliases included."""
    files = [f.name[:-3] for f in _models_dir().iterdir() if f.name.endswith(".pt")]
    return sorted(f"pretrained:{n}" for n in {*files, *_aliases()})


def pretrained_for(bin_size) -> list[str]:
    """``pretrained:NAME`` for every shipped network (aliases left out: one name a network)
    whose own grid is ``bin_size`` (L, W, H), e.g. the 10×10 models for (10, 10, 10)."""
    b = tuple(int(v) for v in bin_size)
    out = []
    with requires("the shipped models"):
        import torch

        files = [f for f in _models_dir().iterdir() if f.name.endswith(".pt")]
        for f in sorted(files, key=lambda f: f.name[:-3]):
            with f.open("rb") as fh:
                net = torch.load(fh, map_location="cpu", weights_only=True)["net"]
            if tuple(int(net.get(k, 10)) for k in ("L", "W", "H")) == b:
                out.append(f"pretrained:{f.name[:-3]}")
    return out


def _shipped_after(after: str, what: str):
    """The shipped after-state network ``after=pretrained:NAME`` names (models/after), or
    ``None`` for a file name (the lookahead loads it) or none."""
    if not after.startswith("pretrained:"):
        return None
    from bpp3d.agents.afterstate import AfterstateNet

    shipped = _models_dir() / "after"
    f = shipped / f"{after.split(':', 1)[1]}.pt"
    if not f.is_file():
        names = sorted(g.name[:-3] for g in shipped.iterdir()
                       if g.name.endswith(".pt")) if shipped.is_dir() else []
        raise ValueError(f"{what} after={after!r}: no such after-state network ships; choose "
                         f"from {', '.join('pretrained:' + n for n in names) or 'none'}")
    return AfterstateNet.load(f)


def get_policy(name: str | Policy, seed: int | None = 0) -> Policy:
    """A policy instance by name. Unknown names raise ``ValueError`` with the choices; a
    model without torch installed :class:`~bpp3d.extras.MissingExtra`."""
    if isinstance(name, Policy):
        return name
    if "+fits" in name:  # one-step lookahead over a heuristic's top placements
        base, _, opts = name.partition("+fits")
        if opts and not opts.startswith(":"):
            raise ValueError(f"bad policy {name!r}: write NAME+fits or NAME+fits:top=N,...")
        from bpp3d.agents.fits import FitsLookahead, parse_fits

        cfg = parse_fits(opts[1:])
        if cfg.after:
            with requires(f"policy {name!r}"):
                import torch  # noqa: F401 - the extra, named if missing
        p = FitsLookahead(get_policy(base, seed=seed), cfg,
                          after=_shipped_after(cfg.after, "fits"))
        p.name = name
        return p
    if "+critic" in name:  # one-step critic lookahead over the network's top placements
        base, _, opts = name.partition("+critic")
        if opts and not opts.startswith(":"):
            raise ValueError(f"bad policy {name!r}: write NAME+critic or NAME+critic:top=N,...")
        with requires(f"policy {name!r}"):
            from bpp3d.agents.critic import CriticLookahead, parse_critic

        cfg = parse_critic(opts[1:])
        if not cfg.value and (cfg.keep or not cfg.after) and base.startswith("pretrained:"):
            # the model's judge, if it names one (with after= and keep=N, it judges the N)
            judge = _critics().get(base.split(":", 1)[1])
            if judge:
                cfg = dataclasses.replace(cfg, value=f"pretrained:{judge}")
        proposer = get_policy(base, seed=seed)
        CriticLookahead.check_base(proposer)  # before loading another model as the judge
        p = CriticLookahead(proposer, cfg, get_policy(cfg.value) if cfg.value else None,
                            after=_shipped_after(cfg.after, "critic"))
        p.name = name
        return p
    if name in HEURISTICS:
        cls = HEURISTICS[name]
        return cls(seed) if name == "random" else cls()
    if name.startswith("pretrained:"):
        model = name.split(":", 1)[1]
        f = _models_dir() / f"{_aliases().get(model, model)}.pt"
        if not f.is_file():
            raise ValueError(f"policy {name!r} is not available: no trained model {model!r} ships")
        with requires(f"policy {name!r}"):
            from bpp3d.agents.policy import NetPolicy

        p = NetPolicy.load(f)
        p.name = name
        return p
    if name.startswith("sb3:"):  # a MaskablePPO .zip trained on bpp3d/OnlineBPP-flat-v0
        import os

        path = name.split(":", 1)[1]
        if not os.path.isfile(path):
            raise ValueError(f"no model file {path!r}")
        with requires(f"policy {name!r}", extra="sb3"):
            import sb3_contrib  # noqa: F401 - the extra, named if missing

            from bpp3d.agents.sb3 import SB3Policy
        try:
            return SB3Policy.load(path)
        except Exception as e:  # a broken or foreign file: one line, not a traceback
            raise ValueError(f"cannot load model {path!r}: "
                             f"{(str(e).strip() or type(e).__name__).splitlines()[0]}") from None
    if name.endswith(".pt"):
        import os

        if not os.path.isfile(name):
            raise ValueError(f"no model file {name!r}")
        with requires(f"policy {name!r}"):
            from bpp3d.agents.policy import NetPolicy

        try:
            return NetPolicy.load(name)
        except Exception as e:  # a broken or foreign file: one line, not a traceback
            raise ValueError(f"cannot load model {name!r}: {str(e).splitlines()[0]}") from None
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(policy_names())}")
