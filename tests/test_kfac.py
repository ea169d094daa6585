"""K-FAC / ACKTR optimizer: exact natural gradient on a linear-Gaussian layer, KFC conv factors
against brute force, descent, the KL trust region, robustness, determinism, persistence."""

from __future__ import annotations

import io
import math

import pytest

torch = pytest.importorskip("torch")
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from bpp3d.agents.kfac import KFACOptimizer, conv_patches  # noqa: E402

DT = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny problems: one intra-op thread is faster and immune to oversubscription."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _flat(lin: nn.Linear, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """Row-major vec of the homogeneous matrix [W, b]."""
    m = w.reshape(lin.out_features, -1)
    if b is not None:
        m = torch.cat([m, b.reshape(-1, 1)], 1)
    return m.reshape(-1)


def _gaussian_design(seed=0, n_x=7, d_in=3, d_out=2):
    """A linear layer and inputs, each input replicated with output noise ε ∈ {±√d e_k}: the
    sampled output Fisher E[ε εᵀ] is exactly I, so A ⊗ G is the exact Fisher of the
    linear-Gaussian model p(y|x) = N(Wx + b, I) on these inputs."""
    g = torch.Generator().manual_seed(seed)
    lin = nn.Linear(d_in, d_out).to(DT)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(d_out, d_in, generator=g, dtype=DT))
        lin.bias.copy_(torch.randn(d_out, generator=g, dtype=DT))
    x0 = torch.randn(n_x, d_in, generator=g, dtype=DT) + 0.5
    eps = torch.cat([torch.eye(d_out, dtype=DT), -torch.eye(d_out, dtype=DT)]) * math.sqrt(d_out)
    x = x0.repeat_interleave(len(eps), 0)
    e = eps.repeat(n_x, 1)
    y = torch.randn(len(x), d_out, generator=g, dtype=DT)  # regression targets
    return lin, x, e, y


def _fisher_pass(opt, out, e):
    """Batch-mean NLL of the sampled targets ỹ = out + ε under N(out, I)."""
    y_s = out.detach() + e
    fisher = 0.5 * (out - y_s).pow(2).sum(1).mean()
    opt.zero_grad()
    with opt.fisher_stats():
        fisher.backward(retain_graph=True)


def _explicit_fisher(lin, x, e):
    """(1/N) Σ_n vec ∇ℓ_n vec ∇ℓ_nᵀ from per-sample autograd gradients."""
    rows = []
    for xn, en in zip(x, e):
        lin.zero_grad()
        out = lin(xn[None])
        (0.5 * (out - (out.detach() + en)).pow(2).sum()).backward()
        rows.append(_flat(lin, lin.weight.grad, lin.bias.grad))
    J = torch.stack(rows)
    lin.zero_grad()
    return J.T @ J / len(x)


@pytest.mark.parametrize("mode", ["exact", "factored_pi", "factored", "cholesky"])
def test_linear_gaussian_natural_gradient_is_exact(mode):
    lin, x, e, y = _gaussian_design()
    lam = 1e-2
    opt = KFACOptimizer(lin, damping=lam, momentum=0.0, kl_clip=None, lr=0.1,
                        factored_damping=mode != "exact", pi_correction=mode != "factored",
                        inverse="cholesky" if mode == "cholesky" else "eigh")
    Fx = _explicit_fisher(lin, x, e)
    xt = torch.cat([x, torch.ones(len(x), 1, dtype=DT)], 1)
    A = xt.T @ xt / len(x)
    G = torch.eye(2, dtype=DT)
    assert torch.allclose(Fx, torch.kron(G, A), atol=1e-12)  # Kronecker factorisation is exact

    out = lin(x)
    _fisher_pass(opt, out, e)
    fA, fG = opt.factors()[""]
    assert torch.allclose(fA, A, atol=1e-12) and torch.allclose(fG, G, atol=1e-12)
    opt.zero_grad()
    (0.5 * (out - y).pow(2).sum(1).mean()).backward()
    grad = _flat(lin, lin.weight.grad, lin.bias.grad)
    d = opt.preconditioned_grads()
    nat = _flat(lin, d[lin.weight], d[lin.bias])

    I4, I2 = torch.eye(4, dtype=DT), torch.eye(2, dtype=DT)
    if mode == "exact":  # (A ⊗ G + λI)⁻¹ ∇ against the explicit Fisher
        want = torch.linalg.solve(Fx + lam * torch.eye(8, dtype=DT), grad)
    else:  # factored Tikhonov (A + π√λ) ⊗ (G + √λ/π) [MG15 §6.3]
        pi = math.sqrt((A.trace() / 4) / (G.trace() / 2)) if mode != "factored" else 1.0
        Ad, Gd = A + pi * math.sqrt(lam) * I4, G + math.sqrt(lam) / pi * I2
        want = torch.linalg.solve(torch.kron(Gd, Ad), grad)
        gm = grad.reshape(2, 4)
        assert torch.allclose(want, (torch.linalg.inv(Gd) @ gm @ torch.linalg.inv(Ad)).reshape(-1),
                              atol=1e-10)
    assert torch.allclose(nat, want, atol=1e-5, rtol=0)
    assert (nat - want).abs().max() < 1e-9  # float64 model: far tighter than required

    before = _flat(lin, lin.weight.detach(), lin.bias.detach()).clone()
    opt.step()
    after = _flat(lin, lin.weight.detach(), lin.bias.detach())
    assert torch.allclose(after - before, -0.1 * want, atol=1e-9)


def _brute_conv_A(conv: nn.Conv2d, x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Σ_n Σ_t ã ãᵀ / N with patches read out index by index (zero padding)."""
    N, C, H, W = x.shape
    (kh, kw), (sh, sw) = conv.kernel_size, conv.stride
    (ph, pw), (dh, dw) = conv.padding, conv.dilation
    xp = torch.zeros(N, C, H + 2 * ph, W + 2 * pw, dtype=x.dtype)
    xp[:, :, ph:ph + H, pw:pw + W] = x
    Ho = (H + 2 * ph - dh * (kh - 1) - 1) // sh + 1
    Wo = (W + 2 * pw - dw * (kw - 1) - 1) // sw + 1
    D = C * kh * kw + (conv.bias is not None)
    A = torch.zeros(D, D, dtype=x.dtype)
    for n in range(N):
        for i in range(Ho):
            for j in range(Wo):
                p = [xp[n, c, i * sh + a * dh, j * sw + b * dw]
                     for c in range(C) for a in range(kh) for b in range(kw)]
                if conv.bias is not None:
                    p.append(torch.tensor(1.0, dtype=x.dtype))
                v = torch.stack(p)
                A += torch.outer(v, v)
    return A / N, Ho * Wo


def test_conv_factors_match_brute_force():
    torch.manual_seed(0)
    conv = nn.Conv2d(2, 3, (3, 2), stride=(2, 1), padding=(1, 1), dilation=(1, 2)).to(DT)
    opt = KFACOptimizer(conv)
    x = torch.randn(2, 2, 6, 7, dtype=DT)
    out = conv(x)
    R = torch.randn_like(out)
    N = x.shape[0]
    with opt.fisher_stats():  # batch-mean loss: per-sample output gradients are R
        ((out * R).sum() / N).backward()
    A, G = opt.factors()[""]
    A_bf, T = _brute_conv_A(conv, x)
    assert T == out.shape[2] * out.shape[3]
    Ds = R.permute(0, 2, 3, 1).reshape(-1, 3)
    G_bf = Ds.T @ Ds / (N * T)  # KFC Γ̂: mean over batch and positions
    assert torch.allclose(A, A_bf, atol=1e-12)
    assert torch.allclose(G, G_bf, atol=1e-12)


@pytest.mark.filterwarnings("ignore:Using padding='same'")
@pytest.mark.parametrize("kw", [dict(padding="same", kernel_size=4, bias=False),
                                dict(padding="valid", kernel_size=3, stride=2),
                                dict(padding=2, kernel_size=3, dilation=2),
                                dict(padding=(1, 0), kernel_size=(2, 3), stride=(1, 2))])
def test_conv_patches_match_unfold_and_reconstruct_weight_gradient(kw):
    """Patches equal ``F.unfold``'s, and ∇W = Σ_{n,t} ∂ℓ/∂s_{n,t} a_{n,t}ᵀ [GM16]."""
    torch.manual_seed(1)
    conv = nn.Conv2d(3, 4, **kw).to(DT)
    x = torch.randn(2, 3, 7, 6, dtype=DT)
    out = conv(x)
    R = torch.randn_like(out)
    (out * R).sum().backward()
    a, n, t = conv_patches(conv, x)
    if kw["padding"] == "same":  # kernel 4: total padding 3, the extra one bottom/right
        ref = F.unfold(F.pad(x, (1, 2, 1, 2)), 4)
    else:
        ref = F.unfold(x, conv.kernel_size, dilation=conv.dilation,
                       padding=0 if kw["padding"] == "valid" else conv.padding, stride=conv.stride)
    assert torch.equal(a, ref.transpose(1, 2).reshape(-1, ref.shape[1]))
    g = R.permute(0, 2, 3, 1).reshape(-1, 4)
    assert n == 2 and t == out.shape[2] * out.shape[3]
    assert torch.allclose((g.T @ a).reshape(conv.weight.shape), conv.weight.grad, atol=1e-10)


@pytest.mark.parametrize("batch_averaged", [True, False])
def test_linear_over_positions_normalisation(batch_averaged):
    """Linear on (N, T, in): A = Σ_t ã ãᵀ / N, G = Σ_{n,t} Ds Dsᵀ / (N T), as for a conv."""
    torch.manual_seed(4)
    lin = nn.Linear(5, 2).to(DT)
    opt = KFACOptimizer(lin)
    N, T = 4, 3
    x = torch.randn(N, T, 5, dtype=DT)
    out = lin(x)
    R = torch.randn_like(out)  # per-sample output gradients
    with opt.fisher_stats(batch_averaged=batch_averaged):
        ((out * R).sum() / (N if batch_averaged else 1)).backward()
    A, G = opt.factors()[""]
    xt = torch.cat([x, torch.ones(N, T, 1, dtype=DT)], 2).reshape(-1, 6)
    assert torch.allclose(A, xt.T @ xt / N, atol=1e-12)
    Ds = R.reshape(-1, 2)
    assert torch.allclose(G, Ds.T @ Ds / (N * T), atol=1e-12)


def test_inplace_activation_gives_same_factors():
    def run(inplace):
        torch.manual_seed(2)
        m = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), nn.ReLU(inplace=inplace), nn.Flatten(),
                          nn.Linear(4 * 25, 3))
        opt = KFACOptimizer(m)
        out = m(torch.randn(6, 2, 5, 5))
        with opt.fisher_stats():
            F.cross_entropy(out, torch.randint(0, 3, (6,))).backward()
        return opt.factors()

    f1, f2 = run(False), run(True)
    for k in f1:
        assert torch.equal(f1[k][0], f2[k][0]) and torch.equal(f1[k][1], f2[k][1])


# -- optimisation ------------------------------------------------------------------------------

def _classification_data(seed=0, n=256, d=8, k=4):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g)
    teacher = torch.randn(d, k, generator=g) * 2
    y = (torch.tanh(x) @ teacher + 0.3 * torch.randn(n, k, generator=g)).argmax(1)
    return x, y


def _mlp(seed, d=8, h=32, k=4):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(d, h), nn.Tanh(), nn.Linear(h, h), nn.Tanh(), nn.Linear(h, k))


def _train_kfac(model, x, y, steps, seed=0, **kw):
    opt = KFACOptimizer(model, **kw)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        logits = model(x)
        with torch.no_grad():  # labels sampled from the model's predictive distribution
            y_s = torch.multinomial(torch.softmax(logits, 1), 1, generator=gen).squeeze(1)
        opt.zero_grad()
        with opt.fisher_stats():
            F.cross_entropy(logits, y_s).backward(retain_graph=True)
        opt.zero_grad()
        F.cross_entropy(logits, y).backward()
        opt.step()
    with torch.no_grad():
        return F.cross_entropy(model(x), y).item(), opt


def test_one_kfac_step_solves_linear_least_squares():
    """Linear-Gaussian: the Fisher is the Gauss-Newton matrix, so with lr = 1 and tiny damping
    one natural-gradient step lands on the least-squares solution."""
    torch.manual_seed(0)
    x = torch.randn(128, 5, dtype=DT)
    y = x @ torch.randn(5, 2, dtype=DT) + 0.1 * torch.randn(128, 2, dtype=DT)
    lin = nn.Linear(5, 2).to(DT)
    opt = KFACOptimizer(lin, lr=1.0, momentum=0.0, kl_clip=None, damping=1e-14)
    e = math.sqrt(2) * torch.eye(2, dtype=DT).repeat(64, 1)  # E[ε εᵀ] = I exactly
    out = lin(x)
    _fisher_pass(opt, out, e)
    opt.zero_grad()
    (0.5 * (out - y).pow(2).sum(1).mean()).backward()
    opt.step()
    sol = torch.linalg.lstsq(torch.cat([x, torch.ones(128, 1, dtype=DT)], 1), y).solution
    assert torch.allclose(lin.weight.detach(), sol[:5].T, atol=1e-6)
    assert torch.allclose(lin.bias.detach(), sol[5], atol=1e-6)


def test_kfac_lowers_regression_loss():
    torch.manual_seed(0)
    x = torch.randn(128, 5)
    y = x @ torch.randn(5, 2) + 0.1 * torch.randn(128, 2)
    torch.manual_seed(1)
    model = nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 2))
    opt = KFACOptimizer(model, lr=0.5, momentum=0.0, kl_clip=1e-2)

    def loss_fn():
        return 0.5 * (model(x) - y).pow(2).sum(1).mean()

    start = loss_fn().item()
    for _ in range(20):
        out = model(x)
        _fisher_pass(opt, out, torch.randn_like(out))  # ỹ ~ N(f(x), I)
        opt.zero_grad()
        (0.5 * (out - y).pow(2).sum(1).mean()).backward()
        opt.step()
    assert loss_fn().item() < 0.1 * start
    assert opt.stats()["skipped_steps"] == 0


def test_kfac_beats_sgd_on_mlp_classification():
    x, y = _classification_data()
    steps = 30
    with torch.no_grad():
        start = F.cross_entropy(_mlp(0)(x), y).item()
    kfac_loss, opt = _train_kfac(_mlp(0), x, y, steps)  # ACKTR defaults
    sgd_model = _mlp(0)
    sgd = torch.optim.SGD(sgd_model.parameters(), lr=0.25, momentum=0.9)
    for _ in range(steps):
        sgd.zero_grad()
        F.cross_entropy(sgd_model(x), y).backward()
        sgd.step()
    with torch.no_grad():
        sgd_loss = F.cross_entropy(sgd_model(x), y).item()
    assert kfac_loss < 0.1 * start
    assert kfac_loss < 0.5 * sgd_loss  # ~0.004 vs ~0.1 (robust over seeds 0-5)
    assert opt.stats()["inversions"] == 3 * 3  # Tf = 10: steps 0, 10, 20, three layers


# -- trust region --------------------------------------------------------------------------------

def _one_step_setup(lr, kl_clip, momentum=0.0, seed=3, dtype=torch.float32):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 6), nn.Tanh(), nn.Linear(6, 3)).to(dtype)
    opt = KFACOptimizer(model, lr=lr, kl_clip=kl_clip, momentum=momentum)
    x, y = torch.randn(32, 4, dtype=dtype), torch.randint(0, 3, (32,))
    logits = model(x)
    y_s = torch.multinomial(torch.softmax(logits.detach(), 1), 1).squeeze(1)
    with opt.fisher_stats():
        F.cross_entropy(logits, y_s).backward(retain_graph=True)
    opt.zero_grad()
    F.cross_entropy(logits, y).backward()
    return model, opt


@pytest.mark.parametrize("lr", [1e3, 1e-3])
def test_kl_clip_bounds_the_step(lr):
    kl_clip = 1e-3
    model, opt = _one_step_setup(lr, kl_clip, dtype=DT)
    params = list(model.parameters())
    d = opt.preconditioned_grads()
    vg = sum((d[p].double() * p.grad.double()).sum() for p in params).item()
    before = [p.detach().clone() for p in params]
    opt.step()
    delta = [p.detach() - b for p, b in zip(params, before)]
    nu = min(1.0, math.sqrt(2 * kl_clip / (lr**2 * vg)))
    assert opt.stats()["last_nu"] == pytest.approx(nu, rel=1e-12)
    for dl, p in zip(delta, params):
        assert torch.allclose(dl, -lr * nu * d[p], rtol=1e-5, atol=1e-9)
    # approximate KL of the step: ½ Δθᵀ F̂ Δθ = ½ (lr ν)² ∇ᵀ F̂⁻¹ ∇
    kl = 0.5 * (lr * nu) ** 2 * vg
    if lr > 1:
        assert nu < 1 and opt.stats()["clipped_steps"] == 1
        assert kl == pytest.approx(kl_clip, rel=1e-9)
    else:
        assert nu == 1.0 and kl <= kl_clip


# -- robustness ---------------------------------------------------------------------------------

def test_nan_gradient_skips_step():
    model, opt = _one_step_setup(0.25, 1e-3, momentum=0.9)
    opt.step()  # creates momentum buffers
    model[0].weight.grad[0, 0] = float("nan")
    before = [p.detach().clone() for p in model.parameters()]
    bufs = [opt.state[p]["momentum_buffer"].clone() for p in model.parameters()]
    opt.step()
    for p, b, m in zip(model.parameters(), before, bufs):
        assert torch.equal(p, b) and torch.equal(opt.state[p]["momentum_buffer"], m)
    s = opt.stats()
    assert s["skipped_steps"] == 1 and s["skipped_nonfinite_grad"] == 1 and s["steps"] == 1


def test_nan_activations_skip_stats_and_step():
    model, opt = _one_step_setup(0.25, 1e-3)
    opt.step()
    factors = {k: (a.clone(), g.clone()) for k, (a, g) in opt.factors().items()}
    x = torch.randn(32, 4)
    x[3, 1] = float("nan")
    logits = model(x)
    opt.zero_grad()
    with opt.fisher_stats():
        F.cross_entropy(logits, torch.zeros(32, dtype=torch.long)).backward(retain_graph=True)
    for k, (a, g) in opt.factors().items():  # previous statistics kept
        assert torch.equal(a, factors[k][0]) and torch.equal(g, factors[k][1])
    opt.zero_grad()
    F.cross_entropy(logits, torch.zeros(32, dtype=torch.long)).backward()
    before = [p.detach().clone() for p in model.parameters()]
    opt.step()
    assert all(torch.equal(p, b) for p, b in zip(model.parameters(), before))
    s = opt.stats()
    assert s["skipped_stats"] == 2 and s["skipped_steps"] == 1 and s["steps"] == 1


def test_nonfinite_update_skips_step():
    """An overflowing preconditioned update (huge gradient, no clipping) is skipped too."""
    model, opt = _one_step_setup(0.25, None)
    for p in model.parameters():
        p.grad.fill_(3e38)
    before = [p.detach().clone() for p in model.parameters()]
    opt.step()
    assert all(torch.equal(p, b) for p, b in zip(model.parameters(), before))
    assert opt.stats()["skipped_nonfinite_update"] == 1


def test_rank_deficient_factors_do_not_crash():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(5, 4), nn.ReLU(), nn.Linear(4, 2))
    opt = KFACOptimizer(model, kl_clip=1e-2)
    for x in (torch.ones(16, 5), torch.zeros(16, 5)):  # rank-1 A, then A = e_bias e_biasᵀ
        for _ in range(3):
            out = model(x)
            opt.zero_grad()
            with opt.fisher_stats():  # zero Fisher loss gradient: G = 0
                (0.0 * out.sum()).backward(retain_graph=True)
            opt.zero_grad()
            out.pow(2).mean().backward()
            opt.step()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    s = opt.stats()
    assert s["skipped_steps"] == 0 and s["inverse_fallbacks"] == 0 and s["steps"] == 6


def test_eigh_failure_falls_back_to_cholesky_then_gradient(monkeypatch):
    lin, x, e, y = _gaussian_design()
    lam = 1e-2

    def broken_eigh(*a, **k):
        raise torch.linalg.LinAlgError("simulated: eigh failed to converge")

    monkeypatch.setattr(torch.linalg, "eigh", broken_eigh)
    opt = KFACOptimizer(lin, damping=lam, factored_damping=False)
    out = lin(x)
    _fisher_pass(opt, out, e)
    opt.zero_grad()
    (0.5 * (out - y).pow(2).sum(1).mean()).backward()
    d = opt.preconditioned_grads()
    s = opt.stats()
    assert s["inverse_fallbacks"] == 1 and s["eigh_retries"] == 2 * 4 and s["sgd_fallbacks"] == 0
    A, G = opt.factors()[""]
    pi = math.sqrt((A.trace() / 4) / (G.trace() / 2))
    gm = _flat(lin, lin.weight.grad, lin.bias.grad).reshape(2, 4)
    want = (torch.linalg.inv(G + math.sqrt(lam) / pi * torch.eye(2, dtype=DT)) @ gm
            @ torch.linalg.inv(A + pi * math.sqrt(lam) * torch.eye(4, dtype=DT)))
    assert torch.allclose(_flat(lin, d[lin.weight], d[lin.bias]), want.reshape(-1), atol=1e-10)
    opt.step()
    assert all(torch.isfinite(p).all() for p in lin.parameters())

    # Cholesky fails as well: the layer takes the plain gradient until the next refresh
    monkeypatch.setattr(torch.linalg, "cholesky_ex",
                        lambda m: (torch.zeros_like(m), torch.tensor(1)))
    opt2 = KFACOptimizer(lin, factored_damping=False)
    out = lin(x)
    _fisher_pass(opt2, out, e)
    opt2.zero_grad()
    (0.5 * (out - y).pow(2).sum(1).mean()).backward()
    d = opt2.preconditioned_grads()
    assert torch.equal(d[lin.weight], lin.weight.grad) and torch.equal(d[lin.bias], lin.bias.grad)
    opt2.step()
    s = opt2.stats()
    assert s["inverse_fallbacks"] == 1 and s["sgd_fallbacks"] == 1 and s["skipped_steps"] == 0


def test_unsupported_parameters_get_sgd_momentum():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(4, 4, 3, groups=2, padding=1), nn.GroupNorm(2, 4),
                          nn.Flatten(), nn.Linear(4 * 9, 3))
    opt = KFACOptimizer(model, lr=0.1, kl_clip=None)
    assert opt.kfac_modules == ["3"]
    assert len(opt.fallback_params) == 4
    x = torch.randn(8, 4, 3, 3)
    out = model(x)
    with opt.fisher_stats():
        F.cross_entropy(out, torch.randint(0, 3, (8,))).backward(retain_graph=True)
    opt.zero_grad()
    F.cross_entropy(out, torch.randint(0, 3, (8,))).backward()
    grads = [p.grad.clone() for p in opt.fallback_params]
    before = [p.detach().clone() for p in opt.fallback_params]
    opt.step()
    for p, g, b in zip(opt.fallback_params, grads, before):
        assert torch.allclose(p - b, -0.1 * g, atol=1e-6)


def test_missing_fisher_stats_warns_and_uses_sgd():
    torch.manual_seed(0)
    lin = nn.Linear(3, 2)
    opt = KFACOptimizer(lin, lr=0.1, kl_clip=None)
    lin(torch.randn(4, 3)).sum().backward()
    g = lin.weight.grad.clone()
    w = lin.weight.detach().clone()
    with pytest.warns(RuntimeWarning, match="no Fisher statistics"):
        opt.step()
    assert torch.allclose(lin.weight - w, -0.1 * g) and opt.stats()["no_stats"] == 1


def test_schedules_Ts_Tf():
    x, y = _classification_data(n=64)
    _, opt = _train_kfac(_mlp(0), x, y, 7, Ts=2, Tf=3)
    s = opt.stats()
    assert s["stats_updates"] == 4 * 3  # steps 0, 2, 4, 6
    assert s["inversions"] == 3 * 3  # steps 0, 3, 6


# -- determinism and persistence ----------------------------------------------------------------

class _ActorCritic(nn.Module):
    def __init__(self, n_actions=5):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(6, 8, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(8, 4, 1), nn.ReLU(), nn.Flatten(),
                                  nn.Linear(4 * 25, 32), nn.ReLU())
        self.pi = nn.Linear(32, n_actions)
        self.v = nn.Linear(32, 1)

    def forward(self, s):
        h = self.body(s)
        return self.pi(h), self.v(h).squeeze(-1)


def _acktr_updates(model, opt, steps, seed):
    """A2C losses with the ACKTR Fisher: actions sampled from π, values from N(v, 1)."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        s = torch.randn(16, 6, 5, 5, generator=g)
        actions = torch.randint(0, 5, (16,), generator=g)
        returns = torch.randn(16, generator=g)
        logits, values = model(s)
        dist = torch.distributions.Categorical(logits=logits)
        with torch.no_grad():
            a_s = torch.multinomial(dist.probs, 1, generator=g).squeeze(1)
            v_s = values + torch.randn(values.shape, generator=g)
        fisher = -dist.log_prob(a_s).mean() + 0.5 * (values - v_s).pow(2).mean()
        opt.zero_grad()
        with opt.fisher_stats():
            fisher.backward(retain_graph=True)
        adv = (returns - values).detach()
        loss = (-(adv * dist.log_prob(actions)).mean() + 0.5 * (returns - values).pow(2).mean()
                - 0.01 * dist.entropy().mean())
        opt.zero_grad()
        loss.backward()
        opt.step()


def _fresh(seed=0):
    torch.manual_seed(seed)
    model = _ActorCritic()
    return model, KFACOptimizer(model, Tf=3)


def test_determinism_same_seed_same_parameters():
    runs = []
    for _ in range(2):
        model, opt = _fresh()
        _acktr_updates(model, opt, 8, seed=5)
        assert opt.stats()["skipped_steps"] == 0 and len(opt.kfac_modules) == 5
        runs.append([p.detach().clone() for p in model.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*runs))


def test_state_dict_roundtrip_resumes_identically():
    model, opt = _fresh()
    _acktr_updates(model, opt, 4, seed=1)
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, buf)
    _acktr_updates(model, opt, 4, seed=2)

    buf.seek(0)
    ck = torch.load(buf, weights_only=True)
    model2, opt2 = _fresh(seed=9)
    model2.load_state_dict(ck["model"])
    opt2.load_state_dict(ck["opt"])
    assert opt2.steps == 4
    _acktr_updates(model2, opt2, 4, seed=2)
    for a, b in zip(model.parameters(), model2.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
