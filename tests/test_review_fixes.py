"""Items 1–5 of issue 17 (an independent review of the distributions, TRPO and ACER): each test
failed on the code before its fix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.polynomial.hermite_e import hermegauss
from scipy import integrate, stats
from tensordict import TensorDict
from torch import nn
from torch.distributions import kl_divergence
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.modules import TanhNormal, TruncatedNormal, ValueOperator

from beta_rl import distributions
from beta_rl.distributions import ScaledBeta
from beta_rl.models import RunningNorm
from beta_rl.objectives import acer, acer_kernels, trpo
from beta_rl.objectives.acer import retrace_targets
from beta_rl.objectives.trpo import TRPOLoss
from beta_rl.policies import make_actor
from tests.test_acer import segments, tiny_loss
from tests.test_trpo import kl_hessian

# -- item 1: ACER's average policy and the observation statistics -------------------------------


def acer_loss(dist: str = "beta", seed: int = 0):
    """tests/test_acer.py's small ACER loss (σ by softplus), with its shared RunningNorm."""
    norm = RunningNorm(3)
    loss, actor = tiny_loss(dist, seed=seed, sigma="softplus", norm=norm)
    return loss, actor, norm


def acer_segments(actor, batch: int = 4, steps: int = 6, seed: int = 0) -> TensorDict:
    """tests/test_acer.py's segments, with observations away from 0 (so statistics move)."""
    return segments(actor, batch, steps, seed, obs_loc=1.0, obs_scale=3.0)


def test_acer_average_policy_reads_new_observation_statistics_at_once():
    from beta_rl.trainers.acer import update_observation_statistics

    loss, actor, norm = acer_loss()
    td = acer_segments(actor)
    assert loss(td)["kl_average"].item() == 0.0  # the average network starts as a copy
    # The trainer's update of the statistics after a batch: the average policy sees them too.
    update_observation_statistics(norm, loss, 4 * torch.randn(100, 3) + 2)
    assert norm.count.item() == 100
    assert loss(td)["kl_average"].item() == pytest.approx(0.0, abs=1e-12)
    # What the trainer did before: the statistics change, the average network's copy does not,
    # and the next update's k is computed against a different policy.
    norm.update(4 * torch.randn(100, 3) - 2)
    assert loss(td)["kl_average"].item() > 1e-5


# -- item 2: Retrace targets with non-finite values where they must not matter ------------------


def test_retrace_ignores_the_bootstrap_of_a_terminated_step():
    """V(final observation) = ∞ after a termination: the recursion never reads it."""
    zeros = torch.zeros(1, 2, dtype=torch.float64)
    rewards = torch.ones(1, 2, dtype=torch.float64)
    next_values = torch.tensor([[0.0, math.inf]], dtype=torch.float64)
    ended = torch.tensor([[True, True]])
    q_ret = retrace_targets(
        rewards, zeros, zeros, next_values, torch.ones_like(zeros), ended, ended, gamma=0.99
    )
    assert q_ret.tolist() == [[1.0, 1.0]]


def test_retrace_non_finite_values_in_a_later_episode_do_not_reach_an_earlier_one():
    gamma = 0.9
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    values = torch.tensor([[0.5, 0.25, 0.0, math.inf]], dtype=torch.float64)  # V(s_3) = ∞
    q_values = torch.tensor([[0.1, 0.2, 0.0, 0.0]], dtype=torch.float64)
    next_values = torch.tensor([[0.25, 0.75, 0.0, 0.0]], dtype=torch.float64)
    traces = torch.tensor([[1.0, 0.5, 1.0, 1.0]], dtype=torch.float64)
    truncated = torch.tensor([[False, True, False, False]])  # the first episode ends at step 1
    terminated = torch.zeros_like(truncated)
    q_ret = retrace_targets(
        rewards, q_values, values, next_values, traces, terminated, truncated, gamma=gamma
    )[0]
    q1 = 2.0 + gamma * 0.75  # a truncation bootstraps from V(final observation)
    q0 = 1.0 + gamma * (0.5 * (q1 - 0.2) + 0.25)
    torch.testing.assert_close(q_ret[:2], torch.tensor([q0, q1], dtype=torch.float64))
    assert q_ret[2].item() == math.inf  # step 2 reads V(s_3): there the ∞ shows, as it should
    assert q_ret[3].item() == 4.0


def test_retrace_a_zero_trace_cuts_what_follows():
    """c_{t+1} = 0 (a vanishing importance ratio): Q^ret_t = r_t + γ·V(s_{t+1}), whatever follows."""
    gamma = 0.9
    rewards = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    values = torch.tensor([[0.0, 0.5, 0.0]], dtype=torch.float64)
    q_values = torch.tensor([[0.0, math.inf, -math.inf]], dtype=torch.float64)
    next_values = torch.zeros(1, 3, dtype=torch.float64)
    traces = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    never = torch.zeros(1, 3, dtype=torch.bool)
    q_ret = retrace_targets(
        rewards, q_values, values, next_values, traces, never, never, gamma=gamma
    )[0]
    assert q_ret[0].item() == pytest.approx(1.0 + gamma * 0.5)


# -- item 3: the entropy bonus of distributions without an analytic entropy ----------------------


def tanh_normal_entropy(loc: torch.Tensor, scale: torch.Tensor, low: float, high: float):
    """H of TorchRL's TanhNormal by Gauss–Hermite quadrature: the base Normal's entropy plus the
    expected log-Jacobian log((high − low)/2) + log(1 − tanh²u), u ~ N(loc, scale²)."""
    x, w = (torch.as_tensor(t, dtype=torch.float64) for t in hermegauss(120))
    u = loc[..., None] + scale[..., None] * x
    log_jacobian = math.log((high - low) / 2) + 2 * (math.log(2) - u - F.softplus(-2 * u))
    expected = (w * log_jacobian).sum(-1) / math.sqrt(2 * math.pi)
    return torch.log(scale) + 0.5 * math.log(2 * math.pi * math.e) + expected


def tanh_normal_trpo(loc: float, pre_sigma: float, batch: int, seed: int = 0):
    """A TRPO loss whose tanh-normal actor has the same (loc, σ pre-activation) at every state:
    a linear layer with zero weights and the bias [loc, pre_sigma]."""
    torch.manual_seed(seed)
    low, high = -1.0, 2.0
    spec = Bounded(low=torch.tensor([low]), high=torch.tensor([high]), shape=(1,))
    net = nn.Linear(3, 2)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.tensor([loc, pre_sigma]))
    actor = make_actor(net, spec, "tanh_normal")
    critic = ValueOperator(nn.Linear(3, 1), in_keys=["observation"])
    with torch.no_grad():
        td = actor(TensorDict({"observation": torch.randn(batch, 3)}, [batch]))
    td["advantage"] = torch.zeros(batch, 1)  # the surrogate is the entropy bonus alone
    td["value_target"] = torch.zeros(batch, 1)
    return TRPOLoss(actor, critic, entropy_coeff=1.0), net, (low, high), td


def true_entropy_gradient(loss: TRPOLoss, net: nn.Linear, low: float, high: float) -> float:
    """dH/d(σ pre-activation) through the actor's own head, H by quadrature."""
    out = loss.actor_network.get_dist_params(TensorDict({"observation": torch.zeros(1, 3)}, [1]))
    loc, scale = out["loc"][0, 0].double(), out["scale"][0, 0].double()
    (grad,) = torch.autograd.grad(tanh_normal_entropy(loc, scale, low, high), net.bias)
    return grad[1].item()


@pytest.mark.parametrize(("loc", "pre_sigma"), [(0.3, -1.0), (0.5, 0.0), (0.3, 1.0)])
def test_trpo_entropy_bonus_of_tanh_normal_has_the_gradient_of_the_entropy(loc, pre_sigma):
    """The reviewer measured −0.0009 against a true dH of +0.0253: the bonus was −log π of the
    stored actions, whose gradient at θ_old is zero in expectation."""
    loss, net, (low, high), td = tanh_normal_trpo(loc, pre_sigma, batch=20_000)
    truth = true_entropy_gradient(loss, net, low, high)
    (grad,) = torch.autograd.grad(-loss(td)["loss_objective"], net.bias)
    assert abs(truth) > 0.05
    assert grad[1].item() == pytest.approx(truth, rel=0.1)


def test_one_entropy_helper_serves_trpo_and_acer():
    policy_entropy = distributions.policy_entropy
    assert trpo.policy_entropy is policy_entropy
    assert acer_kernels.policy_entropy is policy_entropy  # ACERLoss's terms
    assert not hasattr(trpo, "_entropy") and not hasattr(acer, "_entropy")
    # Analytic where the distribution has an entropy ...
    a = torch.tensor([[2.0, 3.0]])
    beta = ScaledBeta(a, a + 1, -1.0, 2.0)
    assert torch.equal(policy_entropy(beta), beta.entropy())
    # ... else an unbiased one-sample estimate −log π(x), x = rsample(), here against quadrature.
    loc = torch.full((50_000, 1), 0.4)
    scale = torch.full((50_000, 1), 1.3)
    dist = TanhNormal(loc, scale, low=-1.0, high=2.0)
    truth = tanh_normal_entropy(torch.tensor(0.4, dtype=torch.float64), torch.tensor(1.3), -1, 2)
    torch.manual_seed(0)
    estimate = policy_entropy(dist)
    assert estimate.shape == (50_000,)
    standard_error = estimate.std().item() / math.sqrt(50_000)
    assert estimate.mean().item() == pytest.approx(truth.item(), abs=4 * standard_error)


def test_seeded_entropy_estimate_is_a_fixed_function_for_the_line_search():
    """TRPO draws the estimate's noise once per step, so that the gradient and every line-search
    candidate see one deterministic surrogate (common random numbers)."""
    loc = torch.zeros(64, 2, requires_grad=True)
    scale = torch.ones(64, 2)
    state = torch.get_rng_state()
    first = distributions.policy_entropy(TanhNormal(loc, scale), seed=5)
    again = distributions.policy_entropy(TanhNormal(loc, scale), seed=5)
    assert torch.equal(torch.get_rng_state(), state)  # the global stream is left as it was
    assert torch.equal(first, again)
    assert not torch.equal(first, distributions.policy_entropy(TanhNormal(loc, scale), seed=6))
    (grad,) = torch.autograd.grad(first.sum(), loc)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0  # a pathwise gradient


# -- item 4: an analytic KL for TorchRL's TruncatedNormal ---------------------------------------

#: (μ_p, σ_p, μ_q, σ_q, low, high): inside, beyond a bound, narrow, wide, at a bound.
TRUNCATED_CASES = [
    (0.2, 0.5, -0.3, 0.8, -1.0, 1.0),
    (1.5, 0.3, 1.2, 0.4, -1.0, 1.0),
    (-0.9, 0.05, -0.8, 0.1, -1.0, 1.0),
    (0.0, 3.0, 0.5, 2.0, -1.0, 2.0),
    (0.1, 0.01, 0.12, 0.015, -1.0, 1.0),
    (3.0, 0.2, 2.0, 0.5, -1.0, 2.0),
    (-0.5, 0.1, 0.6, 0.3, -1.0, 2.0),
]


def scipy_truncated_kl(mp, sp, mq, sq, low, high) -> float:
    p = stats.truncnorm((low - mp) / sp, (high - mp) / sp, loc=mp, scale=sp)
    q = stats.truncnorm((low - mq) / sq, (high - mq) / sq, loc=mq, scale=sq)
    centre = min(max(mp, low), high)
    return integrate.quad(
        lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)),
        low,
        high,
        points=[centre, min(max(centre - 5 * sp, low), high), min(max(centre + 5 * sp, low), high)],
        limit=500,
        epsabs=1e-13,
        epsrel=1e-12,
    )[0]


def test_truncated_normal_kl_matches_scipy():
    params = np.array(TRUNCATED_CASES)
    mp, sp, mq, sq, low, high = (torch.tensor(params[:, i])[:, None] for i in range(6))
    # One action dimension per case; each case has its own bounds.
    rows = []
    for i in range(len(TRUNCATED_CASES)):
        p = TruncatedNormal(mp[i], sp[i], low=low[i], high=high[i])
        q = TruncatedNormal(mq[i], sq[i], low=low[i], high=high[i])
        rows.append(kl_divergence(p, q))
    ours = torch.stack(rows).numpy()
    ref = np.array([scipy_truncated_kl(*case) for case in TRUNCATED_CASES])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-6)
    assert (ref > 1e-3).all()


def test_truncated_normal_kl_sums_over_dimensions_keeps_the_dtype_and_is_zero_at_identity():
    g = torch.Generator().manual_seed(0)
    loc, scale = torch.randn(5, 3, generator=g), 0.1 + torch.rand(5, 3, generator=g)
    low, high = torch.tensor([-1.0, 0.0, -2.0]), torch.tensor([1.0, 3.0, 2.0])
    p = TruncatedNormal(loc, scale, low=low, high=high)
    q = TruncatedNormal(loc + 0.3, scale * 1.5, low=low, high=high)
    kl = kl_divergence(p, q)
    assert kl.shape == (5,) and kl.dtype == torch.float32
    assert torch.equal(kl_divergence(p, p), torch.zeros(5))
    per_dim = [
        scipy_truncated_kl(
            loc[i, j].item(),
            p.base_dist.scale[i, j].item(),
            loc[i, j].item() + 0.3,
            q.base_dist.scale[i, j].item(),
            low[j].item(),
            high[j].item(),
        )
        for i in range(5)
        for j in range(3)
    ]
    np.testing.assert_allclose(kl.numpy(), np.reshape(per_dim, (5, 3)).sum(-1), atol=1e-5)
    with pytest.raises(ValueError, match="same low and high"):
        kl_divergence(p, TruncatedNormal(loc, scale, low=low - 1, high=high))


def test_truncated_normal_kl_is_twice_differentiable_in_both_sides():
    def kl(mp, sp, mq, sq):
        low = torch.tensor([-1.0, -1.0, -1.0], dtype=torch.float64)
        high = torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64)
        p = TruncatedNormal(mp, sp, low=low, high=high)
        return kl_divergence(p, TruncatedNormal(mq, sq, low=low, high=high))

    args = [
        torch.tensor([[0.2, 1.8, -1.3]], dtype=torch.float64),
        torch.tensor([[0.5, 0.2, 0.05]], dtype=torch.float64),
        torch.tensor([[-0.3, 2.5, -1.1]], dtype=torch.float64),
        torch.tensor([[0.8, 0.4, 0.07]], dtype=torch.float64),
    ]
    args = [a.requires_grad_() for a in args]
    assert torch.autograd.gradcheck(kl, args)
    assert torch.autograd.gradgradcheck(kl, args)


def test_truncated_normal_kl_far_in_a_tail_and_at_extreme_parameters():
    """σ down to 1e-4 and means up to 4 units outside [−2, 3] (the fuzz tests' ranges): finite,
    non-negative, finite gradients. Far below the interval both distributions tend to
    low + Exp(λ), λ = (low − μ)/σ², whose KL is log(λ_p/λ_q) + λ_q/λ_p − 1 (up to O(1/α²))."""
    low, high = torch.tensor([-2.0]), torch.tensor([3.0])
    loc_p, scale_p, loc_q, scale_q = -5.5915, 1.0118e-4, -3.9649, 3.4433e-4
    p = TruncatedNormal(torch.tensor([[loc_p]]), torch.tensor([[scale_p]]), low=low, high=high)
    q = TruncatedNormal(torch.tensor([[loc_q]]), torch.tensor([[scale_q]]), low=low, high=high)
    rate_p, rate_q = (-2 - loc_p) / scale_p**2, (-2 - loc_q) / scale_q**2
    limit = math.log(rate_p / rate_q) + rate_q / rate_p - 1
    assert kl_divergence(p, q).item() == pytest.approx(limit, abs=1e-4)  # it was −92

    g = torch.Generator().manual_seed(0)
    raw = [(torch.rand(4096, 1, generator=g) * 12 - 6).requires_grad_() for _ in range(4)]
    locs, scales = raw[::2], [1e-4 + 10 ** (x / 1.5 - 2) for x in raw[1::2]]
    p, q = (TruncatedNormal(m, s, low=low, high=high) for m, s in zip(locs, scales, strict=True))
    for kl in (kl_divergence(p, q), kl_divergence(q, p)):
        assert torch.isfinite(kl).all() and (kl >= 0).all()
        grads = torch.autograd.grad(kl.sum(), raw, retain_graph=True)
        assert all(torch.isfinite(grad).all() for grad in grads)


def trpo_kl_hessian(dist: str, batch: int, seed: int = 0) -> torch.Tensor:
    """The Hessian of TRPO's mean KL(π_old‖π_θ) at θ_old over a small actor's parameters
    (float64, so that rounding does not blur the smallest eigenvalue)."""
    torch.manual_seed(seed)
    spec = Bounded(low=-torch.ones(2), high=2 * torch.ones(2), shape=(2,))
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 4)).double()
    actor = make_actor(net, spec, dist)
    obs = torch.randn(batch, 3, dtype=torch.float64)
    with torch.no_grad():
        td = actor(TensorDict({"observation": obs}, [batch]))
        fixed = actor.get_dist(td)
    return kl_hessian(actor, fixed, td, list(actor.parameters()))


def test_trpo_kl_hessian_of_the_truncated_normal_is_positive_semidefinite():
    """The reviewer saw a smallest eigenvalue of −0.13 to −0.17 at batch 256 with the sample
    estimate; the analytic KL's Hessian at θ_old is the Fisher matrix."""
    eig = torch.linalg.eigvalsh(trpo_kl_hessian("truncated_normal", batch=64))
    assert eig.min().item() >= -1e-6, eig[:3]
    assert eig.max().item() > 1e-3


def test_acer_trust_region_uses_the_exact_kl_of_the_truncated_normal():
    loss, actor, _ = acer_loss("truncated_normal")
    with torch.no_grad():  # move the average policy away from the current one
        for p in loss.target_actor_network_params.values(True, True):
            if p.is_floating_point():
                p.add_(0.2)
    td = acer_segments(actor)
    first, second = loss(td)["kl_average"].item(), loss(td)["kl_average"].item()
    obs = td.select("observation")
    avg = actor.build_dist_from_params(loss.policy_statistics(obs, average=True))
    current = actor.build_dist_from_params(loss.policy_statistics(obs))
    exact = kl_divergence(avg, current).mean().item()
    assert first == second == pytest.approx(exact, rel=1e-6)
    assert exact > 1e-3


# -- item 5: ScaledBeta in float32 for large concentrations -------------------------------------


@pytest.mark.parametrize("conc", [1e4, 1e5, 1e6])
def test_scaled_beta_float32_log_prob_and_entropy_match_scipy_for_large_concentrations(conc):
    a = torch.full((1, 1), conc)
    d = ScaledBeta(a, a, -1.0, 1.0)
    ref = stats.beta(conc, conc, loc=-1.0, scale=2.0)
    sd = ref.std()
    x = torch.tensor([[0.0], [sd], [-2 * sd], [3 * sd], [-0.5 * sd]], dtype=torch.float32)
    lp = d.log_prob(x)
    assert lp.dtype == torch.float32 and d.entropy().dtype == torch.float32
    np.testing.assert_allclose(lp.numpy(), ref.logpdf(x.double().numpy())[:, 0], atol=1e-3)
    assert d.entropy().item() == pytest.approx(ref.entropy(), abs=1e-3)
    # Asymmetric, and a batch of several dimensions.
    b = torch.tensor([[conc, 3 * conc]])
    d2 = ScaledBeta(b, b.flip(-1), torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 4.0]))
    refs = [
        stats.beta(conc, 3 * conc, loc=-1.0, scale=2.0),
        stats.beta(3 * conc, conc, loc=0.0, scale=4.0),
    ]
    y = d2.sample((3,))
    expected = sum(r.logpdf(y[..., i].double().numpy()) for i, r in enumerate(refs))
    np.testing.assert_allclose(d2.log_prob(y).numpy(), expected, atol=1e-3)
    assert d2.entropy().item() == pytest.approx(sum(r.entropy() for r in refs), abs=1e-3)


def test_scaled_beta_float32_gradients_follow_the_float64_ones():
    a32 = torch.tensor([[1e5, 2.0]], requires_grad=True)
    b32 = torch.tensor([[1e5, 5.0]], requires_grad=True)
    a64 = a32.detach().double().requires_grad_()
    b64 = b32.detach().double().requires_grad_()
    x = torch.tensor([[0.001, -0.3]])
    for a, b in ((a32, b32), (a64, b64)):
        d = ScaledBeta(a, b, -1.0, 1.0)
        (d.log_prob(x.to(a.dtype)) + d.entropy()).sum().backward()
    torch.testing.assert_close(a32.grad.double(), a64.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(b32.grad.double(), b64.grad, rtol=1e-4, atol=1e-6)
    # rsample stays differentiable, and log_prob passes gradients to the action.
    sample = ScaledBeta(a32, b32, -1.0, 1.0).rsample()
    (g,) = torch.autograd.grad(ScaledBeta(a32, b32, -1.0, 1.0).log_prob(sample).sum(), a32)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
