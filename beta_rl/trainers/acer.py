"""ACER (thesis §4.2, off-policy; Wang et al. 2016, Algorithm 3 for continuous actions): per
collected batch of segments, store them → one on-policy update → Poisson(r) off-policy updates
from replay → observation statistics → weights to the collector workers.

Every collected batch is one trajectory segment of ``algo.segment_length`` steps per copy of the
task. The paper ran 4 asynchronous workers that each learned on their own segments (A3C-style);
here the workers only act and the learner updates on the batch of all their segments,
synchronously (the batched equivalent that TorchRL's collectors support, as for SAC and A2C).

The replay buffer (TorchRL ``ReplayBuffer`` over a ``LazyTensorStorage`` of segments) holds the
behaviour policy's statistics and log-probs with each step, so importance ratios are computed
from them. Checkpoints also hold the buffer while it is at most ``checkpoint.replay_mb``
megabytes (0: never), so a resumed run replays the same data; a larger buffer is left out (said
once), and the resumed run refills it before replaying again (``algo.replay_start_frames``).
"""

from __future__ import annotations

import sys
from typing import Any, ClassVar

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import SoftUpdate

from beta_rl.envs import make_env
from beta_rl.errors import ConfigError
from beta_rl.models import RunningNorm
from beta_rl.objectives.acer import ACERLoss
from beta_rl.objectives.acer_fast import ACERFastUpdate
from beta_rl.policies import action_bounds
from beta_rl.trainers import checks
from beta_rl.trainers.common import mlp_actor_critic, num_workers
from beta_rl.trainers.loop import Algorithm, Metrics

__all__ = ["ACER", "build", "make_loss", "replay_bytes", "update_observation_statistics"]


def replay_bytes(buffer: ReplayBuffer) -> int:
    """Bytes a checkpoint of ``buffer`` takes: its storage is allocated whole at the first write,
    so this is the capacity times one segment's size (0 while empty)."""
    if len(buffer) == 0:
        return 0
    return int(buffer.storage[0:1].bytes()) * buffer.storage.max_size


def build(cfg: DictConfig, observation_spec, action_spec):
    """Actor, V and A networks (:func:`~beta_rl.trainers.common.mlp_actor_critic`, then the
    advantage MLP of the stochastic dueling network) and their shared observation norm."""
    nets, actor, value = mlp_actor_critic(cfg, observation_spec, action_spec)
    low, high = action_bounds(action_spec, cfg.dist.name)
    advantage = TensorDictModule(
        nets.advantage(low, high, list(cfg.algo.hidden)),
        in_keys=[*nets.in_keys, "action"],
        out_keys=["advantage"],
    )
    return actor, value, advantage, nets.norm


def update_observation_statistics(
    norm: RunningNorm, loss: ACERLoss, observation: torch.Tensor
) -> None:
    """Merge a batch into the running observation statistics and give the average policy network
    the new ones at once: it keeps its own copy, and a stale one would make the next batch's first
    update compute k = ∇φ KL(π_avg‖π) against another policy."""
    norm.update(observation)
    loss.sync_average_buffers()


def make_loss(cfg: DictConfig, actor, value, advantage) -> ACERLoss:
    """The ACER loss with the options of ``cfg.algo``."""
    algo = cfg.algo
    names = ("gamma", "lmbda", "truncation", "delta", "entropy_coeff")
    return ACERLoss(
        actor,
        value,
        advantage,
        num_samples=int(algo.sdn_samples),
        use_opc=bool(algo.use_opc),
        **{key: float(algo[key]) for key in names},
    )


class ACER(Algorithm):
    """One on-policy update per ``algo.segments_per_update`` segments of the batch, each followed
    by Poisson(``replay_ratio``) updates on segments sampled from replay."""

    counters: ClassVar[tuple[str, ...]] = ("updates",)
    # One intra-op thread: a one-segment update through 64-unit layers gains nothing from more,
    # and extra threads compete with the collector workers for the cores (benchmarks/RESULTS.md).
    threads: ClassVar[int | None] = 1

    @staticmethod
    def validate(cfg: DictConfig) -> None:
        if checks.get(cfg, "dist.name") == "beta_mixture":
            raise ConfigError(
                "algo=acer with dist=beta_mixture: ACER's trust region works on the gradients of "
                "the exact KL with respect to the distribution statistics, and a Beta mixture has "
                "only a bound on its KL; allowed with dist=beta_mixture: algo=ac, algo=trpo"
            )
        checks.workers(cfg)
        checks.number(cfg, "algo.gamma", 0.0, 1.0)
        checks.number(cfg, "algo.lmbda", 0.0, 1.0, open_low=False)
        checks.number(cfg, "algo.entropy_coeff", 0.0, open_low=False)
        checks.number(cfg, "replay_ratio", 0.0, open_low=False)
        for key in ("segment_length", "segments_per_update", "buffer_frames", "sdn_samples"):
            checks.integer(cfg, f"algo.{key}", 1)
        checks.integer(cfg, "algo.replay_start_frames", 0)
        for key in ("lr", "truncation", "delta", "max_grad_norm"):
            checks.number(cfg, f"algo.{key}", 0.0)
        checks.number(cfg, "algo.average_decay", 0.0, 1.0, open_low=False)
        checks.boolean(cfg, "algo.use_opc")
        checks.boolean(cfg, "algo.compile")

    def __init__(self, cfg: DictConfig, device: torch.device) -> None:
        super().__init__(cfg, device)
        algo = cfg.algo
        n_envs = num_workers(algo.num_workers) * int(algo.envs_per_worker)
        self.seg_len = int(algo.segment_length)
        self.frames_per_batch = n_envs * self.seg_len
        self.per_update = min(int(algo.segments_per_update), n_envs)
        self.replay_ratio = float(cfg.replay_ratio)
        self.replay_start = int(algo.replay_start_frames)
        self.max_grad_norm = float(algo.max_grad_norm)
        probe = make_env(cfg.env, num_envs=1, seed=int(cfg.seed))
        self.action_spec = probe.action_spec_unbatched
        self.actor, value, advantage, self.norm = build(
            cfg, probe.observation_spec, self.action_spec
        )
        probe.close()
        self.loss = make_loss(cfg, self.actor, value, advantage).to(device)
        # TorchRL's target updater, registered with the loss; its step is the fast update's
        # soft_update (the same lerp), so it is not called.
        self.average = SoftUpdate(self.loss, eps=float(algo.average_decay))
        loss = self.loss
        self.actor_params = [
            p for p in loss.actor_network_params.values(True, True) if p.requires_grad
        ]
        self.critic_params = [
            p
            for params in (loss.value_network_params, loss.advantage_network_params)
            for p in params.values(True, True)
            if p.requires_grad
        ]
        # One Adam for the whole network (policy, V and A), hence one algo.lr.
        self.optim = torch.optim.Adam(self.actor_params + self.critic_params, lr=float(algo.lr))
        self.optimizers = {"optim": self.optim}
        # The update (issue 19): ACERFastUpdate computes ACERLoss.forward's losses and gradients
        # over plain tensors (tests/test_acer_fast.py: the same to 1e-5), then clipping, the NaN
        # guard (check_finite, naming this iteration), Adam, the soft update and the buffer sync.
        self.fast = ACERFastUpdate(
            self.loss,
            self.optim,
            average_decay=float(algo.average_decay),
            max_grad_norm=self.max_grad_norm,
            check=self.check_finite,
            compile=bool(algo.get("compile", False)),
        )
        capacity = max(n_envs, int(algo.buffer_frames) // self.seg_len)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device), batch_size=self.per_update
        )
        self.updates = 0
        self._replay_noted = False  # the buffer outgrew checkpoint.replay_mb (said once)

    def _step(self, segments) -> Metrics:
        """One gradient update on ``segments``, then the average policy network's
        (:class:`~beta_rl.objectives.acer_fast.ACERFastUpdate`; the policy and the critics are
        clipped apart: the critic's gradient grows with the returns' scale and, clipped
        together, would shrink the policy's step with it)."""
        return {f"acer/{k}": v for k, v in self.fast(segments).items()}

    def update(self, batch) -> list[Metrics]:
        batch = batch.reshape(-1, batch.shape[-1])  # [envs, time]: one segment per copy
        data = batch.select(*self.loss.in_keys).to(self.device)
        self.buffer.extend(data)
        infos, replays = [], 0
        for chunk in data.split(self.per_update, 0):  # each on-policy update, then its replays
            infos.append(self._step(chunk))
            if self.replay_ratio > 0 and len(self.buffer) * self.seg_len >= self.replay_start:
                for _ in range(int(torch.poisson(torch.tensor(self.replay_ratio)).item())):
                    infos.append(self._step(self.buffer.sample()))
                    replays += 1
        self.updates += len(infos)
        update_observation_statistics(self.norm, self.loss, data["observation"])
        self.collector.update_policy_weights_()
        return [*infos, {"acer/replay_updates_per_batch": float(replays)}]

    def extra_state(self) -> dict[str, Any]:
        """The replay buffer, while it fits ``checkpoint.replay_mb``."""
        limit = float(self.cfg.checkpoint.replay_mb) * 2**20
        size = replay_bytes(self.buffer)
        if 0 < size <= limit:
            return {"replay": self.buffer.state_dict()}
        if size > limit > 0 and not self._replay_noted:
            self._replay_noted = True
            print(
                f"beta-rl: the replay buffer ({size / 2**20:.0f} MB) exceeds "
                f"checkpoint.replay_mb={self.cfg.checkpoint.replay_mb}: checkpoints from now on "
                "hold no replay (a resumed run refills it)",
                file=sys.stderr,
            )
        return {"replay": None}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        if state.get("replay") is not None:
            self.buffer.load_state_dict(state["replay"])
