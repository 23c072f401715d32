"""Networks: random RBF features (thesis §4.1), MLPs, and linear read-outs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP

from beta_rl.arguments import MODEL_OPTIONS, MODELS
from beta_rl.errors import ConfigError

__all__ = [
    "ActionValueMLP",
    "Chain",
    "ConvEncoder",
    "MODEL_OPTIONS",
    "Networks",
    "ObservationEncoder",
    "RBFFeatures",
    "RunningNorm",
    "linear_readout",
    "mlp",
]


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
    """A(s, a): a network of the observation's features and the action rescaled to [−1, 1].

    ACER's advantage stream of the stochastic dueling network (Wang et al. 2016, §3.3). The
    action is rescaled with the action bounds (centre c, half-range h: (a − c)/h), so that every
    task feeds the network inputs of the same scale; leading batch dimensions are free.

    Args:
        encoder: the observation's features (:class:`RunningNorm` for a vector observation, an
            :class:`ObservationEncoder` with an image entry), reading every observation input.
        net: maps ``features + action_dim`` inputs to 1 output.
        low, high: the action bounds, shape ``[action_dim]``.
    """

    def __init__(self, encoder: nn.Module, net: nn.Module, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.encoder = encoder
        self.net = net
        self.register_buffer("center", ((high + low) / 2).clone())
        self.register_buffer("half_range", ((high - low) / 2).clone())

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        *obs, action = inputs
        a = (action - self.center) / self.half_range
        # ACER asks A(s, uᵢ) for several actions per state, the observations broadcast over the
        # samples as stride-0 views (TensorDict.expand): encode each state once, not per sample.
        lead = _broadcast_dims(obs)
        features = self.encoder(*(x[(0,) * lead] for x in obs))
        features = features.expand(*a.shape[:-1], features.shape[-1])
        return self.net(torch.cat([features, a], dim=-1))


def _broadcast_dims(tensors: Sequence[torch.Tensor]) -> int:
    """How many leading dimensions every tensor holds as a stride-0 (expanded) view."""
    lead = min(x.dim() for x in tensors)
    for x in tensors:
        k = 0
        while k < lead and x.stride(k) == 0 and x.shape[k] > 1:
            k += 1
        lead = min(lead, k)
    return lead


class ConvEncoder(nn.Module):
    """A small CNN for an image observation ``[*, C, H, W]`` → ``[*, features]`` (``model=conv``).

    ReLU convolutions then a ReLU linear layer, as the maze-navigation networks of Mnih et al.
    2016 that the thesis cites for the ATV task (§4.3), scaled down to a 20 × 20 input.
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        channels: Sequence[int] = (16, 32),
        kernels: Sequence[int] = (4, 3),
        strides: Sequence[int] = (2, 2),
        features: int = 128,
    ) -> None:
        super().__init__()
        if not (len(channels) == len(kernels) == len(strides) >= 1):
            raise ConfigError(
                f"model.channels={list(channels)}, model.kernels={list(kernels)}, "
                f"model.strides={list(strides)}: need lists of the same length >= 1"
            )
        layers: list[nn.Module] = []
        c_in = image_shape[0]
        for c, k, st in zip(channels, kernels, strides, strict=True):
            layers += [nn.Conv2d(c_in, c, k, st), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            try:
                flat = self.conv(torch.zeros(1, *image_shape)).shape[-1]
            except RuntimeError:
                raise ConfigError(
                    f"model.kernels={list(kernels)}, model.strides={list(strides)}: too large for "
                    f"a {list(image_shape)} image"
                ) from None
        self.linear = nn.Sequential(nn.Linear(flat, features), nn.ReLU())
        self.image_shape = tuple(image_shape)
        self.out_features = features

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        lead = image.shape[: image.dim() - 3]
        x = self.conv(image.reshape(-1, *self.image_shape))
        return self.linear(x).reshape(*lead, self.out_features)


class ObservationEncoder(nn.Module):
    """Features of an observation with an image entry: the running-normalized vector
    ``observation`` concatenated with the image's encoding (flattened, or a :class:`ConvEncoder`).
    """

    def __init__(self, norm: RunningNorm, image: nn.Module) -> None:
        super().__init__()
        self.norm = norm
        self.image = image

    def forward(self, observation: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.norm(observation), self.image(image)], dim=-1)


class Chain(nn.Sequential):
    """``nn.Sequential`` whose first module takes several inputs (one per observation key)."""

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        modules = iter(self._modules.values())  # not self[1:]: that builds a Sequential per call
        x = next(modules)(*inputs)
        for module in modules:
            x = module(x)
        return x


class Networks:
    """Builds the networks of a task's observation layout.

    The observation is the vector entry ``observation`` (normalized by one :class:`RunningNorm`
    that every network shares, updated by the trainer) and at most one image entry ``[C, H, W]``
    (the ATV's ``local_map``). ``model="mlp"`` flattens the image beside the vector;
    ``model="conv"`` encodes it with a :class:`ConvEncoder`, one per network (a TRPO step must
    move the policy's parameters only). The tanh MLP of the algorithm (``hidden``) follows.

    Args:
        observation_spec: the environment's (batched) observation spec.
        model: ``"mlp"`` or ``"conv"``.
        options: ``model="conv"``'s :class:`ConvEncoder` arguments (``channels``, ``kernels``,
            ``strides``, ``features``); ``"mlp"`` has none.
        batch_dims: how many leading batch dimensions the spec has.
    """

    def __init__(
        self,
        observation_spec: TensorSpec,
        model: str = "mlp",
        options: Mapping[str, Any] | None = None,
        batch_dims: int = 1,
    ):
        if model not in MODELS:
            raise ConfigError(f"model={model}; allowed: {', '.join(MODELS)}")
        self.options = dict(options or {})
        for key, value in self.options.items():
            if key not in MODEL_OPTIONS[model]:
                allowed = ", ".join(f"model.{o}" for o in MODEL_OPTIONS[model]) or "none"
                raise ConfigError(
                    f"model.{key}={value}: model={model} has no option {key}; "
                    f"allowed options: {allowed}"
                )
        self.model = model
        shapes = {k: tuple(observation_spec[k].shape[batch_dims:]) for k in observation_spec.keys()}  # noqa: SIM118
        if "observation" not in shapes or len(shapes["observation"]) != 1:
            raise ConfigError(
                f"the task's observation entries {shapes} need a vector entry 'observation'"
            )
        # Other entries (RewardSum's episode_reward, StepCounter's step_count) are not inputs.
        images = {k: v for k, v in shapes.items() if len(v) == 3}
        if len(images) > 1:
            raise ConfigError(
                f"the task's image observations {images}: allowed: at most one [C, H, W] image"
            )
        self.obs_dim = shapes["observation"][0]
        self.image_key, self.image_shape = next(iter(images.items()), (None, None))
        if model == "conv" and self.image_key is None:
            raise ConfigError("model=conv needs an image observation (env=atv); allowed: model=mlp")
        self.in_keys = ["observation"] + ([self.image_key] if self.image_key else [])
        self.norm = RunningNorm(self.obs_dim)

    def encoder(self) -> tuple[nn.Module, int]:
        """A new encoder of the observation inputs (sharing the norm) and its output width."""
        if self.image_key is None:
            return self.norm, self.obs_dim
        if self.model == "conv":
            image: nn.Module = ConvEncoder(self.image_shape, **self.options)
            width = image.out_features
        else:
            image = nn.Flatten(-3)
            width = int(torch.Size(self.image_shape).numel())
        return ObservationEncoder(self.norm, image), self.obs_dim + width

    def trunk(self, out_features: int, hidden: list[int], out_scale: float = 1.0) -> nn.Module:
        """encoder → tanh MLP with ``out_features`` outputs, reading ``in_keys``."""
        encoder, width = self.encoder()
        return Chain(encoder, mlp(width, out_features, hidden, out_scale))

    def advantage(
        self, action_spec_low: torch.Tensor, action_spec_high: torch.Tensor, hidden: list[int]
    ) -> ActionValueMLP:
        """A(s, a) reading ``in_keys + ["action"]``."""
        encoder, width = self.encoder()
        dim = action_spec_low.shape[-1]
        return ActionValueMLP(
            encoder, mlp(width + dim, 1, hidden), action_spec_low, action_spec_high
        )
