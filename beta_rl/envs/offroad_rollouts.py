"""Deterministic episodes of trained off-road policies, drawn (``beta-rl-report rollouts``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend


def atv_rollouts(
    run_dirs: Sequence[str | Path], out: str | Path, episodes: int = 3, seed: int = 123
) -> Path:
    """One row per run of the off-road task, one column per episode: a deterministic episode
    (mean action) of the policy in ``RUN_DIR/checkpoints/last.pt`` on procedural maps seeded
    ``seed, seed + 1, ...`` (the same maps for every run), drawn at its end with the path driven.
    The return of each episode is written in the figure."""
    import gymnasium as gym
    import torch
    from tensordict import TensorDict
    from torchrl.envs import ExplorationType, set_exploration_type

    from beta_rl import build
    from beta_rl.checkpoint import load_checkpoint
    from beta_rl.envs.offroad import GYM_ID

    fig = Figure(figsize=(2.6 * episodes, 2.9 * len(run_dirs)), dpi=100)
    axes = fig.subplots(len(run_dirs), episodes, squeeze=False)
    for row, run in zip(axes, run_dirs, strict=True):
        state = load_checkpoint(Path(run) / "checkpoints" / "last.pt")
        env_id = (state.get("config") or {}).get("env", {}).get("id")
        if env_id != GYM_ID:
            raise KeyError(f"{run}: env.id={env_id}; --rollouts draws the off-road task only")
        algo = build.from_checkpoint(state)  # the run's algorithm and trained networks
        actor, config = algo.actor, algo.config
        env = gym.make(GYM_ID, render_mode="rgb_array", **algo.env.kwargs)
        for e, ax in enumerate(row):
            obs, _ = env.reset(seed=seed + e)
            total, done = 0.0, False
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                while not done:
                    td = TensorDict({k: torch.as_tensor(v) for k, v in obs.items()})
                    obs, reward, terminated, truncated, _ = env.step(actor(td)["action"].numpy())
                    total, done = total + reward, terminated or truncated
            ax.imshow(env.render())
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"return {total:.1f}", fontsize=8)
            if e == 0:
                name = config["algo"]["name"]
                ratio = f" r={config['replay_ratio']}" if name == "acer" else ""
                ax.set_ylabel(
                    f"{name} {config['dist']['name']}{ratio} s{config['seed']}", fontsize=8
                )
        env.close()
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)
