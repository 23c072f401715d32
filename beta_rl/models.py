"""Networks: random RBF features (thesis §4.1), MLPs, and linear read-outs."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.modules import MLP

__all__ = ["ActionValueMLP", "RBFFeatures", "RunningNorm", "linear_readout", "mlp"]


class RBFFeatures(nn.Module):
    """Random radial-basis-function features of a standardized state (thesis §4.1, ref. [36]).

    Random Fourier features (Rahimi & Recht 2007) approximating the RBF kernel
    k(x, y) = exp(−γ‖x − y‖²): for each bandwidth γ, ``components`` features
    φ(x) = √(2/n)·cos(W z + b), with z the standardized state, W ~ N(0, 2γ I) and b ~ U[0, 2π).
    The thesis' 400 features are 4 bandwidths × 100 components; its author used γ = 5, 2, 1, 0.5
    (the same construction as scikit-learn's ``RBFSampler``). Everything is fixed after
    construction (buffers, no parameters) and drawn from ``seed``.

    Args:
        obs_mean: mean of the observations used for standardization, shape ``[obs_dim]``.
        obs_std: their standard deviation, same shape (floored at 1e-6).
        bandwidths: the γ values.
        components: features per bandwidth.
        seed: seed of the random projection.
    """

    def __init__(
        self,
        obs_mean: torch.Tensor,
        obs_std: torch.Tensor,
        bandwidths: Sequence[float] = (5.0, 2.0, 1.0, 0.5),
        components: int = 100,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if components < 1 or not bandwidths or min(bandwidths) <= 0:
            raise ValueError(
                f"components={components}, bandwidths={list(bandwidths)}: need components >= 1 "
                "and at least one positive bandwidth"
            )
        obs_dim = obs_mean.shape[-1]
        gen = torch.Generator().manual_seed(seed)
        weights = [
            torch.randn(obs_dim, components, generator=gen) * (2.0 * g) ** 0.5 for g in bandwidths
        ]
        self.register_buffer("obs_mean", obs_mean.detach().float().clone())
        self.register_buffer("obs_std", obs_std.detach().float().clamp_min(1e-6).clone())
        self.register_buffer("weight", torch.cat(weights, dim=1))
        self.register_buffer(
            "offset", torch.rand(components * len(bandwidths), generator=gen) * 2 * torch.pi
        )
        self.register_buffer("norm", torch.tensor((2.0 / components) ** 0.5))

    @property
    def out_features(self) -> int:
        return self.weight.shape[1]

    @classmethod
    def from_samples(cls, observations: torch.Tensor, **kwargs) -> RBFFeatures:
        """Standardize with the mean and std of sample observations, shape ``[N, obs_dim]``."""
        observations = observations.reshape(-1, observations.shape[-1]).float()
        return cls(observations.mean(0), observations.std(0), **kwargs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = (obs - self.obs_mean) / self.obs_std
        return self.norm * torch.cos(z @ self.weight + self.offset)


def linear_readout(in_features: int, out_features: int) -> nn.Linear:
    """A linear layer initialized to zero: the initial policy is the head's output at 0 for every
    state (α = β = softplus(0) + 1 ≈ 1.69 for the Beta, μ at the centre for the Gaussian) and the
    initial value estimate is 0."""
    layer = nn.Linear(in_features, out_features)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class RunningNorm(nn.Module):
    """Standardize observations with running statistics, clipped to ±``clip``.

    modular_rl's ``ZFilter`` (the preprocessing of the thesis' TRPO runs, §4.2): z = (x − μ)/σ with
    μ, σ² the mean and variance of every observation seen so far, z clipped to [−5, 5]. The
    statistics are buffers, so they are saved with the model and sent to collector workers with
    the policy weights. The trainer calls :meth:`update` after each policy update, so that a batch
    is always evaluated with the statistics it was collected with.

    Args:
        size: the observation dimension.
        clip: the clipping bound (5, modular_rl).
    """

    def __init__(self, size: int, clip: float = 5.0) -> None:
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.zeros(()))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return ((obs - self.mean) / (self.var + 1e-8).sqrt()).clamp(-self.clip, self.clip)

    @torch.no_grad()
    def update(self, obs: torch.Tensor) -> None:
        """Merge the statistics of a batch ``[..., size]`` (Chan et al.'s parallel algorithm),
        in place so that every module sharing this one sees the new values."""
        x = obs.reshape(-1, obs.shape[-1]).to(self.mean)
        n = float(x.shape[0])
        if n == 0:
            return
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        new_mean = self.mean + delta * (n / total)
        m2 = self.var * self.count + batch_var * n + delta**2 * (self.count * n / total)
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / total)
        self.count.copy_(total)


def mlp(in_features: int, out_features: int, hidden: list[int], out_scale: float = 1.0) -> MLP:
    """A tanh MLP (TorchRL's ``MLP``) whose last layer's weights are scaled by ``out_scale``.

    A small ``out_scale`` (0.01 for policies, as in modular_rl) starts every state at nearly the
    same action distribution: the head's output at 0."""
    net = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden),
        activation_class=nn.Tanh,
    )
    last = [m for m in net.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(out_scale)
        last.bias.zero_()
    return net


class ActionValueMLP(nn.Module):
    """A(s, a): an MLP of the normalized observation and the action rescaled to [−1, 1].

    ACER's advantage stream of the stochastic dueling network (Wang et al. 2016, §3.3). The
    action is rescaled with the action bounds (centre c, half-range h: (a − c)/h), so that every
    task feeds the network inputs of the same scale; leading batch dimensions are free.

    Args:
        norm: the observation preprocessing (shared with the policy and V).
        net: maps ``obs_dim + action_dim`` inputs to 1 output.
        low, high: the action bounds, shape ``[action_dim]``.
    """

    def __init__(self, norm: nn.Module, net: nn.Module, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.norm = norm
        self.net = net
        self.register_buffer("center", ((high + low) / 2).clone())
        self.register_buffer("half_range", ((high - low) / 2).clone())

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        a = (action - self.center) / self.half_range
        return self.net(torch.cat([self.norm(obs), a], dim=-1))
