"""The one training loop (beta_rl.trainers.loop): its schedule, the algorithm the config names,
the episode statistics and the KL fallback every algorithm shares."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D

from beta_rl.checkpoint import load_checkpoint
from beta_rl.distributions import ScaledBeta, policy_kl
from beta_rl.errors import ConfigError
from beta_rl.loggers import read_metrics
from beta_rl.train import train, validate
from beta_rl.trainers.actor_critic import ActorCritic
from beta_rl.trainers.loop import Window
from tests.conftest import compose_config

TINY_AC = (
    "algo.num_envs=4",
    "algo.rbf.samples=50",
    "logger=csv",
    "eval.episodes=1",
    "+env.kwargs={max_episode_steps: 12}",
    "checkpoint.keep=10",
)


class Recording(ActorCritic):
    """The actor-critic, logging the iteration of each update: an algorithm from outside the
    package, named only by the config."""

    def update(self, batch):
        return {"test/iteration": float(self.iteration), **super().update(batch)}


def test_the_schedule_of_logs_evaluations_and_checkpoints(tmp_path):
    """Batches of 4 frames: a log line every 2, an evaluation every 4, a checkpoint every 5
    batches (the intervals in frames rounded down to whole batches), and all three at the end."""
    cfg = compose_config(
        *TINY_AC,
        "algo._target_=tests.test_loop.Recording",
        "total_frames=44",
        "log_interval_frames=8",
        "eval.interval_frames=17",
        "checkpoint.interval_frames=20",
    )
    summary = train(cfg, tmp_path)
    assert summary["frames"] == 44
    series = read_metrics(tmp_path)
    assert [f for f, _ in series["train/frames"]] == [8, 16, 24, 32, 40, 44]
    # Each log line averages the updates since the previous one: iterations (1, 2), (3, 4), ...
    assert [v for _, v in series["test/iteration"]] == [1.5, 3.5, 5.5, 7.5, 9.5, 11.0]
    assert [f for f, _ in series["eval/return"]] == [0, 16, 32, 44]
    saved = sorted(p.name for p in (tmp_path / "checkpoints").glob("frames_*.pt"))
    assert saved == ["frames_0000000020.pt", "frames_0000000040.pt", "frames_0000000044.pt"]


def test_resume_continues_the_schedule_and_a_finished_run_does_nothing(tmp_path):
    base = (*TINY_AC, "log_interval_frames=4", "checkpoint.interval_frames=4")
    first = train(compose_config(*base, "total_frames=16"), tmp_path / "a")
    ckpt = tmp_path / "a" / "checkpoints" / "last.pt"
    assert first["frames"] == 16 and load_checkpoint(ckpt)["iteration"] == 4
    resumed = train(compose_config(*base, "total_frames=24", f"resume={ckpt}"), tmp_path / "b")
    assert resumed["frames"] == 24
    assert [f for f, _ in read_metrics(tmp_path / "b")["train/frames"]] == [20, 24]
    again = train(compose_config(*base, "total_frames=16", f"resume={ckpt}"), tmp_path / "c")
    # A finished run resumed trains nothing and returns the evaluation its checkpoint holds.
    assert again["frames"] == 16 and again["final_return"] == first["final_return"]
    assert math.isfinite(first["final_return"])


@pytest.mark.parametrize(
    "target", ["beta_rl.trainers.nope.Nope", "beta_rl.trainers.loop.Window", "torch.nn.Linear"]
)
def test_an_unknown_algorithm_class_is_a_one_line_error(target):
    with pytest.raises(ConfigError) as err:
        validate(compose_config(f"algo._target_={target}"))
    assert str(err.value) == (
        f"algo._target_={target}: not an algorithm; allowed: a subclass of "
        "beta_rl.trainers.loop.Algorithm (module.Class)"
    )


def _batch(rewards: list[float], done: list[bool], steps: list[int]) -> TensorDict:
    n = len(rewards)
    return TensorDict(
        {
            "next": {
                "done": torch.tensor(done).reshape(n, 1),
                "episode_reward": torch.tensor(rewards).reshape(n, 1),
                "step_count": torch.tensor(steps).reshape(n, 1),
            }
        },
        batch_size=[n],
    )


def test_the_window_averages_each_metric_over_its_own_updates_and_merges_the_episodes():
    window = Window({"updates": 10})
    window.add(_batch([1.0, 5.0], [True, False], [3, 9]), [{"a": 1.0}, {"a": 3.0}, {"b": 7.0}])
    window.add(_batch([2.0, 4.0], [False, True], [4, 5]), {"a": 5.0})
    out = window.summary({"updates": 13})
    assert out["a"] == 3.0 and out["b"] == 7.0
    assert out["train/episode_return"] == pytest.approx(2.5)  # episodes of returns 1 and 4
    assert out["train/episode_length"] == pytest.approx(4.0)
    assert out["train/episodes"] == 2 and out["train/updates"] == 13
    assert out["time/updates_per_second"] > 0
    empty = Window({})
    empty.add(_batch([1.0], [False], [1]), {})
    assert "train/episode_return" not in empty.summary({})


def test_policy_kl_is_analytic_where_registered_else_the_estimate_on_samples_of_p():
    p = ScaledBeta(torch.tensor([2.0, 3.0]), torch.tensor([4.0, 1.5]), -2.0, 2.0)
    q = ScaledBeta(torch.tensor([2.5, 2.0]), torch.tensor([3.0, 2.0]), -2.0, 2.0)
    assert torch.equal(policy_kl(p, q, samples=torch.zeros(2)), D.kl_divergence(p, q))
    tp = D.StudentT(3.0, torch.tensor([0.1, -0.3]), torch.tensor([0.5, 0.8]))  # no KL registered
    tq = D.StudentT(4.0, torch.tensor([0.0, 0.2]), torch.tensor([0.6, 0.7]))
    actions = torch.tensor([0.3, -0.2])
    assert torch.allclose(
        policy_kl(tp, tq, samples=actions), tp.log_prob(actions) - tq.log_prob(actions)
    )
    torch.manual_seed(0)
    drawn = policy_kl(tp, tq)
    torch.manual_seed(0)
    x = tp.sample()
    assert torch.allclose(drawn, tp.log_prob(x) - tq.log_prob(x))
