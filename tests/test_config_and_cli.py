"""Config composition, validation and the command line (``cli.main``, the checkout's thin entry to
:func:`beta_rl.cli.main`, in this process; the installed command once, with the default logger)."""

from __future__ import annotations

import sys

import pytest
from omegaconf import OmegaConf

from beta_rl.errors import ConfigError
from beta_rl.train import validate
from tests.conftest import compose_config, group_options

GROUPS = ("algo", "dist", "env", "logger", "model")


@pytest.mark.parametrize("override", [f"{g}={o}" for g in GROUPS for o in group_options(g)])
def test_every_group_option_composes_and_validates(override):
    # The default algo=ac reads a state vector; the ATV task needs a network that reads its map.
    cfg = compose_config(override, *(["algo=acer"] if override == "env=atv" else []))
    group, option = override.split("=")
    assert cfg[group].get("name", cfg[group].get("backend")) == option
    validate(cfg)


def test_defaults_are_the_papers_settings():
    cfg = compose_config()
    assert (cfg.algo.name, cfg.dist.name, cfg.env.name, cfg.logger.backend) == (
        "ac",
        "beta",
        "pendulum",
        "wandb",
    )
    assert cfg.logger.mode == "offline"
    assert cfg.algo.gamma == 0.995 and cfg.algo.entropy_coeff == 0.001  # thesis §4
    assert cfg.algo.rbf.components * len(cfg.algo.rbf.bandwidths) == 400  # §4.1
    assert cfg.device == "auto"
    assert cfg.threads == "auto"  # the job's share of the cores (beta_rl/threads.py)


@pytest.mark.parametrize(
    "override, message",
    [
        ("total_frames=-1", "total_frames=-1: must be an integer >= 1"),
        ("total_frames=0", "total_frames=0: must be an integer >= 1"),
        ("seed=abc", "seed=abc: must be an integer >= 0"),
        ("seed=1.5", "seed=1.5: must be an integer >= 0"),
        ("device=tpu", "device=tpu; allowed: auto, cpu, cuda, cuda:N, mps"),
        ("algo.lr_actor=-0.1", "algo.lr_actor=-0.1: must be > 0.0"),
        ("algo.gamma=1.5", "algo.gamma=1.5: must be > 0.0 and <= 1.0"),
        ("algo.max_grad_norm=0", "algo.max_grad_norm=0: must be > 0.0"),
        ("algo.normalize_advantage=1", "algo.normalize_advantage=1: must be true or false"),
        ("eval.episodes=0", "eval.episodes=0: must be an integer >= 1"),
        ("logger.backend=mlflow", "logger.backend=mlflow; allowed: wandb, csv, tensorboard, none"),
        ("threads=0", "threads=0: must be an integer >= 1 or auto"),
        ("threads=two", "threads=two: must be an integer >= 1 or auto"),
    ],
)
def test_bad_values_raise_one_line_errors(override, message):
    with pytest.raises(ConfigError) as err:
        validate(compose_config(override))
    assert str(err.value) == message


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["dist.sigma_init=0"], "dist.sigma_init=0: must be > 0.0"),
        (
            ["dist.sigma=tanh", "dist.sigma_init=1.0"],
            "dist.sigma_init=1.0: must be < 1 (σ/h) with sigma=tanh",
        ),
        (["dist.sigma=tanh", "dist.sigma_init=2"], "dist.sigma_init=2: must be > 0.0 and <= 1.0"),
    ],
)
def test_bad_gaussian_sigma_init_is_a_one_line_error(overrides, message):
    with pytest.raises(ConfigError) as err:
        validate(compose_config("dist=gaussian", *overrides))
    assert str(err.value) == message


def test_float_budgets_with_integral_values_are_accepted():
    validate(compose_config("total_frames=1e5"))  # 100000.0 is a whole number: accepted
    with pytest.raises(ConfigError, match=r"total_frames=1000.5: must be an integer >= 1"):
        validate(compose_config("total_frames=1000.5"))


SMOKE = {
    # One multirun per grid (Pendulum: its 200-step episodes end within the budget; MountainCar's
    # 999-step ones are cut to 100 so that its evaluations are as short).
    "every-dist": ["env=pendulum", "dist=beta,gaussian,tanh_normal,truncated_normal"],
    "mountaincar": ["env=mountaincar", "dist=beta", "+env.kwargs={max_episode_steps: 100}"],
    "gaussian-clip-action": ["env=pendulum", "dist=gaussian", "dist.clip=action"],
}


@pytest.mark.parametrize("grid", list(SMOKE.values()), ids=list(SMOKE))
def test_cli_smoke_runs_every_env_and_dist(main, tmp_path, grid):
    sweep = tmp_path / "sweep"
    result = main(
        "-m",
        "algo=ac",
        *grid,
        "total_frames=400",
        "algo.num_envs=2",
        "logger=csv",
        "eval.interval_frames=200",
        "eval.episodes=2",
        "log_interval_frames=160",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p for p in sweep.iterdir() if p.is_dir())
    summaries = [line for line in result.stdout.splitlines() if line.startswith("beta-rl: done")]
    assert len(runs) == len(summaries) == len(grid[1].split(","))
    for run in runs:
        cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
        assert any(f"run dir {run}" in line for line in summaries)
        assert (run / "learning_curve.png").stat().st_size > 1000
        metrics = (run / "metrics.csv").read_text()
        for key in (
            "train/frames",
            "time/steps_per_second",
            "loss/objective",
            "loss/critic",
            "policy/entropy",
            "eval/return",
        ):
            assert key in metrics, (run, key)
        # 200 steps per copy: Pendulum's 200-step episodes end (MountainCar's end at the goal or
        # at the 100 steps set above).
        assert "train/episode_return" in metrics
        assert ("policy/alpha" in metrics) == (cfg.dist.name == "beta")
        assert (run / "csv").is_dir()
        if "dist.clip=action" in grid:
            assert cfg.dist.clip == "action"


@pytest.mark.parametrize("logger, produced", [("wandb", "wandb"), ("tensorboard", "tensorboard")])
def test_cli_loggers_work_offline(cli, main, tmp_path, logger, produced):
    """wandb, the default logger, through the installed command; tensorboard in this process."""
    args = (f"logger={logger}", "total_frames=320", "eval.episodes=2", "eval.interval_frames=160")
    if logger == "wandb":
        result = cli(*args)
    else:
        result = main(*args, f"hydra.run.dir={tmp_path}/run", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    run = tmp_path / "run"
    assert (run / produced).is_dir() and any((run / produced).iterdir())
    assert "eval/return" in (run / "metrics.csv").read_text()
    if logger == "wandb":
        assert list((run / "wandb").glob("offline-run-*")), "wandb ran offline, no account needed"


def test_a_failing_multirun_job_does_not_stop_the_sweep(main, tmp_path):
    """seed=-1 fails validation; the jobs before and after it still run, the failure is one line,
    its traceback lands in the job's FAILED file, and the command exits with code 1."""
    sweep = tmp_path / "sweep"
    result = main(
        "-m",
        "algo=ac",
        "total_frames=200",
        "algo.num_envs=4",
        "eval.episodes=1",
        "logger=csv",
        "seed=0,-1,1",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 1, result.stderr[-2000:]
    failed = [line for line in result.stderr.splitlines() if "job failed" in line]
    assert len(failed) == 1 and "seed=-1: must be an integer >= 0" in failed[0]
    assert "1 job(s) of the sweep failed" in result.stderr.strip().splitlines()[-1]
    runs = {p.name.split("_", 1)[0]: p for p in sweep.iterdir() if p.is_dir()}
    assert (runs["1"] / "FAILED").exists() and not (runs["1"] / "learning_curve.png").exists()
    for ok in ("0", "2"):
        assert (runs[ok] / "learning_curve.png").exists()


def test_help_names_the_tool_and_shows_examples_before_the_groups(main):
    result = main("--help")
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert lines[0].startswith("beta-rl: the Beta policy for bounded continuous control")
    assert "powered by Hydra" not in result.stdout
    examples, groups = (
        lines.index("Examples:"),
        lines.index("== Configuration groups (GROUP=OPTION) =="),
    )
    assert examples < groups
    commands = [
        line.split("#")[0].split()[1:] for line in lines[examples + 1 : groups] if "beta-rl" in line
    ]
    assert len(commands) >= 5
    assert f"dist: {', '.join(group_options('dist'))}" in lines
    # The examples' single runs compose and validate (the sweeps, `--cfg` and resume aside).
    for args in commands:
        if args and not any(a.startswith(("-", "resume=", "hydra.")) for a in args):
            validate(compose_config(*args))


@pytest.mark.parametrize(
    "args, line",
    [
        (["foo=["], "foo=[: no viable alternative at input '['; allowed: Hydra's override grammar"),
        (["--cfg", "job", "dist=nope"], "dist=nope is not an option; allowed: "),
        (["-m", "foo=1,2"], "foo=1: no such config key; to add a new one write +foo=1"),
        (["algo.lr_actor=${nope}"], "algo.lr_actor: Interpolation key 'nope' not found"),
    ],
    ids=["override-syntax", "cfg-flag", "key-in-a-sweep", "interpolation"],
)
def test_hydras_errors_become_one_line_and_leave_no_directory(main, tmp_path, args, line):
    """Hydra reports these; the CLI maps its exception to one line, exit code 2, and a sweep
    that fails to compose leaves no sweep directory behind."""
    result = main(*args, f"hydra.run.dir={tmp_path}/run", cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    lines = [x for x in result.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"beta-rl: error: {line}"), result.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("overrides", [[], ["algo=trpo", "env=hopper"]], ids=["default", "trpo"])
def test_help_is_what_hydras_own_help_prints(capsys, monkeypatch, overrides):
    """``beta-rl --help`` fills the help template itself (Hydra reloads its config repository
    for each group it lists): the text is Hydra's ``app_help`` output, character for character."""
    import hydra

    from beta_rl import app

    monkeypatch.setattr(sys, "argv", ["beta-rl", "--help", *overrides])
    hydras = hydra.main(version_base=None, config_path="pkg://beta_rl.conf", config_name="config")
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:  # Hydra exits after printing the help
        hydras(app.run)()
    assert exit_.value.code in (None, 0)
    expected = capsys.readouterr().out
    app.main()
    ours = capsys.readouterr().out
    assert ours == expected and "== Configuration groups (GROUP=OPTION) ==" in ours
    assert f"dist: {', '.join(group_options('dist'))}" in ours.splitlines()
