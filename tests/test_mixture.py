"""The mixture-of-Betas policy (thesis §3.2's multimodal remark, Chapter 5's future work):
BetaMixture against scipy, its KL and entropy estimators, float32 at extreme parameters, the head
and actor, TRPO's Fisher-vector product, a bimodal bandit, and runs through the real CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import compose_config  # pytest puts tests/ on sys.path
from scipy import integrate, special, stats
from tensordict import TensorDict
from torch import nn
from torch.distributions import kl_divergence
from torchrl.data import Bounded
from torchrl.envs import ExplorationType, set_exploration_type

from beta_rl.distributions import BetaMixture, ScaledBeta
from beta_rl.errors import ConfigError
from beta_rl.policies import BetaHead, BetaMixtureHead, head_size, make_actor
from beta_rl.train import validate


def random_mixture(seed: int, batch: int = 5, k: int = 3, dim: int = 2, dtype=torch.float64):
    """Random logits, α, β in [1, 10] (the head's range, §4) and random bounds."""
    g = torch.Generator().manual_seed(seed)
    logits = 2 * torch.randn(batch, k, generator=g, dtype=dtype)
    a = 1 + 9 * torch.rand(batch, k, dim, generator=g, dtype=dtype)
    b = 1 + 9 * torch.rand(batch, k, dim, generator=g, dtype=dtype)
    low = -5 + 4 * torch.rand(dim, generator=g, dtype=dtype)
    high = low + 0.1 + 6 * torch.rand(dim, generator=g, dtype=dtype)
    return logits, a, b, low, high


def scipy_log_pdf(logits, a, b, low, high, x):
    """log Σₖ wₖ ∏_d beta.pdf((x − low)/(high − low); αₖ, βₖ)/(high − low), with scipy only."""
    w = special.softmax(logits.numpy(), axis=-1)  # [B, K]
    comp = stats.beta(
        a.numpy(), b.numpy(), loc=low.numpy(), scale=(high - low).numpy()
    )  # [B, K, d]
    log_pdf = comp.logpdf(x.numpy()[..., None, :]).sum(-1)  # [S, B, K]
    return special.logsumexp(log_pdf + np.log(w), axis=-1)


# --- the distribution against scipy ---------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_log_prob_and_moments_match_scipy(seed):
    logits, a, b, low, high = random_mixture(seed)
    d = BetaMixture(logits, a, b, low, high)
    x = d.sample((6,))
    assert x.shape == (6, 5, 2) and d.batch_shape == (5,) and d.event_shape == (2,)
    np.testing.assert_allclose(
        d.log_prob(x).numpy(), scipy_log_pdf(logits, a, b, low, high, x), rtol=1e-8
    )
    w = special.softmax(logits.numpy(), axis=-1)[..., None]
    comp = stats.beta(a.numpy(), b.numpy(), loc=low.numpy(), scale=(high - low).numpy())
    mean = (w * comp.mean()).sum(-2)
    var = (w * (comp.var() + comp.mean() ** 2)).sum(-2) - mean**2
    np.testing.assert_allclose(d.mean.numpy(), mean, rtol=1e-10)
    np.testing.assert_allclose(d.variance.numpy(), var, rtol=1e-8)
    # The deterministic action: the heaviest component's mean, inside the bounds.
    heaviest = logits.argmax(-1)
    np.testing.assert_allclose(
        d.deterministic_sample.numpy(), comp.mean()[np.arange(5), heaviest.numpy()]
    )
    assert ((d.deterministic_sample >= low) & (d.deterministic_sample <= high)).all()


def test_one_component_is_the_beta_policy_exactly():
    logits, a, b, low, high = random_mixture(7, k=1, dtype=torch.float32)
    m = BetaMixture(logits, a, b, low, high)
    s = ScaledBeta(a[:, 0], b[:, 0], low, high)
    x = s.sample((3,))
    assert torch.equal(m.log_prob(x), s.log_prob(x))
    assert torch.equal(m.entropy(), s.entropy())
    assert torch.equal(m.entropy_upper_bound(), s.entropy())
    assert torch.equal(m.deterministic_sample, s.deterministic_sample)
    assert torch.equal(m.mode, s.mode)
    torch.testing.assert_close(m.mean, s.mean)
    # KL: the bound is exact for K = 1, the Betas' closed form (scipy, float64).
    logits2, a2, b2, _, _ = random_mixture(8, k=1, dtype=torch.float32)
    kl = kl_divergence(m, BetaMixture(logits2, a2, b2, low, high))
    x1, y1, x2, y2 = (t[:, 0].double().numpy() for t in (a, b, a2, b2))
    ref = (
        special.betaln(x2, y2)
        - special.betaln(x1, y1)
        + (x1 - x2) * special.digamma(x1)
        + (y1 - y2) * special.digamma(y1)
        + (x2 - x1 + y2 - y1) * special.digamma(x1 + y1)
    ).sum(-1)
    np.testing.assert_allclose(kl.numpy(), ref, rtol=1e-5, atol=1e-6)


def test_samples_follow_the_mixture_jointly():
    torch.manual_seed(0)
    logits = torch.tensor([[0.3, -0.5, 1.0]])
    a = torch.tensor([[[2.0, 8.0], [9.0, 1.5], [4.0, 4.0]]])
    b = torch.tensor([[[7.0, 2.0], [1.5, 6.0], [4.0, 1.2]]])
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 5.0])
    d = BetaMixture(logits, a, b, low, high)
    x = d.sample((40000,))[:, 0].numpy()
    assert (x >= low.numpy()).all() and (x <= high.numpy()).all()
    w = torch.softmax(logits[0], -1).numpy()
    for i in range(2):  # each marginal: Σₖ wₖ Beta(αₖᵢ, βₖᵢ), a KS test against scipy's CDF
        parts = [
            stats.beta(a[0, k, i].item(), b[0, k, i].item(), loc=low[i].item(), scale=3.0 + 2 * i)
            for k in range(3)
        ]
        cdf = lambda v, parts=parts: sum(wk * p.cdf(v) for wk, p in zip(w, parts, strict=True))  # noqa: E731
        assert stats.kstest(x[:, i], cdf).pvalue > 1e-3
        hist, edges = np.histogram(x[:, i], bins=20, range=(low[i].item(), high[i].item()))
        expected = np.diff(cdf(edges))
        expected *= hist.sum() / expected.sum()
        assert stats.chisquare(hist, expected).pvalue > 1e-3
    # Joint components: the dimensions are correlated through the shared component label.
    means = stats.beta(a[0].numpy(), b[0].numpy(), loc=low.numpy(), scale=(high - low).numpy())
    m = means.mean()  # [K, d]
    cov = (w * m[:, 0] * m[:, 1]).sum() - (w * m[:, 0]).sum() * (w * m[:, 1]).sum()
    assert np.cov(x.T)[0, 1] == pytest.approx(cov, abs=0.02)
    assert abs(cov) > 0.2


def test_mode_is_the_highest_density_component_mode():
    # Well-separated components of unequal heights: the mixture's mode is the taller one's.
    logits = torch.tensor([[0.0, 0.5]], dtype=torch.float64)
    a = torch.tensor([[[3.0], [30.0]]], dtype=torch.float64)
    b = torch.tensor([[[30.0], [6.0]]], dtype=torch.float64)
    d = BetaMixture(logits, a, b, -1.0, 1.0)
    grid = torch.linspace(-1, 1, 200001, dtype=torch.float64)[:, None, None]
    best = grid[d.log_prob(grid).argmax(0)].item()
    assert d.mode.item() == pytest.approx(best, abs=1e-3)


# --- the KL bound and the entropy bounds ---------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_kl_bound_is_nonnegative_zero_at_identity_and_above_the_true_kl(seed):
    logits, a, b, low, high = random_mixture(seed, batch=4, k=3, dim=2)
    logits2, a2, b2, _, _ = random_mixture(seed + 50, batch=4, k=3, dim=2)
    p = BetaMixture(logits, a, b, low, high)
    q = BetaMixture(logits2, a2, b2, low, high)
    kl = kl_divergence(p, q)
    assert (kl >= 0).all()
    same = kl_divergence(p, BetaMixture(logits.clone(), a.clone(), b.clone(), low, high))
    assert same.abs().max().item() < 1e-12
    # The true KL by Monte Carlo with samples of p: the bound is above it.
    torch.manual_seed(seed)
    x = p.sample((100000,))
    ratio = p.log_prob(x) - q.log_prob(x)
    mc, se = ratio.mean(0), ratio.std(0) / np.sqrt(len(x))
    assert (kl >= mc - 4 * se).all(), (kl, mc)


def quad_entropy(d: BetaMixture) -> float:
    """−∫ π log π by quadrature, for a 1-D mixture with one batch element (scipy only)."""
    w = torch.softmax(d.logits[0], -1).numpy()
    lo, hi = d.low.item(), d.high.item()
    a, b = d.concentration1[0, :, 0].numpy(), d.concentration0[0, :, 0].numpy()
    parts = [stats.beta(ak, bk, loc=lo, scale=hi - lo) for ak, bk in zip(a, b, strict=True)]

    def integrand(v: float) -> float:
        p = sum(wk * part.pdf(v) for wk, part in zip(w, parts, strict=True))
        return -p * np.log(p) if p > 0 else 0.0

    return integrate.quad(integrand, lo, hi, limit=400, epsabs=1e-10)[0]


@pytest.mark.parametrize("seed", range(4))
def test_entropy_is_a_close_lower_bound_of_a_quadrature_reference(seed):
    logits, a, b, _, _ = random_mixture(seed, batch=1, k=3, dim=1)
    d = BetaMixture(logits, a, b, -2.0, 1.0)
    ref = quad_entropy(d)
    low, high = d.entropy().item(), d.entropy_upper_bound().item()
    assert low <= ref + 1e-9 <= high + 2e-9
    assert ref - low < 0.15  # in nats; the trivial bound Σ w H(pₖ) is off by up to H(w)
    floor = (torch.softmax(logits, -1) * d.component_distribution.entropy()).sum().item()
    assert low >= floor - 1e-12


def test_entropy_bounds_bracket_a_monte_carlo_reference_in_three_dimensions():
    torch.manual_seed(0)
    logits, a, b, low, high = random_mixture(11, batch=4, k=3, dim=3)
    d = BetaMixture(logits, a, b, low, high)
    x = d.sample((100000,))
    neg = -d.log_prob(x)
    mc, se = neg.mean(0), neg.std(0) / np.sqrt(len(x))
    assert (d.entropy() <= mc + 4 * se).all() and (d.entropy_upper_bound() >= mc - 4 * se).all()
    assert (mc - d.entropy() < 0.2).all()


def test_entropy_is_exact_for_identical_and_for_separated_components():
    a = torch.tensor([[[3.0], [3.0]]], dtype=torch.float64)
    b = torch.tensor([[[5.0], [5.0]]], dtype=torch.float64)
    logits = torch.tensor([[0.2, -1.0]], dtype=torch.float64)
    same = BetaMixture(logits, a, b, -1.0, 1.0)
    h1 = ScaledBeta(a[:, 0], b[:, 0], -1.0, 1.0).entropy()
    torch.testing.assert_close(same.entropy(), h1)
    torch.testing.assert_close(same.entropy_upper_bound(), h1)
    # Nearly disjoint supports: H = H(w) + Σ w H(pₖ).
    apart = BetaMixture(
        logits,
        torch.tensor([[[400.0], [4.0]]], dtype=torch.float64),
        torch.tensor([[[4.0], [400.0]]], dtype=torch.float64),
        -1.0,
        1.0,
    )
    w = torch.softmax(logits, -1)
    disjoint = -(w * w.log()).sum() + (w * apart.component_distribution.entropy()).sum()
    assert apart.entropy().item() == pytest.approx(disjoint.item(), abs=1e-6)
    assert quad_entropy(apart) == pytest.approx(disjoint.item(), abs=1e-4)


# --- float32 at extreme parameters (as tests/test_fuzz.py for the other distributions) -------------


def assert_finite_with_grads(value: torch.Tensor, params, what: str) -> None:
    assert torch.isfinite(value).all(), f"{what}: {(~torch.isfinite(value)).sum()} non-finite"
    grads = torch.autograd.grad(value.sum(), params, allow_unused=True, retain_graph=True)
    for g in grads:
        assert g is None or torch.isfinite(g).all(), f"{what}: non-finite gradient"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_stays_finite_at_extreme_parameters(seed):
    gen = torch.Generator().manual_seed(seed)
    n, k = 2048, 3
    low, high = torch.tensor([-2.0]), torch.tensor([3.0])

    def raw():
        logits = (torch.rand(n, k, generator=gen) * 60 - 30).requires_grad_()
        x = (torch.rand(n, k, 1, generator=gen) * 12 - 6).requires_grad_()
        y = (torch.rand(n, k, 1, generator=gen) * 12 - 6).requires_grad_()
        return logits, x, y

    def mixture(logits, x, y):  # α, β = 1 + 10^|x|: from 1 up to 1e6
        return BetaMixture(logits, 1 + 10 ** x.abs(), 1 + 10 ** y.abs(), low, high)

    params = raw()
    d = mixture(*params)
    u = torch.rand(n, 1, generator=gen) * 1.4 - 0.2  # inside, at and beyond the bounds
    act = low + (high - low) * u
    act[:64], act[64:128] = low, high
    assert_finite_with_grads(d.log_prob(act), params, "log_prob")
    assert_finite_with_grads(d.log_prob(d.sample()), params, "log_prob(sample)")
    assert_finite_with_grads(d.entropy(), params, "entropy")
    assert_finite_with_grads(d.entropy_upper_bound(), params, "entropy upper bound")
    other = mixture(*raw())
    assert_finite_with_grads(kl_divergence(d, other), params, "KL")
    kl = kl_divergence(other, d)
    assert (kl >= -1e-3 * (1 + kl.abs())).all(), "negative KL"
    for value in (d.mean, d.mode, d.deterministic_sample, d.sample()):
        assert torch.isfinite(value).all() and ((value >= low) & (value <= high)).all()


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match=r"\[\.\.\., K\] and \[\.\.\., K, action_dim\]"):
        BetaMixture(torch.zeros(4, 2), torch.ones(4, 3, 1) * 2, torch.ones(4, 3, 1) * 2)
    with pytest.raises(ValueError, match="same number K"):
        kl_divergence(
            BetaMixture(torch.zeros(1, 2), torch.ones(1, 2, 1) * 2, torch.ones(1, 2, 1) * 2),
            BetaMixture(torch.zeros(1, 3), torch.ones(1, 3, 1) * 2, torch.ones(1, 3, 1) * 2),
        )


# --- head, actor, TRPO ---------------------------------------------------------------------------

LOW, HIGH = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0])
SPEC = Bounded(low=LOW, high=HIGH, shape=(2,))


def test_head_size_and_layout():
    assert head_size("beta", 3) == 6
    assert head_size("beta_mixture", 3, {"components": 4}) == 4 * (1 + 6)
    assert head_size("beta_mixture", 2) == 2 * (1 + 4)  # conf/dist/beta_mixture.yaml's K = 2
    with pytest.raises(ConfigError, match=r"^dist.components=0: must be an integer >= 1$"):
        head_size("beta_mixture", 3, {"components": 0})
    x = torch.randn(7, 3 * (1 + 2 * 2))
    logits, a, b = BetaMixtureHead(3, 2)(x)
    assert logits.shape == (7, 3) and a.shape == b.shape == (7, 3, 2)
    torch.testing.assert_close(logits, x[:, :3])
    assert (a >= 1).all() and (b >= 1).all()
    # A zero input (a zero-initialized last layer) still gives K distinct components, spread
    # symmetrically about the centre; K = 1 is the Beta head itself.
    d = BetaMixture(*BetaMixtureHead(2, 1)(torch.zeros(1, 6)), -1.0, 1.0)
    means = d.component_distribution.mean[0, :, 0]
    assert means[0] < -0.2 and means[1] > 0.2 and means.sum().abs() < 1e-6
    x1 = torch.randn(5, 3)
    _, a1, b1 = BetaMixtureHead(1, 1)(x1)
    a_ref, b_ref = BetaHead()(x1[:, 1:])
    assert torch.equal(a1[:, 0], a_ref) and torch.equal(b1[:, 0], b_ref)
    with pytest.raises(ValueError, match="need K·\\(1 \\+ 2·d\\) = 15"):
        BetaMixtureHead(3, 2)(torch.zeros(1, 8))


def test_actor_writes_and_rebuilds_the_mixture():
    torch.manual_seed(0)
    actor = make_actor(nn.Linear(5, head_size("beta_mixture", 2)), SPEC, "beta_mixture")
    td = actor(TensorDict({"observation": torch.randn(64, 5)}, [64]))
    assert td["logits"].shape == (64, 2) and td["alpha"].shape == td["beta"].shape == (64, 2, 2)
    assert ((td["action"] >= LOW) & (td["action"] <= HIGH)).all()
    rebuilt = actor.get_dist(td.select("logits", "alpha", "beta", "observation"))
    assert isinstance(rebuilt, BetaMixture)
    torch.testing.assert_close(rebuilt.log_prob(td["action"]), td["action_log_prob"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.select("observation").clone())
    torch.testing.assert_close(det["action"], rebuilt.deterministic_sample)
    with pytest.raises(ConfigError, match=r"^dist.components=-1: must be an integer >= 1$"):
        make_actor(nn.Linear(5, 10), SPEC, "beta_mixture", components=-1)


# --- a bimodal bandit: what the mixture is for ----------------------------------------------------

MODE, WIDTH = 0.6, 0.1
GRID = torch.linspace(-1.0, 1.0, 4001)


def bumps(a: torch.Tensor) -> torch.Tensor:
    """Two equal narrow bumps at ±0.6 on [−1, 1], 0 between them."""
    return torch.exp(-((a - MODE) ** 2) / (2 * WIDTH**2)) + torch.exp(
        -((a + MODE) ** 2) / (2 * WIDTH**2)
    )


def train_bandit(dist: str, seed: int = 0, steps: int = 300, entropy_coeff: float = 0.1):
    """REINFORCE with a mean baseline and an entropy bonus on a state-independent actor (one
    constant observation, a zero-initialized linear layer: the trainers' initial policy).

    With the entropy bonus c (the trainers' ``entropy_coeff``, larger here) the best policy is
    π* ∝ exp(r/c), with a mode on each bump and half the mass on each. Without it any policy on
    either bump is optimal, and the mixture's weight drifts to whichever component sharpens first
    (seen: weights 1.0/0.0 after 300 steps)."""
    torch.manual_seed(seed)
    spec = Bounded(low=-torch.ones(1), high=torch.ones(1), shape=(1,))
    net = nn.Linear(1, head_size(dist, 1))
    nn.init.zeros_(net.weight)
    nn.init.zeros_(net.bias)
    actor = make_actor(net, spec, dist)
    optim = torch.optim.Adam(actor.parameters(), lr=0.1)
    obs = TensorDict({"observation": torch.ones(256, 1)}, [256])
    for _ in range(steps):
        with torch.no_grad():
            action = actor(obs.clone())["action"]
        reward = bumps(action).squeeze(-1)
        pi = actor.get_dist(obs.clone())
        loss = -(pi.log_prob(action) * (reward - reward.mean())).mean()
        loss = loss - entropy_coeff * pi.entropy().mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    with torch.no_grad():
        pi = actor.get_dist(obs[:1].clone())
        density = pi.log_prob(GRID[:, None, None]).exp()[:, 0]
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            det = actor(obs[:1].clone())["action"]

    def mass(where: torch.Tensor) -> float:
        return torch.trapezoid(density * where, GRID).item()

    return {
        "reward": mass(bumps(GRID)),  # E_π[r] by quadrature
        "left": mass(((GRID + MODE).abs() < 2 * WIDTH).float()),
        "right": mass(((GRID - MODE).abs() < 2 * WIDTH).float()),
        "deterministic_reward": bumps(det).item(),
    }


def test_a_two_component_mixture_covers_both_modes_a_single_beta_cannot():
    single = train_bandit("beta")
    mixture = train_bandit("beta_mixture")
    # A unimodal Beta (α, β ≥ 1) cannot hold much of both bumps: started symmetric, it flattens
    # to the uniform (α = β → 1), sitting between them with a low reward.
    assert min(single["left"], single["right"]) < 0.25
    assert single["reward"] < 0.35
    # The mixture puts a component on each bump, with substantial mass on both.
    assert min(mixture["left"], mixture["right"]) > 0.3
    assert mixture["left"] + mixture["right"] > 0.75
    assert mixture["reward"] > single["reward"] + 0.2
    # Its deterministic action (the heaviest component's mean) is on a bump, not between them.
    assert mixture["deterministic_reward"] > 0.8


# --- config and command line ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, message",
    [
        ("dist.components=0", "dist.components=0: must be an integer >= 1"),
        ("dist.components=-3", "dist.components=-3: must be an integer >= 1"),
        ("dist.components=two", "dist.components=two: must be an integer >= 1"),
        ("dist.components=1.5", "dist.components=1.5: must be an integer >= 1"),
    ],
)
def test_bad_components_raise_one_line_errors(override, message):
    with pytest.raises(ConfigError) as err:
        validate(compose_config("dist=beta_mixture", override))
    assert str(err.value) == message
    validate(compose_config("dist=beta_mixture", "dist.components=3.0"))  # a whole number


def test_acer_refuses_the_mixture():
    with pytest.raises(
        ConfigError, match=r"^algo=acer with dist=beta_mixture: .*algo=ac, algo=trpo$"
    ):
        validate(compose_config("algo=acer", "dist=beta_mixture"))
    for algo in ("ac", "trpo"):
        validate(compose_config(f"algo={algo}", "dist=beta_mixture"))


def test_cli_bad_components_is_one_line_with_exit_code_2(main, tmp_path):
    result = main(
        "dist=beta_mixture", "dist.components=0", "total_frames=10", f"hydra.run.dir={tmp_path}/run"
    )
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == ["beta-rl: error: dist.components=0: must be an integer >= 1"], result.stderr


@pytest.mark.parametrize(
    "args",
    [
        (
            "algo=ac",
            "env=pendulum",
            "total_frames=400",
            "algo.num_envs=2",
            "eval.interval_frames=200",
            "eval.episodes=1",
            "log_interval_frames=100",
        ),
        (
            "algo=trpo",
            "env=inverted_pendulum",
            "algo.num_workers=1",
            "algo.envs_per_worker=2",
            "algo.frames_per_batch=64",
            "total_frames=128",
            "eval.episodes=1",
            "algo.critic_epochs=1",
            "+env.kwargs={max_episode_steps: 50}",
        ),
    ],
    ids=["ac-pendulum", "trpo-inverted_pendulum"],
)
def test_cli_runs_with_the_mixture(main, tmp_path, args):
    run = tmp_path / "run"
    result = main("dist=beta_mixture", "logger=csv", *args, f"hydra.run.dir={run}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert any(line.startswith("beta-rl: done") for line in result.stdout.splitlines())
    metrics = (run / "metrics.csv").read_text()
    for key in ("eval/return", "policy/entropy", "policy/alpha", "policy/max_weight"):
        assert key in metrics, key
    if args[0] == "algo=trpo":
        rows = [line.split(",") for line in metrics.splitlines()[1:]]
        kls = [float(v) for _, m, v, _ in rows if m == "trpo/kl"]
        assert kls and all(0 <= kl <= 1.5 * 0.01 + 1e-6 for kl in kls)
