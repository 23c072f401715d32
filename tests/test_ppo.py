"""PPO (algo=ppo, beta_rl/trainers/ppo.py): TorchRL's ClipPPOLoss against the clipped objective
computed by hand with every distribution, end-to-end updates, resume, bad input, learning."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from beta_rl import build
from beta_rl.checkpoint import load_checkpoint
from beta_rl.distributions import policy_entropy
from beta_rl.errors import ConfigError
from beta_rl.loggers import read_metrics
from beta_rl.train import train, validate
from beta_rl.trainers.ppo import PPO
from tests.conftest import compose_config, run_cli

DISTS = ["beta", "gaussian", "tanh_normal", "truncated_normal", "beta_mixture"]
TINY = (
    "algo=ppo",
    "logger=none",
    "algo.num_workers=1",  # in this process: these tests are about the update (workers: TRPO's)
    "algo.envs_per_worker=2",
    "algo.frames_per_batch=64",
    "algo.minibatch_size=32",
    "algo.epochs=2",
    "total_frames=128",
    "eval.episodes=1",
    "log_interval_frames=64",  # a log line per batch
    "env=pendulum",
    "algo.compile=false",  # the compiled step: its own tests below
)


@pytest.mark.parametrize(
    "dist", [*DISTS, "gaussian_action"], ids=lambda d: d.replace("gaussian_action", "gauss-clip2")
)
def test_ppo_trains_with_every_distribution(tmp_path, dist):
    """Two batches end to end: every metric finite, the KL and the clip fraction in range, the
    learning rate annealed, a checkpoint written."""
    extra = (
        ("dist=gaussian", "dist.clip=action") if dist == "gaussian_action" else (f"dist={dist}",)
    )
    summary = train(compose_config(*TINY, *extra), tmp_path)
    assert summary["frames"] == 128
    series = read_metrics(tmp_path)
    for key in ("loss/objective", "loss/critic", "policy/entropy", "ppo/kl", "ppo/grad_norm"):
        values = [v for _, v in series[key]]
        assert len(values) == 2 and all(torch.isfinite(torch.tensor(values))), (key, values)
    assert all(0 <= v <= 1 for _, v in series["ppo/clip_fraction"])
    assert all(v >= -1e-6 for _, v in series["ppo/kl"])  # an analytic KL, or a bound on one
    assert [v for _, v in series["ppo/lr"]] == pytest.approx([3e-4, 1.5e-4])  # 2 batches
    assert (tmp_path / "checkpoints" / "last.pt").exists()


def _batch(algo: PPO, n: int = 64) -> TensorDict:
    """A collected-looking batch: the actor's own samples, with a synthetic advantage and
    target, and the critic's values at collection."""
    obs = torch.randn(n, 3)
    with torch.no_grad():
        td = algo.actor(TensorDict({"observation": obs}, [n]))
        td = algo.loss.critic_network(td)
    td["advantage"] = torch.randn(n, 1)
    td["value_target"] = torch.randn(n, 1)
    return td


@pytest.mark.parametrize("dist", DISTS)
def test_clip_objective_matches_hand_computation(dist):
    """ClipPPOLoss's entries equal −E[min(r·Â, clip(r, 1−ε, 1+ε)·Â)], c_V·E[(V − V^tgt)²] and
    −c_H·H with H from the project's policy_entropy (the same noise where it is a sample
    estimate), on a batch where some ratios are clipped."""
    cfg = compose_config(
        *TINY,
        f"dist={dist}",
        "algo.normalize_advantage=false",
        "algo.entropy_coeff=0.01",
    )
    torch.manual_seed(0)
    algo = build.algorithm(cfg)
    td = _batch(algo)
    with torch.no_grad():  # move the policy so that the ratios leave [1 − ε, 1 + ε]
        for p in algo.loss.actor_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    torch.manual_seed(1)
    out = algo.loss(td.clone())
    dist_new = algo.actor.get_dist(td.select("observation"))
    ratio = (dist_new.log_prob(td["action"]) - td["action_log_prob"]).exp()
    adv = td["advantage"].squeeze(-1)
    eps = 0.2
    expected = -torch.minimum(ratio * adv, ratio.clamp(1 - eps, 1 + eps) * adv).mean()
    clipped = ((ratio < 1 - eps) | (ratio > 1 + eps)).float().mean()
    assert 0 < clipped < 1
    torch.testing.assert_close(out["loss_objective"], expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["clip_fraction"], clipped)
    value = algo.loss.critic_network(td.select("observation").clone())["state_value"]
    torch.testing.assert_close(
        out["loss_critic"], 0.5 * ((value - td["value_target"]) ** 2).mean(), rtol=1e-5, atol=1e-6
    )
    torch.manual_seed(1)
    entropy = policy_entropy(dist_new).mean()
    torch.testing.assert_close(out["entropy"], entropy.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_entropy"], -0.01 * entropy, rtol=1e-5, atol=1e-6)


def _collected_minibatch(
    *overrides: str, seed: int = 0, fit_critic: bool = False
) -> tuple[PPO, TensorDict]:
    """A PPO on pendulum and 64 rows of a batch its collector gathered, with GAE's entries as
    ``update`` computes them; the actor and the critic then moved, so that ratios leave
    [1 − ε, 1 + ε] on both sides and values leave their clipping range. ``fit_critic``: the
    critic's output shifted by the mean error, so that some values are near their targets."""
    cfg = compose_config(*TINY, "algo.frames_per_batch=128", *overrides)
    torch.manual_seed(seed)
    algo = build.algorithm(cfg)
    collector = algo.make_collector(128, seed)
    batch = next(iter(collector))
    collector.shutdown()
    batch = batch.reshape(-1, batch.shape[-1])
    with torch.no_grad():
        algo.gae(batch)
        for p in algo.step.params:
            p.add_(0.3 * torch.randn_like(p))
        td = batch.reshape(-1)[:64].clone()
        if fit_critic:
            last = [m for m in algo.step.value.modules() if isinstance(m, torch.nn.Linear)][-1]
            last.bias += (td["value_target"] - algo.step.value(td["observation"])).mean()
    return algo, td


def _reference(algo: PPO, td: TensorDict) -> tuple[TensorDict, list[torch.Tensor], torch.Tensor]:
    """ClipPPOLoss on the minibatch: its outputs, the gradients of loss_objective + loss_critic +
    loss_entropy clipped by clip_grad_norm_, and the norm before clipping."""
    for p in algo.step.params:
        p.grad = None
    torch.manual_seed(1)  # the entropy's sample estimate, where there is one
    out = algo.loss(td.clone())
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    norm = torch.nn.utils.clip_grad_norm_(algo.step.params, algo.args["max_grad_norm"])
    grads = [p.grad.clone() for p in algo.step.params]
    for p in algo.step.params:
        p.grad = None
    return out, grads, norm


def _assert_step_matches(algo: PPO, td: TensorDict, step=None) -> TensorDict:
    """The minibatch step's losses, diagnostics, gradient norm and clipped gradients equal
    ClipPPOLoss's (float32 sums in another order: 1e-5)."""
    step = step or algo.step
    out, grads, norm = _reference(algo, td)
    tensors = step.tensors(td)
    torch.manual_seed(1)
    mine = step.losses(*tensors)
    for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx"):
        torch.testing.assert_close(mine[key], out[key], rtol=1e-5, atol=1e-6, msg=key)
    torch.testing.assert_close(mine["clip_fraction"], out["clip_fraction"])
    torch.manual_seed(1)
    clipped, metrics = step(tensors)
    torch.testing.assert_close(metrics[-1], norm, rtol=1e-5, atol=1e-6)
    for mine_g, ref_g in zip(clipped, grads, strict=True):
        torch.testing.assert_close(mine_g, ref_g, rtol=1e-4, atol=1e-6)
    return out


def _ratios(algo: PPO, td: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        dist = algo.step.dist([td["observation"]])
        return (dist.log_prob(td["action"]) - td["action_log_prob"]).exp()


@pytest.mark.parametrize("dist", [*DISTS, "gaussian_action"])
def test_minibatch_step_equals_clip_ppo_loss(dist):
    """On a collected batch, with every distribution (an entropy bonus on, so that its gradient
    counts; tanh_normal's a sample estimate): the plain-tensor step gives ClipPPOLoss's losses,
    diagnostics and clipped gradients. Ratios are clipped on both sides and the gradient norm is
    clipped."""
    extra = (
        ("dist=gaussian", "dist.clip=action") if dist == "gaussian_action" else (f"dist={dist}",)
    )
    algo, td = _collected_minibatch(*extra, "algo.entropy_coeff=0.01")
    ratio = _ratios(algo, td)
    assert (ratio < 0.8).any() and (ratio > 1.2).any() and ((ratio > 0.8) & (ratio < 1.2)).any()
    out = _assert_step_matches(algo, td)
    assert out["loss_entropy"] != 0


@pytest.mark.parametrize(
    "overrides",
    [
        ("algo.normalize_advantage=false", "algo.max_grad_norm=1000"),  # no clipping of the norm
        ("algo.clip_value=0.8",),
        ("algo.clip_value=0.8", "algo.loss_critic_type=l1"),
        ("algo.loss_critic_type=smooth_l1", "algo.critic_coeff=2.0"),
    ],
    ids=lambda o: ",".join(x.removeprefix("algo.") for x in o),
)
def test_minibatch_step_equals_clip_ppo_loss_with_each_option(overrides):
    """Each option that changes the computation, on a collected batch (Beta): the value
    clipping active on some values and not others, smooth L1 on both sides of 1, the gradient
    norm below its bound (not clipped) as well as above it."""
    smooth = "algo.loss_critic_type=smooth_l1" in overrides
    algo, td = _collected_minibatch("dist=beta", *overrides, fit_critic=smooth)
    out = _assert_step_matches(algo, td)
    if "algo.clip_value=0.8" in overrides:
        assert 0 < out["value_clip_fraction"] < 1
    if smooth:
        with torch.no_grad():
            gap = (algo.step.value(td["observation"]) - td["value_target"]).abs()
        assert (gap < 1).any() and (gap > 1).any()
    _, _, norm = _reference(algo, td)
    assert (norm < 1000) if "algo.max_grad_norm=1000" in overrides else (norm > 0.5)


def test_compiled_step_equals_the_eager_one_and_falls_back():
    """algo.compile=true: one compiled graph (no graph break: fullgraph) whose losses and
    clipped gradients equal ClipPPOLoss's; where the distribution cannot be traced as one graph
    (TorchRL's TruncatedNormal branches on data), a warning and the eager step."""
    algo, td = _collected_minibatch("dist=beta", "algo.compile=true", "algo.entropy_coeff=0.01")
    assert algo.step.compiled
    _assert_step_matches(algo, td)
    assert algo.step.compiled and algo.step._compiled_ran
    algo, td = _collected_minibatch("dist=truncated_normal", "algo.compile=true")
    with pytest.warns(RuntimeWarning, match="algo.compile=true failed"):
        algo.step(algo.step.tensors(td))
    assert not algo.step.compiled
    _assert_step_matches(algo, td)


def test_update_moves_the_collecting_actor_and_the_entropy_bonus_has_a_gradient():
    """The optimizer steps the very parameters the collector's actor and GAE's critic hold;
    with tanh_normal (no closed-form entropy) the bonus reaches the policy's parameters."""
    cfg = compose_config(*TINY, "dist=tanh_normal", "algo.entropy_coeff=1.0")
    torch.manual_seed(0)
    algo = build.algorithm(cfg)
    stepped = {id(p) for group in algo.optim.param_groups for p in group["params"]}
    held = [*algo.actor.parameters(), *algo.gae.value_network.parameters()]
    assert {id(p) for p in held} == stepped
    td = _batch(algo)
    out = algo.loss(td)
    out["loss_entropy"].backward()
    grads = [p.grad for p in algo.actor.parameters() if p.grad is not None]
    assert grads and sum(g.abs().sum() for g in grads) > 0
    before = [p.detach().clone() for p in algo.actor.parameters()]
    algo.optim.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, algo.actor.parameters(), strict=True))


def test_ppo_resume_continues_the_frame_count(tmp_path):
    base = (*TINY, "total_frames=256", "checkpoint.interval_frames=1")
    first = train(compose_config(*base[:-2], "total_frames=128"), tmp_path / "a")
    assert first["frames"] == 128
    ckpt = tmp_path / "a" / "checkpoints" / "last.pt"
    assert load_checkpoint(ckpt)["iteration"] == 2
    resumed = train(compose_config(*base, f"resume={ckpt}"), tmp_path / "b")
    assert resumed["frames"] == 256
    series = read_metrics(tmp_path / "b")
    assert [f for f, _ in series["train/frames"]] == [192, 256]
    # the annealing goes on from where it was: iterations 3 and 4 of 4
    assert [v for _, v in series["ppo/lr"]] == pytest.approx([1.5e-4, 0.75e-4])


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("algo.clip_epsilon=0", r"algo.clip_epsilon=0: must be > 0"),
        ("algo.epochs=0", r"algo.epochs=0: must be an integer >= 1"),
        ("algo.minibatch_size=1.5", r"algo.minibatch_size=1.5: must be an integer >= 1"),
        ("algo.lmbda=2", r"algo.lmbda=2: must be >= 0.0 and <= 1.0"),
        ("algo.entropy_coeff=-1", r"algo.entropy_coeff=-1: must be >= 0.0"),
        ("algo.clip_value=-0.1", r"algo.clip_value=-0.1: must be > 0"),
        ("algo.anneal_lr=maybe", r"algo.anneal_lr=maybe: must be true or false"),
        ("algo.loss_critic_type=huber", r"algo.loss_critic_type=huber; allowed: l2, smooth_l1, l1"),
        ("algo.lr=0", r"algo.lr=0: must be > 0"),
    ],
)
def test_bad_ppo_options_are_one_line_errors(override, message):
    with pytest.raises(ConfigError, match=message):
        validate(compose_config(*TINY, override))


def test_cli_bad_ppo_option_exits_2(tmp_path):
    result = run_cli("algo=ppo", "algo.epochs=0", "logger=none", cwd=tmp_path, timeout=120)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.strip().splitlines() if line]
    assert lines == ["beta-rl: error: algo.epochs=0: must be an integer >= 1"], result.stderr


@pytest.mark.slow
@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_ppo_solves_inverted_pendulum(tmp_path, dist):
    """Issue 16's check: PPO with either policy balances the pole for the whole 1000-step
    episode within 61,440 frames with the defaults (the learning rate annealed over those
    frames). About 2-3 minutes each on a quiet core: too long for the fast suite. With
    total_frames=200,000 both reached 1,000 at 24,576 frames on seed 0 and held it; with
    total_frames=24,576 the faster annealing left Beta at 394.)"""
    cfg = compose_config(
        "algo=ppo",
        "env=inverted_pendulum",
        f"dist={dist}",
        "total_frames=61440",
        "logger=none",
        "eval.interval_frames=10240",
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert evals[-1][1] == pytest.approx(1000.0), evals


def test_evaluation_reports_length_forward_velocity_and_distance_on_hopper():
    """Evaluation on Hopper-v5 (a real MuJoCo task): the episode lengths, the mean of the info's
    x_velocity and the distance equal those of the same deterministic episodes run with
    gymnasium directly, where the distance is the torso's change of x position (qpos[0])."""
    import gymnasium as gym
    import numpy as np

    from beta_rl.trainers.common import evaluate, make_eval_env

    cfg = compose_config(*TINY, "env=hopper", "dist=beta")
    torch.manual_seed(1)
    algo = build.algorithm(cfg)
    with torch.no_grad():  # a policy that moves and falls at different steps (39, 72, 115)
        for p in algo.step.params:
            p.add_(2.0 * torch.randn_like(p))
    env = make_eval_env(algo.env, 3, seed=7)
    got = evaluate(env, algo.actor, 1000)
    env.close()
    lengths, velocities, distances = [], [], []
    for i in range(3):
        ref = gym.make("Hopper-v5")
        obs, _ = ref.reset(seed=7 + i)
        x0, v, steps = float(ref.unwrapped.data.qpos[0]), [], 0
        for _ in range(1000):
            with torch.no_grad():
                mean = algo.step.dist([torch.as_tensor(obs, dtype=torch.float32)[None]]).mean
            action = np.clip(mean[0].numpy(), ref.action_space.low, ref.action_space.high)
            obs, _, terminated, truncated, info = ref.step(action)
            v.append(info["x_velocity"])
            steps += 1
            if terminated or truncated:
                break
        lengths.append(steps)
        velocities.append(np.mean(v))
        distances.append(float(ref.unwrapped.data.qpos[0]) - x0)
        ref.close()
    assert min(lengths) < 1000 and len(set(lengths)) > 1  # episodes that end, not all alike
    assert got["eval/episode_length"] == pytest.approx(np.mean(lengths))
    # float32 against float64 observations: chaotic steps part slightly (1e-3)
    assert got["eval/x_velocity"] == pytest.approx(np.mean(velocities), rel=1e-2)
    assert got["eval/distance"] == pytest.approx(np.mean(distances), rel=1e-2)
    assert abs(got["eval/distance"]) > 1e-3


def test_training_logs_the_evaluation_behaviour(tmp_path):
    """A run logs eval/episode_length beside eval/return, and eval/x_velocity and eval/distance
    on a locomotion task (Hopper) only; the pendulum has no forward velocity."""
    hopper = tmp_path / "hopper"
    train(compose_config(*TINY, "env=hopper", "logger=csv"), hopper)
    series = read_metrics(hopper)
    for key in ("eval/return", "eval/episode_length", "eval/x_velocity", "eval/distance"):
        assert [f for f, _ in series[key]] == [0, 128], key
    assert all(1 <= v <= 1000 for _, v in series["eval/episode_length"])
    pendulum = tmp_path / "pendulum"
    train(compose_config(*TINY, "logger=csv"), pendulum)
    series = read_metrics(pendulum)
    assert [v for _, v in series["eval/episode_length"]] == [200.0, 200.0]
    assert "eval/x_velocity" not in series and "eval/distance" not in series


@pytest.mark.slow
def test_ppo_beta_solves_inverted_double_pendulum(tmp_path):
    """PPO with the Beta policy at its defaults (compiled step) reaches 9,000 on
    InvertedDoublePendulum (of the task's ~9,360) within 400,000 frames, the learning rate
    annealed over them: on seed 0 it passed 9,000 at 221,184 frames and held 9,359 to the end
    (11 minutes on the loaded 2-core machine). With 300,000 it reached 9,358 at 276,480 frames
    but ended at 8,361, the faster annealing having slowed it; in this project's 1M-frame runs
    (docs/results/ppo.md) Beta passed 9,000 at 155,648-180,224 frames on seeds 0-2."""
    cfg = compose_config(
        "algo=ppo",
        "env=inverted_double_pendulum",
        "dist=beta",
        "total_frames=400000",
        "logger=csv",
        "eval.interval_frames=20000",
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert max(v for _, v in evals) >= 9000, evals
