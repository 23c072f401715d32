"""The training loop of the simple actor-critic (thesis §4.1): collector → loss → update → log.

How updates are batched: the task runs as ``algo.num_envs`` copies in one process. Every
collector step gathers one transition from each copy, and each such batch of ``num_envs``
transitions gives one update: the mean of the per-transition 1-step TD actor-critic gradients
(one SGD step for the actor and one for the critic, each with its own learning rate). With
``num_envs=1`` this is the fully online actor-critic of §4.1; more copies average the same
estimator over more states, which lowers its variance and amortizes the per-call overhead.

Checkpoints (``<run_dir>/checkpoints/last.pt``, with the actor, the critic and their RBF
features, the optimizer, the RNG states, the counters and the logger's state) are written at
every evaluation and at the end: an update here is one environment step, far too short to
checkpoint after each.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import ValueOperator

from beta_rl.checkpoint import restore_training, save_training
from beta_rl.envs import make_env, max_episode_steps, observation_samples
from beta_rl.models import RBFFeatures, linear_readout
from beta_rl.objectives import ActorCriticLoss
from beta_rl.policies import head_size
from beta_rl.trainers.common import (
    GracefulStop,
    Progress,
    actor_from_config,
    check_rendering,
    ensure_finite,
    episode_metrics,
    evaluate,
    policy_metrics,
    record_video,
)

__all__ = ["train"]


def build(cfg: DictConfig, action_spec, obs_samples: torch.Tensor):
    """The RBF-linear actor and critic of §4.1 (features → one linear layer each)."""
    algo = cfg.algo
    features = RBFFeatures.from_samples(
        obs_samples,
        bandwidths=list(algo.rbf.bandwidths),
        components=int(algo.rbf.components),
        seed=int(cfg.seed),
    )
    action_dim = action_spec.shape[-1]
    actor = actor_from_config(
        cfg.dist,
        nn.Sequential(
            features, linear_readout(features.out_features, head_size(cfg.dist, action_dim))
        ),
        action_spec,
    )
    critic = ValueOperator(
        nn.Sequential(copy.deepcopy(features), linear_readout(features.out_features, 1)),
        in_keys=["observation"],
    )
    return actor, critic


def train(
    cfg: DictConfig,
    device: torch.device,
    logger,
    run_dir: Path,
    resume: dict | None = None,
    stop: GracefulStop | None = None,
) -> dict[str, float]:
    """Train the §4.1 actor-critic (from the checkpoint ``resume``, loaded, if given); returns
    the final evaluation return and the frame count. On a ``stop`` signal the step under way
    is finished, logged and checkpointed, then :class:`~beta_rl.errors.Stopped` is raised."""
    stop = stop or GracefulStop()
    algo = cfg.algo
    num_envs = int(algo.num_envs)
    if cfg.eval.video:
        check_rendering(cfg.env)
    env = make_env(cfg.env, num_envs=num_envs, seed=int(cfg.seed))
    eval_env = make_env(cfg.env, num_envs=int(cfg.eval.episodes), seed=int(cfg.seed) + 10_000)
    obs = observation_samples(env, int(algo.rbf.samples), int(cfg.seed))
    actor, critic = build(cfg, env.action_spec_unbatched, obs)
    bounds = (env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high)
    actor, critic = actor.to(device), critic.to(device)
    loss_module = ActorCriticLoss(
        actor,
        critic,
        gamma=float(algo.gamma),
        entropy_coeff=float(algo.entropy_coeff),
    )
    # Plain SGD, as in the classical linear actor-critic: a step on V(s) is proportional to the
    # TD error, so the semi-gradient TD(0) critic settles on values of any scale, and the actor's
    # step shrinks with the critic's error. Adam's per-weight normalised steps kept the TD
    # errors about 10x larger on Pendulum and drove the policy into a bound on some seeds.
    actor_params, critic_params = list(actor.parameters()), list(critic.parameters())
    max_grad_norm = float(algo.max_grad_norm)
    optim = torch.optim.SGD(
        [
            {"params": actor_params, "lr": float(algo.lr_actor)},
            {"params": critic_params, "lr": float(algo.lr_critic)},
        ]
    )
    optimizers = {"optim": optim}
    frames, iteration = 0, 0
    if resume is not None:
        counters = restore_training(resume, loss_module, optimizers, ("frames", "iteration"))
        frames, iteration = counters["frames"], counters["iteration"]
    iterations = max(0, math.ceil((int(cfg.total_frames) - frames) / num_envs))
    last_eval = float("nan")
    if iterations == 0:
        env.close()
        eval_env.close()
        return {"final_return": last_eval, "frames": frames}
    ckpt_path = Path(run_dir) / "checkpoints" / "last.pt"

    def checkpoint() -> None:
        counters = {"frames": frames, "iteration": iteration}
        extra = {"logger": logger.state_dict()}
        save_training(
            ckpt_path, cfg, loss_module, optimizers, counters, int(cfg.checkpoint.keep), extra
        )

    collector = Collector(
        env,
        actor,
        frames_per_batch=num_envs,
        total_frames=iterations * num_envs,
        env_device="cpu",
        policy_device=device,
        storing_device=device,
        auto_register_policy_transforms=False,
    )
    horizon = max_episode_steps(cfg.env)
    progress = Progress(frames + iterations * num_envs)
    progress.update(frames)
    log_every = max(1, int(cfg.log_interval_frames) // num_envs)
    eval_every = max(1, int(cfg.eval.interval_frames) // num_envs)
    last = iteration + iterations
    if frames == 0:
        last_eval = evaluate(eval_env, actor, horizon)  # the untrained policy: the curves' start
        logger.log({"eval/return": last_eval}, 0)
    finished: list = []
    stopping = False
    t0, frames0 = time.perf_counter(), frames
    try:
        for it, batch in enumerate(collector, start=iteration + 1):
            iteration = it
            frames += batch.numel()
            stopping = stop.requested and it < last  # read once: log, checkpoint, stop
            loss_td = loss_module(batch)
            loss = loss_td["loss_objective"] + loss_td["loss_entropy"] + loss_td["loss_critic"]
            optim.zero_grad(set_to_none=True)
            loss.backward()
            grad_norms = {
                name: torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
                for name, params in (("actor", actor_params), ("critic", critic_params))
            }
            ensure_finite({"loss": loss.detach(), **grad_norms}, iteration=it, checkpoint=ckpt_path)
            optim.step()
            finished.append(episode_metrics(batch))
            if it % log_every == 0 or it == last or stopping:
                now = time.perf_counter()
                metrics = {
                    "train/frames": frames,
                    "time/steps_per_second": (frames - frames0) / max(now - t0, 1e-9),
                    "loss/objective": loss_td["loss_objective"].item(),
                    "loss/critic": loss_td["loss_critic"].item(),
                    "loss/entropy": loss_td["loss_entropy"].item(),
                    "policy/entropy": loss_td["entropy"].item(),
                    "policy/advantage_abs": loss_td["advantage_abs"].item(),
                    "grad/actor_norm": grad_norms["actor"].item(),
                    "grad/critic_norm": grad_norms["critic"].item(),
                    **policy_metrics(batch, cfg.dist.name, bounds),
                }
                metrics.update(_merge(finished))
                finished.clear()
                t0, frames0 = now, frames
                logger.log(metrics, frames)
                progress.set_return(metrics.get("train/episode_return"))
            if it % eval_every == 0 or it == last:
                last_eval = evaluate(eval_env, actor, horizon)
                logger.log({"eval/return": last_eval}, frames)
                progress.set_eval(last_eval)
                checkpoint()
            progress.update(batch.numel())
            if stopping:  # GracefulStop: a checkpoint at this step, then Stopped below
                checkpoint()
                break
    finally:  # also on an error, so that the bar does not print after its message
        progress.close()
        collector.shutdown()
        eval_env.close()
    if stopping:
        raise stop.stopped(frames, run_dir)
    if cfg.eval.video:
        record_video(cfg.env, actor, Path(run_dir) / "eval.gif", horizon, int(cfg.seed) + 20_000)
    return {"final_return": last_eval, "frames": frames}


def _merge(chunks: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    returns = torch.cat([c["returns"] for c in chunks]) if chunks else torch.empty(0)
    if returns.numel() == 0:
        return {}
    lengths = torch.cat([c["lengths"] for c in chunks]).float()
    return {
        "train/episode_return": returns.mean().item(),
        "train/episode_length": lengths.mean().item(),
        "train/episodes": float(returns.numel()),
    }
