"""The ACER training loop (thesis §4.2, off-policy; Wang et al. 2016, Algorithm 3 for continuous
actions): collect segments → store → one on-policy update → Poisson(r) off-policy updates from
replay → observation statistics → push weights → log / evaluate / checkpoint.

Collection runs ``algo.num_workers`` processes (TorchRL's ``MultiSyncCollector``), each stepping
``algo.envs_per_worker`` copies of the task; every collected batch is one trajectory segment of
``algo.segment_length`` steps per copy. The paper ran 4 asynchronous workers that each learned on
their own segments (A3C-style); here the workers only act and the learner in the main process
updates on the batch of all their segments, synchronously, then pushes the weights back (the
batched equivalent that TorchRL's collectors support, as for SAC and A2C).

The replay buffer (TorchRL ``ReplayBuffer`` over a ``LazyTensorStorage`` of segments) holds the
behaviour policy's statistics and log-probs with each step, so importance ratios are computed
from them. An off-policy update samples as many segments as the on-policy batch has. Checkpoints
hold the model, the average policy network, the optimizer, the counters and the logger's state;
they also hold the replay buffer while it is at most ``checkpoint.replay_mb`` megabytes (0: never), so a
resumed run replays the same data; a larger buffer is left out (said once), and the resumed run
refills it before replaying again (``algo.replay_start_frames``).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import ValueOperator
from torchrl.objectives import SoftUpdate

from beta_rl.checkpoint import restore_training, save_training
from beta_rl.envs import make_env, max_episode_steps
from beta_rl.models import Networks, RunningNorm
from beta_rl.objectives.acer import ACERLoss
from beta_rl.policies import action_bounds, head_size
from beta_rl.trainers.common import (
    GracefulStop,
    Progress,
    actor_from_config,
    check_rendering,
    ensure_finite,
    episode_metrics,
    evaluate,
    make_collector,
    num_workers,
    policy_metrics,
    record_video,
)

__all__ = ["build", "make_loss", "train", "update_observation_statistics"]


@dataclass
class _Window:
    """Training statistics gathered between two log lines."""

    t0: float = field(default_factory=time.perf_counter)
    iterations: int = 0
    updates: int = 0
    replay_updates: int = 0
    sums: dict[str, float] = field(default_factory=dict)
    returns: list[float] = field(default_factory=list)
    lengths: list[float] = field(default_factory=list)

    def add(self, info: dict[str, float], replay: bool) -> None:
        """Count one gradient update and its diagnostics."""
        for k, v in info.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.updates += 1
        self.replay_updates += int(replay)


def replay_bytes(buffer: ReplayBuffer) -> int:
    """Bytes a checkpoint of ``buffer`` takes: its storage is allocated whole at the first write,
    so this is the capacity times one segment's size (0 while empty)."""
    if len(buffer) == 0:
        return 0
    return int(buffer.storage[0:1].bytes()) * buffer.storage.max_size


def build(cfg: DictConfig, observation_spec, action_spec):
    """Actor, V and A networks: observation encoders (``model``) sharing one ``RunningNorm``, then
    tanh MLPs of ``algo.hidden``."""
    hidden = list(cfg.algo.hidden)
    nets = Networks(cfg.model, observation_spec)
    action_dim = action_spec.shape[-1]
    actor = actor_from_config(
        cfg.dist,
        nets.trunk(head_size(cfg.dist, action_dim), hidden, out_scale=0.01),
        action_spec,
        nets.in_keys,
    )
    value = ValueOperator(nets.trunk(1, hidden), in_keys=nets.in_keys)
    low, high = action_bounds(action_spec, cfg.dist.name)
    advantage = TensorDictModule(
        nets.advantage(low, high, hidden),
        in_keys=[*nets.in_keys, "action"],
        out_keys=["advantage"],
    )
    return actor, value, advantage, nets.norm


def update_observation_statistics(
    norm: RunningNorm, loss: ACERLoss, observation: torch.Tensor
) -> None:
    """Merge a batch into the running observation statistics and give the average policy network
    the new ones at once: it keeps its own copy, and a stale one would make the next batch's first
    update compute k = ∇φ KL(π_avg‖π) against another policy (issue 17)."""
    norm.update(observation)
    loss.sync_average_buffers()


def make_loss(cfg: DictConfig, actor, value, advantage) -> ACERLoss:
    """The ACER loss with the options of ``cfg.algo``."""
    algo = cfg.algo
    return ACERLoss(
        actor,
        value,
        advantage,
        gamma=float(algo.gamma),
        lmbda=float(algo.lmbda),
        truncation=float(algo.truncation),
        delta=float(algo.delta),
        num_samples=int(algo.sdn_samples),
        entropy_coeff=float(algo.entropy_coeff),
        use_opc=bool(algo.use_opc),
    )


def train(
    cfg: DictConfig,
    device: torch.device,
    logger,
    run_dir: Path,
    resume: dict | None = None,
    stop: GracefulStop | None = None,
) -> dict[str, float]:
    """Train ACER (from the checkpoint ``resume``, loaded, if given); returns the final
    evaluation return and the frame count. On a ``stop`` signal the iteration under way is
    finished, logged and checkpointed, then :class:`~beta_rl.errors.Stopped` is raised.

    The learner runs with one intra-op thread (TorchRL's ``MultiSyncCollector`` already sets
    that when the workers fill the cores; this covers a one-worker run): a one-segment update
    through 64-unit layers gains nothing from a second thread, and with the other core busy a
    second thread made it about 40× slower on the 2 cores here (514 ms against 11 ms)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(cfg, device, logger, run_dir, resume, stop or GracefulStop())
    finally:
        torch.set_num_threads(threads)


def _train(
    cfg: DictConfig,
    device: torch.device,
    logger,
    run_dir: Path,
    resume: dict | None,
    stop: GracefulStop,
) -> dict[str, float]:
    algo = cfg.algo
    seed = int(cfg.seed)
    replay_ratio = float(cfg.replay_ratio)
    workers, per_worker = num_workers(algo.num_workers), int(algo.envs_per_worker)
    n_envs = workers * per_worker
    seg_len = int(algo.segment_length)
    frames_per_batch = n_envs * seg_len
    per_update = min(int(algo.segments_per_update), n_envs)
    if cfg.eval.video:
        check_rendering(cfg.env)
    probe = make_env(cfg.env, num_envs=1, seed=seed)
    actor, value, advantage, norm = build(cfg, probe.observation_spec, probe.action_spec_unbatched)
    probe.close()
    loss = make_loss(cfg, actor, value, advantage).to(device)
    average = SoftUpdate(loss, eps=float(algo.average_decay))
    actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_params = [
        p
        for params in (loss.value_network_params, loss.advantage_network_params)
        for p in params.values(True, True)
        if p.requires_grad
    ]
    optim = torch.optim.Adam(actor_params + critic_params, lr=float(algo.lr))
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(max(n_envs, int(algo.buffer_frames) // seg_len), device=device),
        batch_size=per_update,
    )
    optimizers = {"optim": optim}
    frames, iteration, updates = 0, 0, 0
    if resume is not None:
        counters = restore_training(resume, loss, optimizers, ("frames", "iteration", "updates"))
        frames, iteration, updates = (counters[k] for k in ("frames", "iteration", "updates"))
        if resume.get("replay") is not None:
            buffer.load_state_dict(resume["replay"])
    total = int(cfg.total_frames)
    iterations = max(0, math.ceil((total - frames) / frames_per_batch))
    last_eval = float("nan")
    if iterations == 0:
        return {"final_return": last_eval, "frames": frames}

    collector = make_collector(
        cfg.env,
        actor,
        workers=workers,
        envs_per_worker=per_worker,
        frames_per_batch=frames_per_batch,
        total_frames=iterations * frames_per_batch,
        seed=seed + iteration,
    )
    eval_env = make_env(cfg.env, num_envs=int(cfg.eval.episodes), seed=seed + 10_000)
    horizon = max_episode_steps(cfg.env)
    eval_every = max(1, int(cfg.eval.interval_frames) // frames_per_batch)
    log_every = max(1, int(cfg.log_interval_frames) // frames_per_batch)
    ckpt_every = int(cfg.checkpoint.every_iterations)
    ckpt_path = Path(run_dir) / "checkpoints" / "last.pt"
    replay_start = int(algo.replay_start_frames)
    max_grad_norm = float(algo.max_grad_norm)
    keys = loss.in_keys
    logged = [k for k in loss.out_keys if k != "loss_objective"]  # averaged per log line

    def update(batch) -> dict[str, float]:
        out = loss(batch)
        optim.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"]).backward()
        # Clipped apart: the critic's gradient grows with the returns' scale and, clipped
        # together, would shrink the policy's step with it.
        actor_norm = nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
        critic_norm = nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
        ensure_finite(
            {
                "loss_objective": out["loss_objective"],
                "loss_critic": out["loss_critic"],
                "grad_norm_actor": actor_norm,
                "grad_norm_critic": critic_norm,
            },
            iteration=iteration,
            checkpoint=ckpt_path,
        )
        optim.step()
        average.step()
        loss.sync_average_buffers()
        return {
            **{k: out[k].item() for k in logged},
            "grad_norm_actor": actor_norm.item(),
            "grad_norm_critic": critic_norm.item(),
        }

    replay_limit = float(cfg.checkpoint.replay_mb) * 2**20
    replay_note = []  # said once: the buffer outgrew checkpoint.replay_mb

    def checkpoint() -> None:
        counters = {"frames": frames, "iteration": iteration, "updates": updates}
        extra = {"logger": logger.state_dict(), "replay": None}
        size = replay_bytes(buffer)
        if 0 < size <= replay_limit:
            extra["replay"] = buffer.state_dict()
        elif size > replay_limit and replay_limit > 0 and not replay_note:
            replay_note.append(size)
            print(
                f"beta-rl: the replay buffer ({size / 2**20:.0f} MB) exceeds "
                f"checkpoint.replay_mb={cfg.checkpoint.replay_mb}: checkpoints from now on hold "
                "no replay (a resumed run refills it)",
                file=sys.stderr,
            )
        save_training(ckpt_path, cfg, loss, optimizers, counters, int(cfg.checkpoint.keep), extra)

    progress = Progress(total)
    progress.update(frames)
    if frames == 0:
        last_eval = evaluate(eval_env, actor, horizon)
        logger.log({"eval/return": last_eval}, 0)
    window = _Window()
    t_collect = time.perf_counter()
    stopping = False
    try:
        for batch in collector:
            t_update = time.perf_counter()
            batch = batch.reshape(-1, batch.shape[-1])  # [envs, time]: one segment per copy
            iteration += 1
            frames += batch.numel()
            stopping = stop.requested and frames < total  # read once: log, checkpoint, stop
            data = batch.select(*keys).to(device)
            buffer.extend(data)
            before = window.updates
            for chunk in data.split(per_update, 0):  # each on-policy update, then its replays
                window.add(update(chunk), replay=False)
                if replay_ratio > 0 and len(buffer) * seg_len >= replay_start:
                    for _ in range(int(torch.poisson(torch.tensor(replay_ratio)).item())):
                        window.add(update(buffer.sample()), replay=True)
            updates += window.updates - before
            update_observation_statistics(norm, loss, data["observation"])
            collector.update_policy_weights_()
            now = time.perf_counter()
            ep = episode_metrics(batch)
            window.returns += ep["returns"].tolist()
            window.lengths += ep["lengths"].tolist()
            window.iterations += 1
            progress.update(batch.numel())
            if iteration % log_every == 0 or frames >= total or stopping:
                n, elapsed = window.iterations, now - window.t0
                metrics = {
                    "train/frames": frames,
                    "train/updates": updates,
                    "time/steps_per_second": n * frames_per_batch / elapsed,
                    "time/updates_per_second": window.updates / elapsed,
                    "time/collect_s": t_update - t_collect,
                    "time/update_s": now - t_update,
                    "acer/replay_updates_per_batch": window.replay_updates / n,
                    **{f"acer/{k}": v / window.updates for k, v in window.sums.items()},
                    **policy_metrics(data, cfg.dist.name),
                }
                if window.returns:
                    metrics["train/episode_return"] = sum(window.returns) / len(window.returns)
                    metrics["train/episode_length"] = sum(window.lengths) / len(window.lengths)
                    progress.set_return(metrics["train/episode_return"])
                logger.log(metrics, frames)
                window = _Window()
            if iteration % eval_every == 0 or frames >= total:
                last_eval = evaluate(eval_env, actor, horizon)
                logger.log({"eval/return": last_eval}, frames)
                progress.set_eval(last_eval)
            if iteration % ckpt_every == 0 or frames >= total or stopping:
                checkpoint()
            if stopping:
                break
            t_collect = time.perf_counter()
    finally:
        progress.close()
        collector.shutdown()
        eval_env.close()
    if stopping:
        raise stop.stopped(frames, run_dir)
    if cfg.eval.video:
        record_video(cfg.env, actor, Path(run_dir) / "eval.gif", horizon, seed + 20_000)
    return {"final_return": last_eval, "frames": frames}
