"""The TRPO training loop (thesis §4.2, on-policy): collect → GAE → natural-gradient step →
critic fit → observation statistics → push weights → log / evaluate / checkpoint.

Collection runs ``algo.num_workers`` processes (TorchRL's ``MultiSyncCollector``), each stepping
``algo.envs_per_worker`` copies of the task as one batched environment, so that the per-call
cost of the policy is shared by many environments (1 worker: a plain ``Collector`` in
the main process). The learner runs in the main process.

The value function is a 64-64 tanh MLP fitted to the GAE value targets with Adam minibatch epochs
after each policy step. modular_rl fits it with L-BFGS on the whole batch; Adam minibatches cost
the same per sample whatever the batch size (50,000 frames on Humanoid) and are what current TRPO
implementations (Tianshou, sb3-contrib) use.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from omegaconf import DictConfig
from torchrl.modules import ValueOperator

from beta_rl.checkpoint import restore_training, save_training
from beta_rl.envs import make_env, max_episode_steps
from beta_rl.models import Networks
from beta_rl.objectives.trpo import TRPOLoss
from beta_rl.policies import head_size
from beta_rl.trainers.common import (
    GracefulStop,
    Progress,
    actor_from_config,
    check_rendering,
    diverged,
    ensure_finite,
    episode_metrics,
    evaluate,
    make_collector,
    num_workers,
    policy_metrics,
    record_video,
)

__all__ = ["build", "train"]


def build(cfg: DictConfig, observation_spec, action_spec):
    """Actor and critic: observation encoder (``model``; the ``RunningNorm`` shared) → 64-64 tanh
    MLP → head / value."""
    hidden = list(cfg.algo.hidden)
    nets = Networks(cfg.model, observation_spec)
    action_dim = action_spec.shape[-1]
    actor = actor_from_config(
        cfg.dist,
        nets.trunk(head_size(cfg.dist, action_dim), hidden, out_scale=0.01),
        action_spec,
        nets.in_keys,
    )
    critic = ValueOperator(nets.trunk(1, hidden), in_keys=nets.in_keys)
    return actor, critic, nets.norm


def train(
    cfg: DictConfig,
    device: torch.device,
    logger,
    run_dir: Path,
    resume: dict | None = None,
    stop: GracefulStop | None = None,
) -> dict[str, float]:
    """Train TRPO (from the checkpoint ``resume``, loaded, if given); returns the final
    evaluation return and the frame count. On a ``stop`` signal the iteration under way is
    finished and checkpointed, then :class:`~beta_rl.errors.Stopped` is raised."""
    stop = stop or GracefulStop()
    algo = cfg.algo
    seed = int(cfg.seed)
    workers, per_worker = num_workers(algo.num_workers), int(algo.envs_per_worker)
    n_envs = workers * per_worker
    steps = math.ceil(int(algo.frames_per_batch) / n_envs)  # time steps per env and batch
    frames_per_batch = steps * n_envs
    if cfg.eval.video:
        check_rendering(cfg.env)
    probe = make_env(cfg.env, num_envs=1, seed=seed)
    actor, critic, norm = build(cfg, probe.observation_spec, probe.action_spec_unbatched)
    probe.close()
    loss = TRPOLoss(
        actor,
        critic,
        max_kl=float(algo.max_kl),
        cg_iters=int(algo.cg_iters),
        cg_damping=float(algo.cg_damping),
        max_backtracks=int(algo.max_backtracks),
        accept_ratio=float(algo.accept_ratio),
        entropy_coeff=float(algo.entropy_coeff),
        gamma=float(algo.gamma),
        lmbda=float(algo.lmbda),
    ).to(device)
    critic_optim = torch.optim.Adam(critic.parameters(), lr=float(algo.critic_lr))
    optimizers = {"critic_optim": critic_optim}
    frames, iteration = 0, 0
    if resume is not None:
        counters = restore_training(resume, loss, optimizers, ("frames", "iteration"))
        frames, iteration = counters["frames"], counters["iteration"]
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
    # TorchRL's multi-process collector leaves this process one thread when the workers fill the
    # cores. Giving the learner its threads back (the workers of a synchronous collector wait
    # while it updates) was measured: Humanoid's training iterations fell from 1,361 to 705
    # frames/s on the 2 cores here, the idle threads spinning against the workers. Keep one.
    eval_env = make_env(cfg.env, num_envs=int(cfg.eval.episodes), seed=seed + 10_000)
    horizon = max_episode_steps(cfg.env)
    eval_every = max(1, int(cfg.eval.interval_frames) // frames_per_batch)
    ckpt_every = int(cfg.checkpoint.every_iterations)
    ckpt_path = Path(run_dir) / "checkpoints" / "last.pt"

    def checkpoint() -> None:
        save_training(
            ckpt_path,
            cfg,
            loss,
            optimizers,
            {"frames": frames, "iteration": iteration},
            keep=int(cfg.checkpoint.keep),
            extra={"logger": logger.state_dict()},
        )

    progress = Progress(total)
    progress.update(frames)
    if frames == 0:
        last_eval = evaluate(eval_env, actor, horizon)
        logger.log({"eval/return": last_eval}, 0)
    t_collect = time.perf_counter()
    stopping = False
    try:
        for batch in collector:
            t_update = time.perf_counter()
            batch = batch.reshape(-1, batch.shape[-1]).to(device)  # [envs, time]
            iteration += 1
            frames += batch.numel()
            stopping = stop.requested and frames < total  # read once: log, checkpoint, stop
            loss.compute_advantage(batch)
            flat = batch.reshape(-1)
            try:
                info = loss.policy_step(flat)
            except FloatingPointError:  # the surrogate's gradient (TRPOLoss checks it)
                raise diverged("the surrogate's gradient", iteration, ckpt_path) from None
            critic_loss = fit_critic(
                loss, critic_optim, flat, int(algo.critic_epochs), int(algo.critic_minibatch)
            )
            ensure_finite(
                {"trpo/kl": info.kl, "loss/critic": critic_loss},
                iteration=iteration,
                checkpoint=ckpt_path,
                parameters=loss.parameters(),
            )
            norm.update(flat["observation"])
            collector.update_policy_weights_()
            now = time.perf_counter()
            ep = episode_metrics(batch)
            metrics = {
                "train/frames": frames,
                "time/steps_per_second": batch.numel() / (now - t_collect),
                "time/collect_s": t_update - t_collect,
                "time/update_s": now - t_update,
                "loss/critic": critic_loss,
                "trpo/kl": info.kl,
                "trpo/improvement": info.improvement,
                "trpo/expected_improvement": info.expected_improvement,
                "trpo/line_search_steps": info.line_search_steps,
                "trpo/accepted": float(info.accepted),
                "trpo/cg_residual": info.cg_residual,
                "policy/entropy": info.entropy,
                **policy_metrics(flat, cfg.dist.name),
            }
            if ep["returns"].numel():
                metrics["train/episode_return"] = ep["returns"].mean().item()
                metrics["train/episode_length"] = ep["lengths"].float().mean().item()
            logger.log(metrics, frames)
            progress.update(batch.numel())
            progress.set_return(metrics.get("train/episode_return"))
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


def fit_critic(
    loss: TRPOLoss, optim: torch.optim.Optimizer, batch, epochs: int, minibatch: int
) -> float:
    """Adam minibatch epochs on (V(s) − V^target)²; returns the last epoch's mean loss."""
    # Index only what the critic loss reads: a TensorDict indexes every key it holds.
    batch = batch.select(*loss.critic_network.in_keys, loss.tensor_keys.value_target)
    n = batch.numel()
    last = 0.0
    for _ in range(epochs):
        perm = torch.randperm(n, device=batch.device)
        total, count = 0.0, 0
        for start in range(0, n, minibatch):
            value_loss = loss.loss_critic(batch[perm[start : start + minibatch]])
            optim.zero_grad(set_to_none=True)
            value_loss.backward()
            optim.step()
            total, count = total + value_loss.item(), count + 1
        last = total / max(count, 1)
    return last
