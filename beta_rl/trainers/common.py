"""Pieces every training loop shares: progress bar, episode statistics, deterministic evaluation."""

from __future__ import annotations

import sys

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from tqdm import tqdm

from beta_rl.policies import param_keys

__all__ = ["Progress", "episode_metrics", "evaluate", "policy_metrics"]


class Progress:
    """A tqdm bar over environment frames showing the latest training and evaluation returns."""

    def __init__(self, total_frames: int) -> None:
        self._bar = tqdm(
            total=total_frames,
            unit="frames",
            unit_scale=True,
            dynamic_ncols=True,
            mininterval=1.0,
            file=sys.stderr,
        )
        self._post: dict[str, str] = {}

    def update(self, frames: int) -> None:
        self._bar.update(frames)

    def set_return(self, value: float | None) -> None:
        if value is not None:
            self._post["return"] = f"{value:.1f}"
            self._bar.set_postfix(self._post, refresh=False)

    def set_eval(self, value: float) -> None:
        self._post["eval"] = f"{value:.1f}"
        self._bar.set_postfix(self._post, refresh=False)

    def close(self) -> None:
        self._bar.close()


def episode_metrics(batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """Returns and lengths of the episodes that ended in a collected batch (RewardSum/StepCounter)."""
    done = batch["next", "done"].squeeze(-1)
    return {
        "returns": batch["next", "episode_reward"].squeeze(-1)[done].detach().cpu(),
        "lengths": batch["next", "step_count"].squeeze(-1)[done].detach().cpu(),
    }


def policy_metrics(batch: TensorDictBase, dist: str) -> dict[str, float]:
    """Batch means of the distribution parameters: α and β, or μ and σ."""
    k1, k2 = param_keys(dist)
    names = ("alpha", "beta") if dist == "beta" else ("mu", "sigma")
    return {
        f"policy/{names[0]}": batch[k1].mean().item(),
        f"policy/{names[1]}": batch[k2].mean().item(),
    }


@torch.no_grad()
def evaluate(env: EnvBase, actor, max_steps: int) -> float:
    """Mean return of the first episode of every copy in ``env`` under the deterministic policy
    (``deterministic_sample``: the mean action), each run for at most ``max_steps`` steps."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(max_steps, actor, break_when_any_done=False, auto_cast_to_device=True)
    reward = td["next", "reward"].squeeze(-1)
    done = td["next", "done"].squeeze(-1).int()
    first_episode = (done.cumsum(-1) - done) == 0
    return (reward * first_episode).sum(-1).mean().item()
