"""ACER's pieces against independent references, on small real policies and critics."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ValueOperator
from torchrl.objectives import SoftUpdate

from beta_rl.distributions import ScaledBeta, policy_entropy, policy_kl
from beta_rl.models import ActionValueMLP, RunningNorm
from beta_rl.objectives.acer import (
    ACERLoss,
    retrace_targets,
    truncated_importance_weights,
    trust_region_projection,
)
from beta_rl.policies import make_actor


def reference_retrace(r, q, v, v_next, c, terminated, truncated, gamma):
    """Q^ret of one segment, step by step from its definition (Munos et al. 2016; Wang et al.
    2016, eq. 5): r_t + γ·(0 after a termination; V(s_{t+1}) after a truncation or at the
    segment's end; else c_{t+1}·(Q^ret_{t+1} − Q(s_{t+1}, a_{t+1})) + V(s_{t+1}))."""
    steps = len(r)
    out = [0.0] * steps
    for t in reversed(range(steps)):
        if terminated[t]:
            following = 0.0
        elif truncated[t] or t == steps - 1:
            following = v_next[t]
        else:
            following = c[t + 1] * (out[t + 1] - q[t + 1]) + v[t + 1]
        out[t] = r[t] + gamma * following
    return out


def random_segments(batch: int, steps: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    r, q, v, v_next = (torch.randn(batch, steps, generator=g, dtype=torch.float64) for _ in "rqvn")
    rho = torch.exp(torch.randn(batch, steps, generator=g, dtype=torch.float64))
    ends = torch.rand(batch, steps, generator=g)
    terminated = ends < 0.1
    truncated = (ends >= 0.1) & (ends < 0.2)
    return r, q, v, v_next, rho, terminated, truncated


@pytest.mark.parametrize("seed", range(4))
def test_retrace_matches_a_recursive_reference(seed):
    r, q, v, v_next, rho, terminated, truncated = random_segments(6, 17, seed)
    assert terminated.any() and truncated.any()  # ends in the middle of segments
    dim, lmbda, gamma = 3, 0.9, 0.97
    c = lmbda * rho.pow(1 / dim).clamp(max=1)
    ours = retrace_targets(r, q, v, v_next, c, terminated, terminated | truncated, gamma=gamma)
    for b in range(r.shape[0]):
        ref = reference_retrace(
            r[b].tolist(),
            q[b].tolist(),
            v[b].tolist(),
            v_next[b].tolist(),
            c[b].tolist(),
            terminated[b].tolist(),
            truncated[b].tolist(),
            gamma,
        )
        torch.testing.assert_close(ours[b], torch.tensor(ref, dtype=torch.float64))


def test_q_opc_is_the_same_recursion_with_unit_traces():
    r, q, v, v_next, _, terminated, truncated = random_segments(4, 12, 7)
    ones = torch.ones_like(r)
    ours = retrace_targets(r, q, v, v_next, ones, terminated, terminated | truncated, gamma=0.99)
    for b in range(r.shape[0]):
        ref = reference_retrace(
            *(x[b].tolist() for x in (r, q, v, v_next, ones, terminated, truncated)), 0.99
        )
        torch.testing.assert_close(ours[b], torch.tensor(ref, dtype=torch.float64))


def test_retrace_with_exact_q_and_full_traces_is_the_discounted_return():
    # With c = 1 and Q = V everywhere, Q^ret telescopes to the n-step return bootstrapped at the end.
    steps, gamma = 5, 0.9
    r = torch.arange(1.0, steps + 1).unsqueeze(0)
    zeros = torch.zeros_like(r)
    done = torch.zeros_like(r, dtype=torch.bool)
    v_next = torch.full_like(r, 10.0)
    q_ret = retrace_targets(r, zeros, zeros, v_next, torch.ones_like(r), done, done, gamma=gamma)
    expected = sum(gamma**k * (k + 1) for k in range(steps)) + gamma**steps * 10.0
    assert q_ret[0, 0].item() == pytest.approx(expected)


def test_trust_region_projection():
    g = torch.Generator().manual_seed(0)
    grad = torch.randn(1000, 6, generator=g, dtype=torch.float64)
    k = torch.randn(1000, 6, generator=g, dtype=torch.float64)
    delta = 0.5
    z = trust_region_projection(grad, k, delta)
    assert ((k * z).sum(-1) <= delta + 1e-9).all()
    inactive = (k * grad).sum(-1) <= delta
    assert inactive.any() and (~inactive).any()
    torch.testing.assert_close(z[inactive], grad[inactive])
    # Where it is active the constraint is tight and z is the closest such point: z − g ∥ k.
    torch.testing.assert_close((k * z).sum(-1)[~inactive], torch.full_like(z[~inactive, 0], delta))
    diff = z - grad
    cross = diff[:, :, None] * k[:, None, :] - diff[:, None, :] * k[:, :, None]
    torch.testing.assert_close(cross, torch.zeros_like(cross), atol=1e-9, rtol=0)


def test_bias_correction_vanishes_when_every_ratio_is_below_the_truncation():
    rho = torch.tensor([0.1, 0.9, 2.0, 4.99, 5.0])
    weight, correction = truncated_importance_weights(rho, rho, 5.0)
    torch.testing.assert_close(weight, rho)
    assert (correction == 0).all()
    weight, correction = truncated_importance_weights(torch.tensor([8.0]), torch.tensor([8.0]), 5.0)
    assert weight.item() == 5.0 and correction.item() == pytest.approx(1 - 5 / 8)


def test_truncation_with_bias_correction_is_unbiased():
    # E_μ[min(c, ρ)·f(a)] + E_π[[1 − c/ρ']₊·f(a')] = E_π[f(a)] (Wang et al. 2016, eq. 7).
    torch.manual_seed(0)
    low, high = torch.tensor([-1.0]), torch.tensor([2.0])
    pi = ScaledBeta(torch.tensor([6.0]), torch.tensor([1.5]), low, high)
    mu = ScaledBeta(torch.tensor([1.2]), torch.tensor([4.0]), low, high)
    n, c = 400_000, 2.0

    def f(a):
        return torch.sin(3 * a).squeeze(-1) + a.squeeze(-1) ** 2

    a = mu.sample((n,))
    rho = (pi.log_prob(a) - mu.log_prob(a)).exp()
    a_prime = pi.sample((n,))
    rho_prime = (pi.log_prob(a_prime) - mu.log_prob(a_prime)).exp()
    weight, _ = truncated_importance_weights(rho, rho, c)
    _, correction = truncated_importance_weights(rho_prime, rho_prime, c)
    assert (rho > c).float().mean() > 0.02  # the truncation is active
    estimate = (weight * f(a)).mean() + (correction * f(a_prime)).mean()
    truth = f(pi.sample((n,))).mean()
    truncated_only = (weight * f(a)).mean()
    assert estimate.item() == pytest.approx(truth.item(), abs=0.02)
    assert abs(truncated_only.item() - truth.item()) > 0.1  # the correction matters here


def tiny_loss(
    dist: str,
    num_samples: int = 5,
    seed: int = 0,
    sigma: str | None = None,
    norm: RunningNorm | None = None,
    dtype: torch.dtype = torch.float32,
    **kwargs,
):
    """A small ACER loss whose actor, V and A share one RunningNorm (``norm``, if given), as the
    trainer builds them; Gaussian-like dists take ``sigma`` (default tanh, §4.2). The networks
    are cast to ``dtype`` before the loss is built."""
    torch.manual_seed(seed)
    obs_dim, act_dim = 3, 2
    low, high = -torch.ones(act_dim), 2 * torch.ones(act_dim)
    spec = Bounded(low=low, high=high, shape=(act_dim,))
    norm = norm if norm is not None else RunningNorm(obs_dim)
    actor = make_actor(
        nn.Sequential(norm, nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 2 * act_dim)),
        spec,
        dist,
        sigma=sigma or ("tanh" if dist != "beta" else "softplus"),
    )
    value = ValueOperator(
        nn.Sequential(norm, nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 1)),
        in_keys=["observation"],
    )
    net = nn.Sequential(nn.Linear(obs_dim + act_dim, 16), nn.Tanh(), nn.Linear(16, 1))
    advantage = TensorDictModule(
        ActionValueMLP(norm, net, low, high), ["observation", "action"], ["advantage"]
    )
    for module in (actor, value, advantage):
        module.to(dtype)
    return ACERLoss(actor, value, advantage, num_samples=num_samples, **kwargs), actor


def segments(
    actor,
    batch: int = 4,
    steps: int = 6,
    seed: int = 0,
    obs_loc: float = 0.0,
    obs_scale: float = 1.0,
    dtype: torch.dtype = torch.float32,
) -> TensorDict:
    """Synthetic trajectory segments acted by ``actor`` (its statistics stored as μ), with
    observations ``obs_loc + obs_scale·N(0, 1)``."""
    g = torch.Generator().manual_seed(seed)
    obs = (obs_scale * torch.randn(batch, steps, 3, generator=g) + obs_loc).to(dtype)
    with torch.no_grad():
        td = actor(TensorDict({"observation": obs}, [batch, steps]))
    ends = torch.rand(batch, steps, 1, generator=g)
    td["next"] = TensorDict(
        {
            "observation": torch.randn(batch, steps, 3, generator=g).to(dtype),
            "reward": torch.randn(batch, steps, 1, generator=g).to(dtype),
            "terminated": ends < 0.1,
            "done": ends < 0.2,
        },
        [batch, steps],
    )
    return td


@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_sdn_baseline_has_zero_mean_advantage(dist):
    loss, actor = tiny_loss(dist, num_samples=20_000)
    td = segments(actor, batch=3, steps=1)
    obs = [td["observation"]]
    with torch.no_grad():
        dist_ = actor.get_dist(td.select("observation").copy())
        samples = dist_.sample((20_000,))
        actions = dist_.sample((20_000,))  # fresh actions a ~ π: E[Q̃(s, a)] = V(s)
        adv, adv_mean = loss.advantages(obs, torch.cat([samples, actions]), 20_000)
    gap = (adv - adv_mean).mean(0)  # Q̃(s, a) − V(s), averaged over a
    assert adv.std(0).min() > 1e-3  # A(s, ·) varies over actions
    assert gap.abs().max() < 0.05 * adv.std(0).min() + 1e-4


@pytest.mark.parametrize("dist", ["beta", "gaussian", "tanh_normal", "truncated_normal"])
def test_loss_trains_actor_and_critic_and_ratios_use_stored_statistics(dist):
    loss, actor = tiny_loss(dist)
    td = segments(actor)
    out = loss(td)
    assert set(loss.out_keys) == set(out.keys())
    assert out["rho"].item() == pytest.approx(1.0, abs=1e-4)  # behaviour = current policy
    assert torch.isfinite(torch.stack([out[k] for k in loss.out_keys])).all()
    # loss_objective reaches only the actor, loss_critic only V and A.
    out["loss_objective"].backward(retain_graph=True)
    actor_grads = [p.grad for p in loss.actor_network_params.values(True, True)]
    assert any(g is not None and g.abs().sum() > 0 for g in actor_grads)
    for params in (loss.value_network_params, loss.advantage_network_params):
        assert all(p.grad is None for p in params.values(True, True) if p.requires_grad)
    loss.zero_grad()
    out["loss_critic"].backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    # Move the policy: the ratios now differ from 1 because μ is read from the stored data.
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            if p.requires_grad:
                p.add_(0.3 * torch.randn_like(p))
    assert abs(loss(td)["rho"].item() - 1.0) > 1e-3


def test_average_policy_network_follows_with_soft_updates():
    loss, actor = tiny_loss("beta")
    average = SoftUpdate(loss, eps=0.995)
    src = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    before = [
        p.clone()
        for p in loss.target_actor_network_params.values(True, True)
        if p.is_floating_point()
    ]
    with torch.no_grad():
        for p in src:
            p.add_(1.0)
    average.step()
    after = [
        p for p in loss.target_actor_network_params.values(True, True) if p.is_floating_point()
    ]
    moved = [(a - b) for a, b in zip(after, before, strict=True) if (a - b).abs().sum() > 0]
    assert moved and all(torch.allclose(m, torch.full_like(m, 0.005), atol=1e-6) for m in moved)
    # The running observation statistics are not averaged: the average policy reads the current
    # ones, while its parameters stay an average (they must not be copied from the policy).
    norm = loss.actor_network.module[0].module[0][0]
    norm.update(torch.randn(100, 3) * 4 + 2)
    average.step()
    loss.sync_average_buffers()
    buffers = {tuple(n.split(".")) for n, _ in loss.actor_network.named_buffers()}
    assert {k[-1] for k in buffers} >= {"mean", "var", "count"}
    for key, target in loss.target_actor_network_params.items(True, True):
        current = loss.actor_network_params[key]
        if key in buffers:
            torch.testing.assert_close(target, current)
        elif current.is_floating_point() and current.requires_grad:
            assert not torch.allclose(target, current), key  # 1.0 apart before, 0.99 now
    obs = TensorDict({"observation": torch.randn(8, 3)}, [8])
    average, current = loss.policy_statistics(obs, average=True), loss.policy_statistics(obs)
    assert not torch.allclose(average["alpha"], current["alpha"])


def test_loss_keys_can_be_renamed():
    loss, actor = tiny_loss("beta")
    td = segments(actor)
    td.rename_key_("action_log_prob", "logp")
    td["next"].rename_key_("reward", "r")
    loss.set_keys(sample_log_prob="logp", reward="r")
    assert "logp" in loss.in_keys and ("next", "r") in loss.in_keys
    assert torch.isfinite(loss(td)["loss_critic"])


# -- the whole loss on fixtures where every branch is active, against Algorithm 3 in float64 ------
DISTS = ["beta", "gaussian", "tanh_normal", "truncated_normal"]
#: δ and c small enough for the trust region and the truncation to act, λ < 1 for the traces.
ACTIVE = {"delta": 1e-3, "truncation": 0.7, "lmbda": 0.9, "entropy_coeff": 0.05}


def active_loss(dist: str, seed: int = 0, closed_form: bool = True):
    """A float64 loss whose policy moved away from the behaviour policy that acted and from the
    average network, with observation statistics that are not the identity; and its batch."""
    f64 = torch.float64
    loss, actor = tiny_loss(dist, seed=seed, closed_form=closed_form, dtype=f64, **ACTIVE)
    batch = segments(actor, batch=4, steps=8, seed=seed + 1, obs_loc=0.5, obs_scale=2.0, dtype=f64)
    g = torch.Generator().manual_seed(seed + 2)
    with torch.no_grad():
        for params, size in (
            (loss.actor_network_params, 0.3),
            (loss.target_actor_network_params, 0.2),
        ):
            for p in params.values(True, True):
                if p.requires_grad or params is loss.target_actor_network_params and p.ndim:
                    p.add_(size * torch.randn(p.shape, generator=g, dtype=p.dtype))
        norm = loss.actor_network.module[0].module[0][0]
        norm.update(batch["observation"])
        loss.sync_average_buffers()
    return loss, batch


class Spy:
    """Records what the loss's policy terms drew (a′ and the SDN's uᵢ) and the RNG state before
    the entropy (a sample estimate for ``tanh_normal``), so that the reference sees the same
    noise. Nothing is replaced."""

    def __init__(self, loss: ACERLoss) -> None:
        self.factory = loss._terms
        loss.__dict__["_terms"] = self

    def __call__(self, stats):
        terms = self.factory(stats)
        sample, entropy = terms.sample, terms.entropy

        def recorded_sample(shape=()):
            self.draws = sample(shape)
            return self.draws

        def recorded_entropy():
            self.rng = torch.get_rng_state()
            return entropy()

        terms.sample, terms.entropy = recorded_sample, recorded_entropy
        return terms


def algorithm3(loss: ACERLoss, batch: TensorDict, draws: torch.Tensor, rng: torch.Tensor):
    """Wang et al. 2016, Algorithm 3 (continuous ACER), written from its definitions through the
    TensorDict modules and the distribution objects, with the loss's options and the same draws
    (a′ = draws[0], uᵢ = draws[1:]). Returns loss_objective, loss_critic and diagnostics."""
    actor, c, delta = loss.actor_network, loss.truncation, loss.delta
    (batch_size, steps), dim = batch.batch_size, batch["action"].shape[-1]
    keys = loss._stat_keys
    obs = batch.select("observation")
    stats = actor.get_dist_params(obs.copy()).select(*keys)  # φ(θ)
    leaves = stats.detach().clone().requires_grad_(True)
    pi = actor.build_dist_from_params(leaves)
    mu = actor.build_dist_from_params(batch.select(*keys))
    a, a_prime, u = batch["action"], draws[0], draws[1:]
    with torch.no_grad():
        rho = (pi.log_prob(a) - batch["action_log_prob"]).exp()
        rho_prime = (pi.log_prob(a_prime) - mu.log_prob(a_prime)).exp()

    def advantage(action):
        td = obs.expand(*action.shape[:-1]).copy()
        td["action"] = action
        return loss.advantage_network(td)["advantage"].squeeze(-1)

    value = loss.value_network(obs.copy())["state_value"].squeeze(-1)
    with torch.no_grad():
        next_value = loss.value_network(batch["next"].select("observation").copy())
        next_value = next_value["state_value"].squeeze(-1)
    baseline = advantage(u).mean(0)
    q = value + advantage(a) - baseline  # Q̃(s, a), the SDN
    with torch.no_grad():
        q_prime = value + advantage(a_prime) - baseline
        v, q_det = value.detach(), q.detach()
        traces = loss.lmbda * torch.clamp(rho ** (1.0 / dim), max=1.0)
        terminated = batch["next", "terminated"].squeeze(-1)
        truncated = batch["next", "done"].squeeze(-1) & ~terminated
        q_ret, q_opc = torch.empty_like(v), torch.empty_like(v)
        for b in range(batch_size):
            rows = [x[b].tolist() for x in (q_det, v, next_value, terminated, truncated)]
            r = batch["next", "reward"][b].squeeze(-1).tolist()
            q_ret[b] = torch.tensor(
                reference_retrace(
                    r, rows[0], rows[1], rows[2], traces[b].tolist(), *rows[3:], loss.gamma
                ),
                dtype=torch.float64,
            )
            ones = [1.0] * steps
            q_opc[b] = torch.tensor(
                reference_retrace(r, rows[0], rows[1], rows[2], ones, *rows[3:], loss.gamma),
                dtype=torch.float64,
            )
        if not loss.use_opc:
            q_opc = q_ret
        truncated_weight = torch.minimum(rho, torch.full_like(rho, c))
        correction = torch.clamp(1.0 - c / rho_prime, min=0.0)
    torch.set_rng_state(rng)
    objective = (
        truncated_weight * pi.log_prob(a) * (q_opc - v)
        + correction * (q_prime - v) * pi.log_prob(a_prime)
        + loss.entropy_coeff * policy_entropy(pi)
    )
    g = torch.cat(torch.autograd.grad(objective.sum(), [leaves[k] for k in keys]), -1)
    with torch.no_grad(), loss.target_actor_network_params.to_module(actor):
        average = actor.build_dist_from_params(actor.get_dist_params(obs.copy()).select(*keys))
    k_leaves = stats.detach().clone().requires_grad_(True)
    kl = policy_kl(average, actor.build_dist_from_params(k_leaves))
    k = torch.cat(torch.autograd.grad(kl.sum(), [k_leaves[key] for key in keys]), -1)
    # the projection onto kᵀz ≤ δ (eq. 12)
    scale = torch.clamp(((k * g).sum(-1) - delta) / (k * k).sum(-1), min=0.0)
    z = g - scale.unsqueeze(-1) * k
    phi = torch.cat([stats[key] for key in keys], -1)
    loss_objective = -(phi * z).sum(-1).mean()
    v_target = torch.clamp(rho, max=1.0) * (q_ret - q_det) + v
    loss_critic = 0.5 * ((q_ret - q) ** 2).mean() + 0.5 * ((v_target - value) ** 2).mean()
    return {
        "loss_objective": loss_objective,
        "loss_critic": loss_critic,
        "policy_objective": objective.detach().mean(),
        "kl_average": kl.detach().mean(),
        "trust_region_active": ((k * g).sum(-1) > delta).float().mean(),
        "rho_truncated": (rho > c).float().mean(),
        "bias_correction": correction.mean(),
        "q_retrace": q_ret.mean(),
    }


@pytest.mark.parametrize("closed_form", [True, False], ids=["closed_form", "autograd"])
@pytest.mark.parametrize("dist", DISTS)
def test_the_loss_and_its_gradients_are_algorithm_3_where_every_branch_acts(dist, closed_form):
    loss, batch = active_loss(dist, closed_form=closed_form)
    assert loss.closed_form == (closed_form and dist in ("beta", "gaussian"))
    spy = Spy(loss)
    params = [p for p in loss.parameters() if p.requires_grad]
    torch.manual_seed(11)
    ours = loss(batch)
    grads = torch.autograd.grad(ours["loss_objective"] + ours["loss_critic"], params)
    ref = algorithm3(loss, batch, spy.draws, spy.rng)
    ref_grads = torch.autograd.grad(ref["loss_objective"] + ref["loss_critic"], params)
    # every branch acts on this fixture (asserted, so that a new fixture cannot lose them)
    assert ours["trust_region_active"].item() >= 0.2
    assert 0 < ours["rho_truncated"].item() < 1
    assert ours["bias_correction"].item() > 1e-3
    assert ours["kl_average"].item() > 1e-3  # the average network is apart from the policy
    assert (
        batch["next", "terminated"].any()
        and (batch["next", "done"] & ~batch["next", "terminated"]).any()
    )
    for key, value in ref.items():
        torch.testing.assert_close(ours[key], value, rtol=1e-9, atol=1e-12, msg=key)
    scale = max(g.abs().max().item() for g in ref_grads)
    for ours_g, ref_g in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(ours_g, ref_g, rtol=1e-7, atol=1e-9 * scale)
    actor_grads = grads[: len(loss.trained_parameters()[0])]
    assert all(g.abs().max() > 0 for g in actor_grads)
