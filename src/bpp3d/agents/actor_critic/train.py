"""Training of the decoupled actor-critic (section 3.3), CleanRL-style: config, then one flat
rollout/update loop.

Loss (eq. 5–6): α·L_actor + β·L_critic + ω·E_inf − ψ·E_entropy with n-step returns (γ = 1).
Optimizers: ``acktr`` (K-FAC natural gradient with a KL trust region, Wu et al. 2017),
``a2c`` (RMSprop), ``ppo`` (clipped surrogate, Adam; use a longer ``n_steps``). Checkpoints are written atomically and load with
``torch.load(weights_only=True)``; they carry their config.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from bpp3d.agents.networks import ActorCritic, NetConfig, state_tensor
from bpp3d.agents.vec import BatchEnv, ProcessBatchEnv, RayBatchEnv
from bpp3d.io import atomic_write


@dataclass
class TrainConfig:
    dataset: str = "rs"            # rs | cut1 | cut2 | mix: sequences drawn fresh every episode
    nonunit: bool = False          # the non-unit item sizes (section 5.4): fine grids only
    resolution: int = 10
    stability: str = "stacking_tree"
    drift_cm: float = 0.0          # the robot's placement drift (bpp3d.env.drift), in the
    drift_prob: float = 0.0        # training envs and the held-out evaluations alike
    algo: str = "acktr"            # acktr | a2c | ppo
    steps: int = 1_000_000         # environment steps in total
    envs: int = 16
    n_steps: int = 5               # n-step returns
    gamma: float = 1.0
    alpha: float = 1.0             # actor loss weight
    beta: float = 0.5              # critic loss weight
    omega: float = 0.01            # E_inf weight
    psi: float = 0.01              # entropy weight
    reward_beta: float = 0.1       # collision-free reward weight (section 3.3); 0: ablation
    entrance: str = "+x"
    safe_lps: str = "feasible"     # V_safe over the next item's feasible LPs, or all "cells"
    lr: float = 0.25               # ACKTR learning rate (a2c: 7e-4)
    kl_clip: float = 1e-4          # ACKTR's trust region; 1e-3 (the paper's Atari value)
                                   # collapsed the entropy here within 40k steps
    ppo_epochs: int = 4
    ppo_minibatches: int = 4
    ppo_clip: float = 0.2
    fisher: str = "raw"            # acktr: Fisher of the raw heads ("raw") or masked ("masked")
    channels: int = 64
    hidden: int = 256
    pool: int = 1                  # trunk pooling (NetConfig.pool)
    conditional: bool = True
    action_space: str = "decomposed"  # decomposed | unified (the 2020 method) | continuous
    heads: str = "mlp"             # decomposed x/y heads: mlp (the paper's) | spatial
    use_mask: bool = True
    seed: int = 0
    eval_every: int = 50_000       # env steps between evaluations
    eval_episodes: int = 100
    checkpoint_every: int = 50_000
    threads: int = 1
    rollout_workers: int = 0       # 0: envs stepped in this process; N: N worker processes
    ray: str = ""                  # Ray address: rollout shards and evaluation on the cluster
    init: str = ""                 # start from this checkpoint's weights (a fine-tuning run)
    anneal: bool = False           # lr and kl_clip decay linearly to 0 over `steps`
    bc: str = ""                   # warm start: imitate this policy first (imitation.py)
    bc_episodes: int = 4000        # teacher episodes collected for it
    bc_epochs: int = 10
    bc_lr: float = 1e-3

    def net(self) -> NetConfig:
        R = self.resolution
        return NetConfig(R, R, R, self.channels, self.hidden, self.conditional,
                         action_space=self.action_space, heads=self.heads, pool=self.pool)


def save_checkpoint(path: Path, model, optimizer, cfg: TrainConfig, state: dict) -> None:
    """Atomic: never a partial checkpoint, even if the run is killed while writing."""
    ck = {"config": asdict(cfg), "net": cfg.net().to_dict(), "model": model.state_dict(),
          "optimizer": optimizer.state_dict(), "state": state}
    atomic_write(path, lambda f: torch.save(ck, f))


def load_checkpoint(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def make_optimizer(cfg: TrainConfig, model):
    if cfg.algo == "acktr":
        from bpp3d.agents.kfac import KFACOptimizer

        # Cholesky inverses: the same factored-damping update as eigh, ~25% faster per update
        return KFACOptimizer(model, lr=cfg.lr, kl_clip=cfg.kl_clip, inverse="cholesky")
    if cfg.algo == "a2c":
        return torch.optim.RMSprop(model.parameters(), lr=cfg.lr, alpha=0.99, eps=1e-5)
    if cfg.algo == "ppo":
        return torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=1e-5)
    raise ValueError(f"unknown algorithm {cfg.algo!r}; choose acktr, a2c or ppo")


def evaluate_model(model, cfg: TrainConfig, seqset, episodes: int, evaluate=None) -> dict:
    """Greedy policy on held-out sequences under the training rule. ``evaluate``: the
    evaluation to run it (default :func:`bpp3d.agents.evaluation.evaluate`; ``bpp3d train``
    passes :func:`bpp3d.evaluate.evaluate`, the same with search on top)."""
    from bpp3d.agents.policy import NetPolicy

    if evaluate is None:
        from bpp3d.agents.evaluation import evaluate

    pol = NetPolicy(model, cfg.resolution)
    if cfg.ray:  # a plain copy for the cluster (the training model carries K-FAC hooks)
        clone = ActorCritic(cfg.net())
        clone.load_state_dict(model.state_dict())
        pol = NetPolicy(clone.eval(), cfg.resolution)
    res = evaluate(pol, seqset, rule=cfg.stability, episodes=episodes,
                   ray_address=cfg.ray or None, drift_cm=cfg.drift_cm, drift_prob=cfg.drift_prob)
    return res["summary"]


def train(cfg: TrainConfig, out: Path, resume: bool = False, progress=None, log=print,
          evaluate=None) -> dict:
    """Train (or ``resume``) the run in ``out``; ``evaluate`` runs the held-out evaluations
    (:func:`evaluate_model`)."""
    torch.set_num_threads(cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    ck = load_checkpoint(ckpt) if resume and ckpt.exists() else None
    if ck is not None:  # continue the run as it was configured; only `steps` and where the
        # rollouts run (this machine's processes, a Ray cluster) come from this invocation
        saved = dict(ck["config"], steps=cfg.steps, rollout_workers=cfg.rollout_workers,
                     ray=cfg.ray)
        cfg = TrainConfig(**{k: v for k, v in saved.items() if k in TrainConfig.__annotations__})
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = ActorCritic(cfg.net())
    optimizer = make_optimizer(cfg, model)
    step, best = 0, -1.0
    history: list[dict] = []
    if ck is not None:
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        step, best, history = ck["state"]["step"], ck["state"]["best"], ck["state"]["history"]
        torch.set_rng_state(ck["state"]["torch_rng"])
        log(f"resumed from {ckpt} at step {step}")
    elif cfg.init:
        init = load_checkpoint(cfg.init)
        if init["net"] != cfg.net().to_dict():
            raise ValueError(f"{cfg.init}: its network {init['net']} is not this run's "
                             f"{cfg.net().to_dict()}")
        model.load_state_dict(init["model"])
        log(f"weights from {cfg.init} (step {init['state']['step']})")
    R = cfg.resolution
    if ck is None and cfg.bc:
        _warm_start(cfg, model, optimizer, out, log, evaluate)
    envs = _load_envs(out / "envs.pkl", step) if resume else None
    if envs is None:
        envs = BatchEnv(cfg.envs, seed=cfg.seed + step, bin_size=(R, R, R),
                        sequences=cfg.dataset, nonunit=cfg.nonunit, stability=cfg.stability,
                        reward_beta=cfg.reward_beta, entrance=cfg.entrance,
                        safe_lps=cfg.safe_lps, drift_cm=cfg.drift_cm,
                        drift_prob=cfg.drift_prob)
    if cfg.ray:
        envs = RayBatchEnv(envs, max(1, cfg.rollout_workers or 2), cfg.ray)
    elif cfg.rollout_workers > 0:
        envs = ProcessBatchEnv(envs, cfg.rollout_workers)
    try:
        return _loop(cfg, out, model, optimizer, envs, step, best, history, progress, log,
                     evaluate)
    finally:
        if hasattr(envs, "close"):
            envs.close()


def _loop(cfg, out, model, optimizer, envs, step, best, history, progress, log,
          evaluate=None) -> dict:
    from bpp3d.core import datasets

    R = cfg.resolution
    ckpt = out / "checkpoint.pt"
    val = datasets.heldout(cfg.dataset, cfg.eval_episodes, R, cfg.seed, nonunit=cfg.nonunit)
    writer = _writer(out)
    B, T = cfg.envs, cfg.n_steps
    next_eval = (step // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    t_start = time.time()
    skipped = 0
    while step < cfg.steps:
        if cfg.anneal and cfg.algo == "acktr":
            frac = 1.0 - step / cfg.steps
            optimizer.param_groups[0]["lr"] = cfg.lr * frac
            optimizer.param_groups[0]["kl_clip"] = cfg.kl_clip * frac
        elif cfg.anneal:
            optimizer.param_groups[0]["lr"] = cfg.lr * (1.0 - step / cfg.steps)
        # ---- rollout: T steps of B envs --------------------------------------------------
        S, M, A, Rw, D = [], [], [], [], []
        for _ in range(T):
            hm, items, mask = envs.observations()
            s = state_tensor(hm, items, mask, R)
            m = torch.as_tensor(mask, dtype=torch.bool)
            with torch.no_grad():
                out_t = model(s, m, use_mask=cfg.use_mask)
            r, d = envs.step(out_t["action"].numpy())
            a = out_t["raw_action"]  # what log-probabilities are re-evaluated on
            S.append(s)
            M.append(m)
            A.append(a)
            Rw.append(torch.as_tensor(r))
            D.append(torch.as_tensor(d))
        hm, items, mask = envs.observations()
        with torch.no_grad():
            ret = model.value(state_tensor(hm, items, mask, R))
        returns = []
        for t in reversed(range(T)):  # n-step returns, cut at episode ends
            ret = Rw[t] + cfg.gamma * (1.0 - D[t]) * ret
            returns.append(ret)
        returns = torch.cat(returns[::-1])
        s, m, a = torch.cat(S), torch.cat(M), torch.cat(A)

        # ---- update (eq. 5–6) ----------------------------------------------------------------
        update = _ppo_update if cfg.algo == "ppo" else _ac_update
        l_actor, l_critic, e_inf, ent, n_bad = update(cfg, model, optimizer, s, m, a, returns)
        skipped += n_bad  # non-finite updates are skipped, never applied
        if skipped > 100:
            raise FloatingPointError(f"{skipped} non-finite updates by step {step}")
        step += B * T
        if progress:
            progress(B * T)

        # ---- logging, evaluation, checkpoints ---------------------------------------------
        utils, items_ = envs.pop_episodes()
        if writer is not None:
            writer.add_scalar("loss/actor", l_actor.item(), step)
            writer.add_scalar("loss/critic", l_critic.item(), step)
            writer.add_scalar("loss/e_inf", e_inf.item(), step)
            writer.add_scalar("loss/entropy", ent.item(), step)
            if utils:
                writer.add_scalar("train/utilization", float(np.mean(utils)), step)
                writer.add_scalar("train/items", float(np.mean(items_)), step)
            writer.add_scalar("train/skipped_updates", skipped, step)
        if step >= next_eval or step >= cfg.steps:
            next_eval += cfg.eval_every
            ev = evaluate_model(model, cfg, val, cfg.eval_episodes, evaluate)
            rec = {"step": step, "eval_utilization": ev["utilization_mean"],
                   "eval_items": ev["items_mean"], "entropy": ent.item(),
                   "e_inf": e_inf.item(), "minutes": (time.time() - t_start) / 60}
            history.append(rec)
            if writer is not None:
                writer.add_scalar("eval/utilization", ev["utilization_mean"], step)
            log(json.dumps(rec))
            if ev["utilization_mean"] > best:
                best = ev["utilization_mean"]
                save_checkpoint(out / "best.pt", model, optimizer, cfg,
                                _state(step, best, history))
        if step >= next_ckpt or step >= cfg.steps:
            next_ckpt += cfg.checkpoint_every
            save_checkpoint(ckpt, model, optimizer, cfg, _state(step, best, history))
            _save_envs(out / "envs.pkl", envs, step)
    if writer is not None:
        writer.close()
    return {"step": step, "best_eval_utilization": best, "history": history}


def _warm_start(cfg: TrainConfig, model, optimizer, out: Path, log, evaluate=None) -> None:
    """Imitation of ``cfg.bc`` (imitation.py) before the RL loop; the result is kept as
    ``bc.pt`` (a step-0 checkpoint) with its held-out utilization in its history."""
    from bpp3d.agents.actor_critic import imitation
    from bpp3d.agents.registry import get_policy
    from bpp3d.core import datasets

    R = cfg.resolution
    t0 = time.time()
    envs = BatchEnv(cfg.envs, seed=cfg.seed + 1_000_003, bin_size=(R, R, R),
                    sequences=cfg.dataset, nonunit=cfg.nonunit, stability=cfg.stability,
                    reward_beta=cfg.reward_beta, entrance=cfg.entrance, safe_lps=cfg.safe_lps,
                    drift_cm=cfg.drift_cm, drift_prob=cfg.drift_prob)
    demos = imitation.collect(envs, get_policy(cfg.bc), cfg.bc_episodes)
    log(f"imitation of {cfg.bc}: {len(demos)} states from {cfg.bc_episodes} episodes")
    fit = imitation.fit(model, demos, R, epochs=cfg.bc_epochs, lr=cfg.bc_lr, seed=cfg.seed,
                        log=lambda d: log(json.dumps(d)))
    val = datasets.heldout(cfg.dataset, cfg.eval_episodes, R, cfg.seed, nonunit=cfg.nonunit)
    ev = evaluate_model(model, cfg, val, cfg.eval_episodes, evaluate)
    rec = {"step": 0, "bc": cfg.bc, "eval_utilization": ev["utilization_mean"],
           "eval_items": ev["items_mean"], "teacher_agreement": fit["teacher_agreement"],
           "minutes": (time.time() - t0) / 60}
    log(json.dumps(rec))
    save_checkpoint(out / "bc.pt", model, optimizer, cfg, _state(0, -1.0, [rec]))


def _ac_update(cfg: TrainConfig, model, optimizer, s, m, a, returns):
    """A2C / ACKTR: one gradient step of eq. 5 on the whole rollout."""
    o = model(s, m, action=a, use_mask=cfg.use_mask)
    adv = returns - o["value"].detach()
    l_actor = -(adv * o["logp"]).mean()
    l_critic = (returns - o["value"]).pow(2).mean()
    e_inf = o["e_inf"].mean()
    ent = o["entropy"].mean()
    loss = cfg.alpha * l_actor + cfg.beta * l_critic + cfg.omega * e_inf - cfg.psi * ent
    if cfg.algo == "acktr":
        # Fisher from the model's own predictive distributions (ACKTR, section 3.1): actions
        # sampled from the heads' raw softmax (the masked ε-distribution has no curvature
        # along infeasible logits, where E_inf pushes; its natural gradient there would be
        # 1/damping), values from N(V(s), 1).
        raw_fisher = cfg.fisher == "raw"
        with torch.no_grad():
            a_f = model(s, m, use_mask=cfg.use_mask and not raw_fisher)["raw_action"]
        of = model(s, m, action=a_f, use_mask=cfg.use_mask and not raw_fisher)
        v_noise = of["value"].detach() + torch.randn_like(of["value"])
        fisher = -of["logp"].mean() + 0.5 * (of["value"] - v_noise).pow(2).mean()
        optimizer.zero_grad()
        with optimizer.fisher_stats():
            fisher.backward()
    optimizer.zero_grad()
    loss.backward()
    grads_ok = all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    if not (math.isfinite(loss.item()) and grads_ok):
        return l_actor, l_critic, e_inf, ent, 1
    if cfg.algo == "a2c":
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
    optimizer.step()
    return l_actor, l_critic, e_inf, ent, 0


def _ppo_update(cfg: TrainConfig, model, optimizer, s, m, a, returns):
    """PPO (Schulman et al. 2017): clipped surrogate over ``ppo_epochs`` passes of minibatches,
    plus the same critic, E_inf and entropy terms as eq. 5."""
    with torch.no_grad():
        old = model(s, m, action=a, use_mask=cfg.use_mask)
    old_logp = old["logp"]
    adv_all = returns - old["value"]
    n = len(returns)
    mb = max(1, n // cfg.ppo_minibatches)
    bad = 0
    for _ in range(cfg.ppo_epochs):
        for idx in torch.randperm(n).split(mb):
            o = model(s[idx], m[idx], action=a[idx], use_mask=cfg.use_mask)
            adv = adv_all[idx]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8) if len(idx) > 1 else adv
            ratio = torch.exp(o["logp"] - old_logp[idx])
            l_actor = -torch.min(ratio * adv, ratio.clamp(1 - cfg.ppo_clip, 1 + cfg.ppo_clip)
                                 * adv).mean()
            l_critic = (returns[idx] - o["value"]).pow(2).mean()
            e_inf, ent = o["e_inf"].mean(), o["entropy"].mean()
            loss = cfg.alpha * l_actor + cfg.beta * l_critic + cfg.omega * e_inf - cfg.psi * ent
            optimizer.zero_grad()
            loss.backward()
            if not math.isfinite(loss.item()):
                bad += 1
                continue
            torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
            optimizer.step()
    return l_actor, l_critic, e_inf, ent, bad


def _save_envs(path: Path, envs: BatchEnv, step: int) -> None:
    """The rollout envs mid-episode (bins, sequences, RNGs), so a resumed run continues exactly
    as an uninterrupted one. A plain pickle beside the weights_only checkpoint."""
    import pickle

    local = envs.to_local() if hasattr(envs, "to_local") else envs
    atomic_write(path, lambda f: pickle.dump({"step": step, "envs": local}, f))


def _load_envs(path: Path, step: int) -> BatchEnv | None:
    import pickle

    if not path.exists():
        return None
    try:
        with open(path, "rb") as f:
            d = pickle.load(f)
    except Exception:  # written by another version of bpp3d: start fresh episodes instead
        return None
    return d["envs"] if isinstance(d, dict) and d.get("step") == step else None


def _state(step, best, history) -> dict:
    return {"step": step, "best": best, "history": history, "torch_rng": torch.get_rng_state()}


def _writer(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))
