"""K-FAC natural-gradient optimizer with the ACKTR trust region, for ``nn.Linear`` / ``nn.Conv2d``.

References
----------
[MG15] Martens & Grosse 2015, "Optimizing Neural Networks with Kronecker-factored Approximate
       Curvature" (ICML).
[GM16] Grosse & Martens 2016, "A Kronecker-factored approximate Fisher matrix for convolution
       layers" (ICML) — "KFC".
[Wu17] Wu, Mansimov, Liao, Grosse & Ba 2017, "Scalable trust-region method for deep
       reinforcement learning using Kronecker-factored approximation" (NeurIPS) — ACKTR.

Per layer with weight ``W`` (out × in; a Conv2d weight is viewed as out × (C·kh·kw)) and, when it
has a trainable bias, the homogeneous form ``W̃ = [W, b]`` with inputs ``ã = [a; 1]``, the Fisher
block is approximated by a Kronecker product [MG15 §3, eq. 1]

    F ≈ A ⊗ G,   A = E[ã ãᵀ],   G = E[Ds Dsᵀ],

``Ds`` the gradient of the *per-sample* negative log-likelihood w.r.t. the layer's pre-activation
output ``s``.  Normalisation (N the batch size, |T| the number of spatial positions — the
output pixels of a conv, or the product of a Linear input's middle dimensions; |T| = 1 for a
plain (N, in) Linear input):

    A = (1/N) Σ_n Σ_t ã_{n,t} ã_{n,t}ᵀ              (sum over positions, mean over the batch)
    G = (1/(N|T|)) Σ_n Σ_t Ds_{n,t} Ds_{n,t}ᵀ        (mean over batch and positions)

which is the KFC estimator Ω̂ ⊗ Γ̂ under the IAD, SH and SUD assumptions [GM16 §3.1–3.3,
eq. 17/20/22]: ``ã_{n,t}`` are the unfolded patches (``F.unfold`` with the layer's kernel size,
stride, padding and dilation; channel-major, matching ``weight.view(out, -1)``) of the "expansion
operator" ⟦A⟧.  ``fisher_stats()`` assumes the Fisher loss is a *batch mean* (ACKTR) and
rescales the recorded output gradients by N to get per-sample ``Ds``; pass
``batch_averaged=False`` for a batch-summed loss.  Factors are exponential running averages with
``decay_k = min(stat_decay, 1 − 1/k)`` at the k-th statistics update [MG15 §5], so the first
update sets them exactly; they are kept in float64.

Damping (``damping`` = λ, the Tikhonov coefficient of the whole Fisher block):

* ``factored_damping=True`` (default) — factored Tikhonov [MG15 §6.3, eq. 15]:
  ``(A + π√λ I) ⊗ (G + (√λ/π) I)`` with ``π = sqrt((tr A / dim A) / (tr G / dim G))``
  (``pi_correction=True``, default) or π = 1.  The preconditioned gradient of a layer is then
  ``(G + √λ/π I)⁻¹ ∇W̃ (A + π√λ I)⁻¹``.
* ``factored_damping=False`` — exact Tikhonov on the Kronecker product, ``(A ⊗ G + λ I)⁻¹``,
  applied in the factors' eigenbasis [Wu17 §3.1 / MG15 appendix B]:
  ``Q_G [(Q_Gᵀ ∇W̃ Q_A) / (d_G d_Aᵀ + λ)] Q_Aᵀ``.

Step [Wu17 §3.1]: with Δ the preconditioned gradients (weight decay added to the raw gradient
first), ``ν = min(1, sqrt(2·kl_clip / (lr² · Σ_layers ⟨Δ, ∇⟩)))``, so the approximate KL
``½ (lr ν)² ∇ᵀ F̂⁻¹ ∇`` is ≤ ``kl_clip``; then heavy-ball momentum on ``ν Δ``:
``buf ← momentum·buf + ν Δ`` (``buf = ν Δ`` at first), ``θ ← θ − lr·buf``.

Fallbacks (all counted in ``stats()``):

* Parameters outside a supported layer — norms, embeddings, grouped / non-zero-padded convs,
  weights shared between modules, a Linear/Conv whose weight is frozen (its bias), … — get plain
  SGD with momentum on the same lr; their direction ``∇ + wd·θ`` is scaled by the same ν, but
  does not enter ν (there is no curvature estimate for them).  So does a supported layer before
  it has Fisher statistics (``no_stats``; warns once).
* Inversion: symmetrised float64 ``eigh``; on failure retried with growing jitter, then a
  Cholesky inverse of the factored-damped factors (this layer uses factored damping until the
  next refresh), then the plain gradient for the layer until the next refresh.  Eigenvalues are
  clamped ≥ ``eig_floor``.
* Non-finite values: a statistics update whose batch factors are not finite is dropped (factors
  kept); a step whose gradients, preconditioned gradients, ν or momentum buffers are not finite
  is skipped (parameters and buffers untouched, the step counter does not advance).

Everything is plain tensor code (CPU or GPU), deterministic for a fixed seed.
"""

from __future__ import annotations

import contextlib
import math
import warnings
import weakref
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["KFACOptimizer"]


def _sym(m: torch.Tensor) -> torch.Tensor:
    return 0.5 * (m + m.T)


def conv_patches(module: nn.Conv2d, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """Unfolded input patches of a Conv2d, ``(N·|T|, C·kh·kw)``, with N and |T| [GM16 §3, ⟦A⟧]."""
    if x.dim() == 3:
        x = x.unsqueeze(0)
    padding = module.padding
    if isinstance(padding, str):
        if padding == "valid":
            padding = (0, 0)
        else:  # "same": total d·(k−1) per dim, the odd extra on the bottom/right (as PyTorch)
            pads = []
            for k, d in zip(reversed(module.kernel_size), reversed(module.dilation)):
                total = d * (k - 1)
                pads += [total // 2, total - total // 2]
            x = F.pad(x, pads)
            padding = (0, 0)
    cols = F.unfold(x, module.kernel_size, dilation=module.dilation, padding=padding,
                    stride=module.stride)  # (N, C·kh·kw, |T|)
    n, d, t = cols.shape
    return cols.transpose(1, 2).reshape(n * t, d), n, t


class _Layer:
    """Book-keeping of one K-FAC layer: running factors, accumulators, inverse cache."""

    def __init__(self, name: str, module: nn.Module):
        self.name = name
        self.module = module
        self.conv = isinstance(module, nn.Conv2d)
        self.weight: torch.Tensor = module.weight
        b = module.bias
        self.bias: torch.Tensor | None = b if (b is not None and b.requires_grad) else None
        self.A: torch.Tensor | None = None  # float64 running factors
        self.G: torch.Tensor | None = None
        self.updates = 0
        self.inv: tuple | None = None  # ("eig", QA, dA, QG, dG, pi) | ("inv", Ai, Gi) | ("sgd",)
        self.inv_step = -1
        self.stale = False
        self.handle = None
        self._reset_acc()

    def _reset_acc(self) -> None:
        self.acc_A = self.acc_G = None
        self.n_A = self.n_G = 0

    def accumulate(self, x: torch.Tensor, grad: torch.Tensor, batch_averaged: bool) -> None:
        m = self.module
        if self.conv:
            a, n, t = conv_patches(m, x)
            if grad.dim() == 3:
                grad = grad.unsqueeze(0)
            g = grad.reshape(n, grad.shape[1], -1).transpose(1, 2).reshape(-1, grad.shape[1])
        else:
            n = x.shape[0] if x.dim() > 1 else 1
            a = x.reshape(-1, x.shape[-1])
            t = a.shape[0] // n
            g = grad.reshape(-1, grad.shape[-1])
        if self.bias is not None:
            a = torch.cat([a, a.new_ones(a.shape[0], 1)], 1)
        s = float(n) if batch_averaged else 1.0
        aa = (a.T @ a).to(torch.float64)
        gg = (g.T @ g).to(torch.float64) * (s * s)
        self.acc_A = aa if self.acc_A is None else self.acc_A + aa
        self.acc_G = gg if self.acc_G is None else self.acc_G + gg
        self.n_A += n
        self.n_G += n * t

    def grad_matrix(self, weight_decay: float) -> torch.Tensor | None:
        w = self.weight
        if w.grad is None:
            return None
        g = w.grad.reshape(w.shape[0], -1)
        if weight_decay:
            g = g + weight_decay * w.detach().reshape(w.shape[0], -1)
        if self.bias is not None:
            gb = self.bias.grad if self.bias.grad is not None else torch.zeros_like(self.bias)
            if weight_decay:
                gb = gb + weight_decay * self.bias.detach()
            g = torch.cat([g, gb.reshape(-1, 1)], 1)
        return g

    def split(self, m: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        w = self.weight
        if self.bias is None:
            return [(w, m.reshape(w.shape))]
        return [(w, m[:, :-1].reshape(w.shape)), (self.bias, m[:, -1].reshape(self.bias.shape))]


class KFACOptimizer(torch.optim.Optimizer):
    """K-FAC / ACKTR optimizer [MG15, GM16, Wu17]; see the module docstring for conventions.

    Usage (ACKTR, [Wu17 §3.1]): a Fisher pass on a loss built from targets *sampled* from the
    model's own predictive distribution, then the ordinary update::

        opt = KFACOptimizer(model)                   # lr=0.25, momentum=0.9, kl_clip=1e-3, ...
        out = model(x)
        opt.zero_grad()
        with opt.fisher_stats():                     # hooks record factors only in here
            fisher_loss.backward(retain_graph=True)  # e.g. −log π(ã|s), ã ~ π(·|s)
        opt.zero_grad()
        loss.backward()
        opt.step()

    Statistics are recorded only when ``steps % Ts == 0``; inverses are refreshed when a layer
    has none yet or ``Tf`` steps after the last refresh.  Hyper-parameters live in
    ``param_groups[0]`` (an LR scheduler may change ``lr``; ``damping``, ``kl_clip``,
    ``momentum``, ``weight_decay`` are read every step).
    """

    def __init__(self, model: nn.Module, lr: float = 0.25, momentum: float = 0.9,
                 stat_decay: float = 0.99, damping: float = 1e-2, kl_clip: float | None = 1e-3,
                 weight_decay: float = 0.0, Ts: int = 1, Tf: int = 10,
                 pi_correction: bool = True, factored_damping: bool = True,
                 eig_floor: float = 0.0, eigh_retries: int = 3):
        if lr <= 0 or damping <= 0 or not 0 <= stat_decay < 1 or not 0 <= momentum < 1:
            raise ValueError("need lr > 0, damping > 0, 0 ≤ stat_decay < 1, 0 ≤ momentum < 1")
        if Ts < 1 or Tf < 1:
            raise ValueError("Ts and Tf must be ≥ 1")
        defaults = dict(lr=lr, momentum=momentum, stat_decay=stat_decay, damping=damping,
                        kl_clip=kl_clip, weight_decay=weight_decay, Ts=Ts, Tf=Tf)
        super().__init__(list(model.parameters()), defaults)
        self.pi_correction = pi_correction
        self.factored_damping = factored_damping
        self.eig_floor = eig_floor
        self.eigh_retries = eigh_retries

        # supported layers: Linear / Conv2d(groups=1, zeros padding) with a trainable weight
        # that no other module shares
        owners: dict[int, int] = {}
        for _, m in model.named_modules():
            for p in m.parameters(recurse=False):
                owners[id(p)] = owners.get(id(p), 0) + 1
        self._layers: list[_Layer] = []
        ref = weakref.ref(self)
        for name, m in model.named_modules():
            ok = isinstance(m, nn.Linear) or (
                isinstance(m, nn.Conv2d) and m.groups == 1 and m.padding_mode == "zeros")
            if not ok or isinstance(m.weight, nn.parameter.UninitializedParameter):
                continue
            if not m.weight.requires_grad or owners[id(m.weight)] > 1 or (
                    m.bias is not None and owners[id(m.bias)] > 1):
                continue
            layer = _Layer(name, m)
            layer.handle = m.register_forward_hook(_make_forward_hook(ref, layer))
            self._layers.append(layer)
        kfac_ids = {id(p) for L in self._layers for p in (L.weight, L.bias) if p is not None}
        self.fallback_params = [p for p in self.param_groups[0]["params"]
                                if id(p) not in kfac_ids]
        self.steps = 0
        self._collecting = False
        self._batch_averaged = True
        self._warned = False
        self._counters = dict(skipped_steps=0, skipped_nonfinite_grad=0,
                              skipped_nonfinite_update=0, skipped_stats=0, stats_updates=0,
                              inversions=0, eigh_retries=0, cholesky_fallbacks=0,
                              sgd_fallbacks=0, no_stats=0, clipped_steps=0)
        self._last_nu = 1.0

    # -- introspection ----------------------------------------------------------------------
    @property
    def kfac_modules(self) -> list[str]:
        """Names of the modules preconditioned with K-FAC."""
        return [L.name for L in self._layers]

    def factors(self) -> dict[str, tuple[torch.Tensor | None, torch.Tensor | None]]:
        """Running factors ``{module name: (A, G)}`` (float64; None before any statistics)."""
        return {L.name: (L.A, L.G) for L in self._layers}

    def stats(self) -> dict:
        """Counters: steps, skipped steps (by reason), dropped statistics updates, inversions,
        eigh retries, Cholesky / plain-gradient fallbacks, layer-steps without statistics,
        clipped steps, and the last trust-region scale ``last_nu``."""
        return dict(steps=self.steps, last_nu=self._last_nu, **self._counters)

    def remove_hooks(self) -> None:
        for L in self._layers:
            if L.handle is not None:
                L.handle.remove()
                L.handle = None

    # -- statistics ---------------------------------------------------------------------------
    @contextlib.contextmanager
    def fisher_stats(self, batch_averaged: bool = True) -> Iterator[None]:
        """Record Kronecker factors from the backward passes run inside the block.

        Use it around the backward of the *sampled* Fisher loss (a batch mean unless
        ``batch_averaged=False``).  Recording happens only when ``steps % Ts == 0``.  The batch
        factors are folded into the running averages on exit; a layer's update is dropped if its
        batch factors are not finite, and all of them if the block raises.
        """
        self._collecting = self.steps % int(self.param_groups[0]["Ts"]) == 0
        self._batch_averaged = batch_averaged
        ok = False
        try:
            yield
            ok = True
        finally:
            self._collecting = False
            if ok:
                self._fold_stats()
            for L in self._layers:
                L._reset_acc()

    def _fold_stats(self) -> None:
        decay_max = float(self.param_groups[0]["stat_decay"])
        for L in self._layers:
            if L.acc_A is None:
                continue
            A = L.acc_A / L.n_A
            G = L.acc_G / L.n_G
            if not (torch.isfinite(A).all() and torch.isfinite(G).all()):
                self._counters["skipped_stats"] += 1
                continue
            k = L.updates + 1
            decay = min(decay_max, 1.0 - 1.0 / k)
            if L.A is None or decay == 0.0:
                L.A, L.G = A, G
            else:
                L.A = L.A.mul_(decay).add_(A, alpha=1 - decay)
                L.G = L.G.mul_(decay).add_(G, alpha=1 - decay)
            L.updates = k
            self._counters["stats_updates"] += 1

    # -- inversion ----------------------------------------------------------------------------
    def _eigh(self, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Eigendecomposition of a symmetric PSD float64 matrix, retried with growing jitter."""
        if not torch.isfinite(m).all():
            return None
        n = m.shape[0]
        scale = max(float(m.diagonal().abs().mean()), 1e-30)
        eye = torch.eye(n, dtype=m.dtype, device=m.device)
        for attempt in range(self.eigh_retries + 1):
            jitter = 0.0 if attempt == 0 else scale * 10.0 ** (2 * attempt - 10)
            try:
                d, q = torch.linalg.eigh(m + jitter * eye if jitter else m)
            except RuntimeError:  # torch.linalg.LinAlgError is a RuntimeError
                d = None
            if d is not None and torch.isfinite(d).all() and torch.isfinite(q).all():
                return (d - jitter).clamp_min(self.eig_floor), q
            self._counters["eigh_retries"] += 1
        return None

    def _chol_inv(self, m: torch.Tensor, shift: float) -> torch.Tensor | None:
        """(m + shift·I)⁻¹ by Cholesky, with growing extra jitter on failure."""
        if not torch.isfinite(m).all():
            return None
        eye = torch.eye(m.shape[0], dtype=m.dtype, device=m.device)
        for attempt in range(self.eigh_retries + 1):
            s = shift * (10.0 ** attempt)
            L, info = torch.linalg.cholesky_ex(m + s * eye)
            if int(info) == 0:
                inv = torch.cholesky_inverse(L)
                if torch.isfinite(inv).all():
                    return _sym(inv)
        return None

    def _pi(self, A: torch.Tensor, G: torch.Tensor) -> float:
        if not self.pi_correction:
            return 1.0
        ta = float(A.diagonal().sum()) / A.shape[0]
        tg = float(G.diagonal().sum()) / G.shape[0]
        if not (ta > 1e-30 and tg > 1e-30 and math.isfinite(ta) and math.isfinite(tg)):
            return 1.0
        return math.sqrt(ta / tg)

    def _invert(self, L: _Layer, damping: float) -> None:
        dt = L.weight.dtype
        A, G = _sym(L.A), _sym(L.G)
        pi = self._pi(A, G)
        self._counters["inversions"] += 1
        ea, eg = self._eigh(A), self._eigh(G)
        if ea is not None and eg is not None:
            L.inv = ("eig", ea[1].to(dt), ea[0].to(dt), eg[1].to(dt), eg[0].to(dt), pi)
            return
        self._counters["cholesky_fallbacks"] += 1
        sq = math.sqrt(damping)
        ai, gi = self._chol_inv(A, pi * sq), self._chol_inv(G, sq / pi)
        if ai is not None and gi is not None:
            L.inv = ("inv", ai.to(dt), gi.to(dt))
        else:
            self._counters["sgd_fallbacks"] += 1
            L.inv = ("sgd",)

    def _refresh(self) -> None:
        g = self.param_groups[0]
        for L in self._layers:
            if L.A is None:
                continue
            if L.inv is None or L.stale or self.steps - L.inv_step >= int(g["Tf"]):
                self._invert(L, float(g["damping"]))
                L.inv_step = self.steps
                L.stale = False

    def _precondition(self, L: _Layer, g: torch.Tensor, damping: float) -> torch.Tensor | None:
        inv = L.inv
        if inv is None or inv[0] == "sgd":
            return None
        if inv[0] == "inv":
            return inv[2] @ g @ inv[1]
        _, qa, da, qg, dg, pi = inv
        v = qg.T @ g @ qa
        if self.factored_damping:
            sq = math.sqrt(damping)
            v = v / ((dg + sq / pi)[:, None] * (da + pi * sq)[None, :])
        else:
            v = v / (dg[:, None] * da[None, :] + damping)
        return qg @ v @ qa.T

    # -- step ---------------------------------------------------------------------------------
    def _directions(self) -> tuple[dict[torch.Tensor, torch.Tensor], torch.Tensor]:
        """Per-parameter update directions before ν / momentum, and Σ⟨Δ, ∇⟩ over K-FAC layers."""
        group = self.param_groups[0]
        wd, damping = float(group["weight_decay"]), float(group["damping"])
        self._refresh()
        dirs: dict[torch.Tensor, torch.Tensor] = {}
        vg = torch.zeros((), dtype=torch.float64)
        for L in self._layers:
            g = L.grad_matrix(wd)
            if g is None:
                continue
            if L.A is None:
                self._counters["no_stats"] += 1
                if not self._warned:
                    warnings.warn("KFACOptimizer: a layer has no Fisher statistics yet (use "
                                  "`with opt.fisher_stats(): fisher_loss.backward()`); "
                                  "plain SGD for it", RuntimeWarning, stacklevel=3)
                    self._warned = True
            nat = self._precondition(L, g, damping)
            if nat is None:
                nat = g
            else:
                vg = vg + (nat * g).sum().to(torch.float64).cpu()
            for p, d in L.split(nat):
                dirs[p] = d
        for p in self.fallback_params:
            if p.grad is not None:
                dirs[p] = p.grad + wd * p.detach() if wd else p.grad
        return dirs, vg

    @torch.no_grad()
    def preconditioned_grads(self) -> dict[torch.Tensor, torch.Tensor]:
        """The directions Δ that ``step`` would use (before ν, momentum and lr), keyed by
        parameter; K-FAC layers get ``F̂⁻¹(∇ + wd·θ)``, other parameters ``∇ + wd·θ``."""
        return self._directions()[0]

    def _skip(self, reason: str) -> None:
        self._counters["skipped_steps"] += 1
        self._counters[reason] += 1

    @torch.no_grad()
    def step(self, closure=None):
        """One ACKTR step [Wu17 §3.1]; skipped (and counted) on non-finite values."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        group = self.param_groups[0]
        lr, mom, kl_clip = float(group["lr"]), float(group["momentum"]), group["kl_clip"]
        params = [p for p in group["params"] if p.grad is not None]
        if not params:
            return loss
        if not bool(torch.stack([torch.isfinite(p.grad).all() for p in params]).all()):
            self._skip("skipped_nonfinite_grad")
            return loss
        dirs, vg = self._directions()
        nu = 1.0
        vgf = float(vg)
        if kl_clip and vgf > 0:
            nu = min(1.0, math.sqrt(2.0 * float(kl_clip) / (lr * lr * vgf)))
        new_bufs = {}
        for p, d in dirs.items():
            d = d * nu if nu != 1.0 else d
            buf = self.state[p].get("momentum_buffer") if mom else None
            new_bufs[p] = d.clone() if buf is None else buf * mom + d
        finite = math.isfinite(nu) and math.isfinite(vgf) and bool(
            torch.stack([torch.isfinite(b).all() for b in new_bufs.values()]).all())
        if not finite:
            for L in self._layers:
                L.stale = True  # re-invert next step
            self._skip("skipped_nonfinite_update")
            return loss
        for p, b in new_bufs.items():
            p.add_(b, alpha=-lr)
            if mom:
                self.state[p]["momentum_buffer"] = b
        self._last_nu = nu
        if nu < 1.0:
            self._counters["clipped_steps"] += 1
        self.steps += 1
        return loss

    # -- persistence ----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        sd = super().state_dict()
        sd["kfac"] = {"steps": self.steps, "counters": dict(self._counters),
                      "layers": {L.name: {"A": L.A, "G": L.G, "updates": L.updates,
                                          "inv_step": L.inv_step}
                                 for L in self._layers if L.A is not None}}
        return sd

    def load_state_dict(self, state_dict: dict) -> None:
        state_dict = dict(state_dict)
        kf = state_dict.pop("kfac", None)
        super().load_state_dict(state_dict)
        if kf is None:
            return
        self.steps = int(kf["steps"])
        self._counters.update(kf["counters"])
        for L in self._layers:
            rec = kf["layers"].get(L.name)
            if rec is not None:
                dev = L.weight.device
                L.A = rec["A"].to(device=dev, dtype=torch.float64).clone()
                L.G = rec["G"].to(device=dev, dtype=torch.float64).clone()
                L.updates = int(rec["updates"])
            L.inv, L.inv_step, L.stale = None, -1, False
            if rec is not None and int(rec["inv_step"]) >= 0:
                # re-invert now: a checkpoint taken after ``step()`` holds the factors the last
                # refresh used, so the Tf schedule and the next steps are reproduced exactly
                self._invert(L, float(self.param_groups[0]["damping"]))
                self._counters["inversions"] -= 1
                L.inv_step = int(rec["inv_step"])


def _make_forward_hook(ref, layer: _Layer):
    """Forward hook: when the output needs grad, attach a tensor hook to it that, during a
    backward inside ``fisher_stats()``, records the factors from this call's input and the
    gradient w.r.t. this output.  (A tensor hook pairs each call's input with its own output
    gradient, and sees the gradient of the pre-activation even when an in-place activation such
    as ``ReLU(inplace=True)`` follows, where full backward hooks fail.)"""

    def forward_hook(module, inputs, output):
        if not (torch.is_grad_enabled() and isinstance(output, torch.Tensor)
                and output.requires_grad):
            return
        x = inputs[0].detach()

        def tensor_hook(grad):
            opt = ref()
            if opt is not None and opt._collecting:
                with torch.no_grad():
                    layer.accumulate(x, grad.detach(), opt._batch_averaged)

        output.register_hook(tensor_hook)

    return forward_hook
