"""The entropy bonus of distributions without an analytic entropy (TorchRL's TanhNormal): one
helper for TRPO and ACER, its gradient against quadrature, and a seeded estimate that the line
search can evaluate twice."""

from __future__ import annotations

import math

import pytest
import torch
from numpy.polynomial.hermite_e import hermegauss
from tensordict import TensorDict
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.modules import TanhNormal, ValueOperator

from beta_rl import distributions
from beta_rl.distributions import ScaledBeta
from beta_rl.objectives import acer, acer_kernels, trpo
from beta_rl.objectives.trpo import TRPOLoss
from beta_rl.policies import make_actor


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
    """The bonus's gradient is dH (by quadrature), not that of −log π of the stored actions,
    whose gradient at θ_old is zero in expectation."""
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
