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
block is approximated by a Kronecker product [MG15 §3]

    F ≈ A ⊗ G,   A = E[ã ãᵀ],   G = E[Ds Dsᵀ],

``Ds`` the gradient of the *per-sample* negative log-likelihood w.r.t. the layer's pre-activation
output ``s``.  Normalisation (N the batch size, |T| the number of spatial positions — the
output pixels of a conv, or the product of a Linear input's middle dimensions; |T| = 1 for a
plain (N, in) Linear input):

    A = (1/N) Σ_n Σ_t ã_{n,t} ã_{n,t}ᵀ              (sum over positions, mean over the batch)
    G = (1/(N|T|)) Σ_n Σ_t Ds_{n,t} Ds_{n,t}ᵀ        (mean over batch and positions)

which is the KFC estimator Ω̂ ⊗ Γ̂ under its assumptions of independent activations and
derivatives, spatial homogeneity and spatially uncorrelated derivatives (IAD, SH, SUD) [GM16 §3]:
``ã_{n,t}`` are the rows of the expansion ⟦A⟧, the input patches as ``F.unfold`` gives them with
the layer's kernel size, stride, padding and dilation (channel-major, matching
``weight.view(out, -1)``; extracted with strided slices, which is faster on CPU).  A weight
gradient is ``Σ_{n,t} Ds_{n,t} ã_{n,t}ᵀ`` in this layout.

``fisher_stats()`` assumes the Fisher loss is a *batch mean* (as in ACKTR) and rescales the
recorded output gradients by N to get per-sample ``Ds``; pass ``batch_averaged=False`` for a
batch-summed loss.  Factors are exponential running averages with ``decay_k = min(stat_decay,
1 − 1/k)`` at the k-th statistics update [MG15 §5], so the first update sets them exactly; they
are kept in float64.  If a module runs several times in one forward, every call inside the
Fisher backward contributes (its own input paired with its own output gradient) and the counts
N, N|T| add up.

Damping (``damping`` = λ, the Tikhonov coefficient of the whole Fisher block):

* ``factored_damping=True`` (default) — factored Tikhonov [MG15 §6.3]:
  ``(A + π√λ I) ⊗ (G + (√λ/π) I)`` with ``π = sqrt((tr A / dim A) / (tr G / dim G))``
  (``pi_correction=True``, default) or π = 1.  The preconditioned gradient of a layer is then
  ``(G + √λ/π I)⁻¹ ∇W̃ (A + π√λ I)⁻¹``; the two damped inverses are formed at each refresh.
* ``factored_damping=False`` — exact Tikhonov on the Kronecker product, ``(A ⊗ G + λ I)⁻¹``
  (the alternative [MG15 §6.3] contrasts with the factored one), applied every step in the
  factors' eigenbasis ``A = Q_A diag(d_A) Q_Aᵀ``, ``G = Q_G diag(d_G) Q_Gᵀ``:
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
* Inversion (every ``Tf`` steps, float64, on symmetrised factors): ``inverse="eigh"``
  (default) — ``torch.linalg.eigh``, retried with growing jitter (``eigh_retries``), eigenvalues
  clamped ≥ ``eig_floor``; if it still fails, Cholesky inverses of the factored-damped factors
  (the layer uses factored damping until the next refresh); if that fails too, the plain
  gradient for the layer until the next refresh.  ``inverse="cholesky"`` (factored damping
  only) tries the Cholesky inverses first and eigh second: same result, ~6× cheaper for large
  factors (e.g. 1601², the flattened-conv → Linear layer of a 10×10 actor-critic).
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


def _patches_kc(module: nn.Conv2d, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """Input patches of a Conv2d as ``(N·|T|, kh·kw·C)``, kernel-offset-major: one strided slice
    of the zero-padded, channels-last input per kernel offset (the same numbers as
    ``F.unfold``, several times faster on CPU); returns (patches, N, |T|)."""
    if x.dim() == 3:
        x = x.unsqueeze(0)
    (kh, kw), (sh, sw), (dh, dw) = module.kernel_size, module.stride, module.dilation
    padding = module.padding
    if padding == "valid":
        pads = (0, 0, 0, 0)
    elif padding == "same":  # total d·(k−1) per dim, the odd extra at the bottom/right (PyTorch)
        th, tw = dh * (kh - 1), dw * (kw - 1)
        pads = (tw // 2, tw - tw // 2, th // 2, th - th // 2)
    else:
        pads = (padding[1], padding[1], padding[0], padding[0])
    xp = F.pad(x, pads).permute(0, 2, 3, 1)  # (N, Hp, Wp, C)
    n, hp, wp, c = xp.shape
    ho = (hp - dh * (kh - 1) - 1) // sh + 1
    wo = (wp - dw * (kw - 1) - 1) // sw + 1
    parts = [xp[:, i * dh: i * dh + sh * (ho - 1) + 1: sh, j * dw: j * dw + sw * (wo - 1) + 1: sw]
             for i in range(kh) for j in range(kw)]
    return torch.cat(parts, 3).reshape(n * ho * wo, kh * kw * c), n, ho * wo


def _kc_to_ck(module: nn.Conv2d) -> torch.Tensor:
    """Index mapping kernel-offset-major columns to the channel-major order of
    ``F.unfold`` / ``weight.view(out, -1)``."""
    k, c = module.kernel_size[0] * module.kernel_size[1], module.in_channels
    return torch.arange(k * c).reshape(k, c).T.reshape(-1)


def conv_patches(module: nn.Conv2d, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """Unfolded input patches of a Conv2d, ``(N·|T|, C·kh·kw)`` in ``F.unfold`` order (matching
    ``weight.view(out, -1)``) — the rows of KFC's expansion ⟦A⟧ [GM16]; returns
    (patches, N, |T|)."""
    a, n, t = _patches_kc(module, x)
    return a[:, _kc_to_ck(module).to(a.device)], n, t


class _Layer:
    """Book-keeping of one K-FAC layer: running factors, accumulators, inverse cache."""

    def __init__(self, name: str, module: nn.Module):
        self.name = name
        self.module = module
        self.conv = isinstance(module, nn.Conv2d)
        self.weight: torch.Tensor = module.weight
        b = module.bias
        self.bias: torch.Tensor | None = b if (b is not None and b.requires_grad) else None
        if self.conv:
            perm = _kc_to_ck(module)
            self.perm = perm if self.bias is None else torch.cat([perm, torch.tensor([len(perm)])])
        self.A: torch.Tensor | None = None  # float64 running factors
        self.G: torch.Tensor | None = None
        self.updates = 0
        self.inv: tuple | None = None  # ("eig", QA, dA, QG, dG) | ("inv", Ai, Gi) | ("sgd",)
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
            a, n, t = _patches_kc(m, x)
            if grad.dim() == 3:
                grad = grad.unsqueeze(0)
            g = grad.reshape(n, grad.shape[1], -1).transpose(1, 2).reshape(-1, grad.shape[1])
        else:
            n = x.shape[0] if x.dim() > 1 else 1
            a = x.reshape(-1, x.shape[-1])
            t = a.shape[0] // n
            g = grad.reshape(-1, grad.shape[-1])
        s = float(n) if batch_averaged else 1.0
        aa = (a.T @ a).to(torch.float64)
        if self.bias is not None:  # homogeneous coordinate: border [Σ a; Σ aᵀ, N|T|]
            col = a.sum(0).to(torch.float64)
            aa = torch.cat([torch.cat([aa, col[:, None]], 1),
                            torch.cat([col, col.new_tensor([float(a.shape[0])])])[None]], 0)
        if self.conv:  # reorder the (small) factor rather than the patches
            idx = self.perm.to(aa.device)
            aa = aa[idx][:, idx]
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

    Usage — an A2C update with the ACKTR Fisher [Wu17 §3.1]: the Fisher loss is the batch-mean
    negative log-likelihood of targets *sampled* from the model's own predictive distribution
    p(a, v | s) = π(a|s) · N(v; V(s), 1), so its gradients have the model Fisher as covariance::

        opt = KFACOptimizer(model)            # lr=0.25, momentum=0.9, kl_clip=1e-3, Tf=10, ...
        logits, values = model(states)
        dist = torch.distributions.Categorical(logits=logits)
        with torch.no_grad():
            a_s = dist.sample()                              # ã ~ π(·|s)
            v_s = values + torch.randn_like(values)          # ṽ ~ N(V(s), 1)
        fisher_loss = -dist.log_prob(a_s).mean() + 0.5 * (values - v_s).pow(2).mean()
        opt.zero_grad()
        with opt.fisher_stats():                  # the hooks record factors only in here
            fisher_loss.backward(retain_graph=True)
        adv = (returns - values).detach()
        loss = (-(adv * dist.log_prob(actions)).mean() + 0.5 * (returns - values).pow(2).mean()
                - 0.01 * dist.entropy().mean())
        opt.zero_grad()                           # drop the Fisher pass's gradients
        loss.backward()
        opt.step()

    (A separate forward pass for the Fisher loss works as well.)

    Statistics are recorded only when ``steps % Ts == 0``; inverses are refreshed when a layer
    has none yet or ``Tf`` steps after the last refresh.  Hyper-parameters live in
    ``param_groups[0]`` (an LR scheduler may change ``lr``; ``damping``, ``kl_clip``,
    ``momentum``, ``weight_decay`` are read every step).
    """

    def __init__(self, model: nn.Module, lr: float = 0.25, momentum: float = 0.9,
                 stat_decay: float = 0.99, damping: float = 1e-2, kl_clip: float | None = 1e-3,
                 weight_decay: float = 0.0, Ts: int = 1, Tf: int = 10,
                 pi_correction: bool = True, factored_damping: bool = True,
                 inverse: str = "eigh", eig_floor: float = 0.0, eigh_retries: int = 3):
        if lr <= 0 or damping <= 0 or not 0 <= stat_decay < 1 or not 0 <= momentum < 1:
            raise ValueError("need lr > 0, damping > 0, 0 ≤ stat_decay < 1, 0 ≤ momentum < 1")
        if Ts < 1 or Tf < 1:
            raise ValueError("Ts and Tf must be ≥ 1")
        if inverse not in ("eigh", "cholesky") or (inverse == "cholesky" and not factored_damping):
            raise ValueError("inverse is 'eigh' or 'cholesky' (the latter needs factored_damping)")
        defaults = dict(lr=lr, momentum=momentum, stat_decay=stat_decay, damping=damping,
                        kl_clip=kl_clip, weight_decay=weight_decay, Ts=Ts, Tf=Tf)
        super().__init__(list(model.parameters()), defaults)
        self.pi_correction = pi_correction
        self.factored_damping = factored_damping
        self.inverse = inverse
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
                              inversions=0, eigh_retries=0, inverse_fallbacks=0,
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
        """Counters: ``steps``; ``skipped_steps`` (= ``skipped_nonfinite_grad`` +
        ``skipped_nonfinite_update``); ``skipped_stats`` (dropped layer statistics updates) and
        ``stats_updates``; ``inversions`` (layer refreshes), ``eigh_retries`` (jittered
        retries), ``inverse_fallbacks`` (primary inverse failed, the other one used),
        ``sgd_fallbacks`` (both failed: plain gradient until the next refresh); ``no_stats``
        (layer-steps without statistics); ``clipped_steps`` (ν < 1) and ``last_nu``."""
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
            A = L.acc_A.div_(L.n_A)
            G = L.acc_G.div_(L.n_G)
            if not bool(torch.isfinite(A.sum() + G.sum())):  # a NaN/inf entry makes the sum so
                self._counters["skipped_stats"] += 1
                continue
            k = L.updates + 1
            decay = min(decay_max, 1.0 - 1.0 / k)
            if L.A is None or decay == 0.0:
                L.A, L.G = A, G
            else:
                L.A.lerp_(A, 1.0 - decay)
                L.G.lerp_(G, 1.0 - decay)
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
        """Refresh a layer's inverse: the primary method (``inverse``), then the other one,
        then the plain gradient (each failure counted)."""
        dt = L.weight.dtype
        A, G = _sym(L.A), _sym(L.G)
        pi = self._pi(A, G)
        sq = math.sqrt(damping)
        self._counters["inversions"] += 1

        def by_eigh():
            ea, eg = self._eigh(A), self._eigh(G)
            if ea is None or eg is None:
                return None
            (da, qa), (dg, qg) = ea, eg
            if not self.factored_damping:  # damping applied per step in the eigenbasis
                return ("eig", qa.to(dt), da.to(dt), qg.to(dt), dg.to(dt))
            ai = (qa / (da + pi * sq)) @ qa.T  # (A + π√λ I)⁻¹
            gi = (qg / (dg + sq / pi)) @ qg.T  # (G + √λ/π I)⁻¹
            return ("inv", _sym(ai).to(dt), _sym(gi).to(dt))

        def by_cholesky():
            ai, gi = self._chol_inv(A, pi * sq), self._chol_inv(G, sq / pi)
            return None if ai is None or gi is None else ("inv", ai.to(dt), gi.to(dt))

        methods = (by_eigh, by_cholesky) if self.inverse == "eigh" else (by_cholesky, by_eigh)
        for i, method in enumerate(methods):
            inv = method()
            if inv is not None:
                L.inv = inv
                return
            self._counters["inverse_fallbacks" if i == 0 else "sgd_fallbacks"] += 1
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
        if inv[0] == "inv":  # factored damping: (G + √λ/π)⁻¹ ∇W̃ (A + π√λ)⁻¹
            return inv[2] @ g @ inv[1]
        _, qa, da, qg, dg = inv  # exact damping: Q_G [(Q_Gᵀ ∇W̃ Q_A) / (d_G d_Aᵀ + λ)] Q_Aᵀ
        v = (qg.T @ g @ qa) / (dg[:, None] * da[None, :] + damping)
        return qg @ v @ qa.T

    # -- step ---------------------------------------------------------------------------------
    def _directions(self) -> tuple[dict[torch.Tensor, torch.Tensor], float]:
        """Per-parameter update directions before ν / momentum, and Σ⟨Δ, ∇⟩ over K-FAC layers."""
        group = self.param_groups[0]
        wd, damping = float(group["weight_decay"]), float(group["damping"])
        self._refresh()
        dirs: dict[torch.Tensor, torch.Tensor] = {}
        vgs: list[torch.Tensor] = []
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
                vgs.append((nat * g).sum().to(torch.float64))
            for p, d in L.split(nat):
                dirs[p] = d
        for p in self.fallback_params:
            if p.grad is not None:
                dirs[p] = p.grad + wd * p.detach() if wd else p.grad
        return dirs, float(torch.stack([v.cpu() for v in vgs]).sum()) if vgs else 0.0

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
        dirs, vgf = self._directions()
        nu = 1.0
        if kl_clip and vgf > 0:
            nu = min(1.0, math.sqrt(2.0 * float(kl_clip) / (lr * lr * vgf)))
        new_bufs = {}
        for p, d in dirs.items():
            d = d * nu if nu != 1.0 else d
            buf = self.state[p].get("momentum_buffer") if mom else None
            if not mom:
                new_bufs[p] = d
            else:  # clone: d may be p.grad itself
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
            else:
                L.A = L.G = None
                L.updates = 0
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
