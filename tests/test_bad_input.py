"""Bad input, tried as a new user would: every case is the real ``beta-rl`` command run against the
directory of a finished run. Each must print one line naming the value and what is allowed, exit
with code 2, show no traceback, and leave every file of that run as it was."""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import group_options, run_cli

# The finished run every case is pointed at.
TRPO = ["algo=trpo", "algo.num_workers=1", "algo.envs_per_worker=2", "algo.frames_per_batch=200"]

# (id, arguments, the error line after "beta-rl: error: "). {run}, {bad_map}, {truncated},
# {foreign} and {ckpt} are filled in with paths of the fixture below.
BAD_INPUT = [
    (
        "unknown-option",
        ["dist=nope"],
        f"dist=nope is not an option; allowed: {', '.join(group_options('dist'))}",
    ),
    (
        "unknown-option-in-a-sweep",
        ["-m", "env=pendulum,moon"],
        f"env=moon is not an option; allowed: {', '.join(group_options('env'))}",
    ),
    ("unknown-key", ["foo=1"], "foo=1: no such config key; to add a new one write +foo=1"),
    (
        "key-of-another-algorithm",
        ["algo=trpo", "algo.lr_actor=0.1"],
        "algo.lr_actor=0.1: no such config key; to add a new one write +algo.lr_actor=0.1",
    ),
    ("wrong-type-integer", ["seed=abc"], "seed=abc: must be an integer >= 0"),
    ("wrong-type-number", ["algo.lr_actor=fast"], "algo.lr_actor=fast: must be a number"),
    (
        "wrong-type-bool",
        ["algo=acer", "algo.use_opc=maybe"],
        "algo.use_opc=maybe: must be true or false",
    ),
    ("zero-budget", ["total_frames=0"], "total_frames=0: must be an integer >= 1"),
    ("negative-budget", ["total_frames=-1"], "total_frames=-1: must be an integer >= 1"),
    (
        "zero-batch",
        ["algo=trpo", "algo.frames_per_batch=0"],
        "algo.frames_per_batch=0: must be an integer >= 1",
    ),
    ("negative-replay-ratio", ["algo=acer", "replay_ratio=-2"], "replay_ratio=-2: must be >= 0.0"),
    (
        "bad-choice-value",
        ["dist=gaussian", "dist.clip=sideways"],
        "dist.clip=sideways; allowed: env, action",
    ),
    (
        "dist-does-not-fit-the-actions",
        ["env.id=CartPole-v1"],
        "dist=beta needs a bounded continuous action space; this environment's action spec is "
        "Categorical; allowed: environments with Box actions of finite bounds",
    ),
    (
        "missing-resume-path",
        ["algo=trpo", "resume={run}/nope.pt"],
        "resume={run}/nope.pt: no such checkpoint file; allowed: a path or auto",
    ),
    (
        "resume-path-is-a-directory",
        ["algo=trpo", "resume={run}"],
        "resume={run}: no such checkpoint file; allowed: a path or auto",
    ),
    (
        "truncated-checkpoint",
        ["algo=trpo", "resume={truncated}"],
        "resume={truncated}: not a readable checkpoint (RuntimeError)",
    ),
    (
        "foreign-checkpoint",
        ["algo=trpo", "resume={foreign}"],
        "resume={foreign}: not a beta-rl checkpoint (expected format beta-rl/1)",
    ),
    (
        "checkpoint-of-another-config",
        [*TRPO, "dist=gaussian", "resume={ckpt}"],
        "resume={ckpt}: the checkpoint was written with dist.name=beta, this run has "
        "dist.name=gaussian; allowed: the checkpoint's config, changing only total_frames, "
        "resume, device, log_interval_frames, eval, logger, checkpoint",
    ),
    (
        "bad-atv-map-file",
        ["algo=acer", "env=atv", "env.kwargs.map={bad_map}"],
        "env.kwargs.map={bad_map}: a float32 array of shape (3, 4); allowed: a 40 × 40 grid of "
        "numbers",
    ),
    ("unavailable-device", ["device=cuda:7"], None),  # filled in below: depends on the machine
    (
        "unknown-logger-mode",
        ["logger=wandb", "logger.mode=sometimes"],
        "logger.mode=sometimes; allowed: offline, online, disabled",
    ),
]


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> dict[str, Path]:
    """A finished TRPO run (metrics, checkpoints, .hydra record) and some bad files."""
    import cli

    root = tmp_path_factory.mktemp("bad_input")
    run = root / "run"
    argv, cwd = sys.argv, os.getcwd()
    sys.argv = ["beta-rl", *TRPO, "total_frames=400", "logger=csv", "eval.episodes=1"]
    sys.argv.append(f"hydra.run.dir={run}")
    os.chdir(root)
    try:
        cli.main()  # in this process, as the cases below: no start-up
    finally:
        sys.argv = argv
        os.chdir(cwd)
    ckpt = run / "checkpoints" / "last.pt"
    truncated = root / "truncated.pt"
    truncated.write_bytes(ckpt.read_bytes()[:1000])
    foreign = root / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    bad_map = root / "bad_map.npy"
    np.save(bad_map, np.zeros((3, 4), dtype=np.float32))
    return {
        "root": root,
        "run": run,
        "ckpt": ckpt,
        "truncated": truncated,
        "foreign": foreign,
        "bad_map": bad_map,
    }


def _expected(expected: str | None, paths: dict[str, str]) -> str:
    if expected is None:  # device=cuda:7
        if torch.cuda.is_available():
            pytest.skip("a CUDA machine: device=cuda:7 may exist")
        expected = "device=cuda:7: CUDA is not available here; allowed: auto, cpu"
    return expected.format(**paths)


def _assert_one_line_error(code: int, out: str, err: str, expected: str) -> None:
    """Exit code 2, exactly one line on stderr naming the value and what is allowed, no traceback."""
    assert code == 2, err[-2000:]
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines == [f"beta-rl: error: {expected}"], err[-2000:]
    assert "Traceback" not in out + err


def _run_dir(args: list[str], run: Path) -> list[str]:
    # Pointed at the finished run's directory (a sweep has its own): nothing of it may change.
    return [] if args[0] == "-m" else [f"hydra.run.dir={run}"]


@pytest.mark.parametrize(
    "args, expected", [c[1:] for c in BAD_INPUT], ids=[c[0] for c in BAD_INPUT]
)
def test_bad_input_gets_one_line_exit_code_2_and_loses_nothing(
    finished_run, args, expected, capsys, monkeypatch
):
    """The whole list through ``cli.main`` in this process (the console script's code, without
    a start-up per case); the test below runs a few through the installed command."""
    import cli

    paths = {k: str(v) for k, v in finished_run.items()}
    run = finished_run["run"]
    before = _digest(run)
    args = [a.format(**paths) for a in args]
    expected = _expected(expected, paths)
    monkeypatch.chdir(finished_run["root"])
    monkeypatch.setattr(sys, "argv", ["beta-rl", *args, *_run_dir(args, run)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        cli.main()
    out = capsys.readouterr()
    _assert_one_line_error(exit_.value.code, out.out, out.err, expected)
    assert _digest(run) == before


def test_a_model_that_does_not_fit_the_observations_loses_nothing(finished_run, main, tmp_path):
    run = tmp_path / "run"  # a copy: while this fails, it writes into the run it is pointed at
    shutil.copytree(finished_run["run"], run)
    before = _digest(run)
    result = main("algo=trpo", "model=conv", f"hydra.run.dir={run}", cwd=tmp_path)
    expected = "model=conv needs an image observation (env=atv); allowed: model=mlp"
    _assert_one_line_error(result.returncode, result.stdout, result.stderr, expected)
    assert _digest(run) == before


# One error Hydra reports, one the preflight check finds (the cases above cover the rest).
SUBPROCESS = ["unknown-option", "checkpoint-of-another-config"]


@pytest.mark.parametrize(
    "args, expected",
    [c[1:] for c in BAD_INPUT if c[0] in SUBPROCESS],
    ids=[c[0] for c in BAD_INPUT if c[0] in SUBPROCESS],
)
def test_the_installed_command_reports_bad_input_the_same_way(finished_run, args, expected):
    paths = {k: str(v) for k, v in finished_run.items()}
    run = finished_run["run"]
    before = _digest(run)
    args = [a.format(**paths) for a in args]
    result = run_cli(*args, *_run_dir(args, run), cwd=finished_run["root"], timeout=120)
    expected = _expected(expected, paths)
    _assert_one_line_error(result.returncode, result.stdout, result.stderr, expected)
    assert _digest(run) == before


def test_a_nan_action_given_to_the_atv_env_is_one_line_naming_what_is_allowed():
    from tensordict import TensorDict

    from beta_rl.envs import OffRoadEnv

    env = OffRoadEnv(batch_size=[2], seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[0.0, 5.0], [float("nan"), 5.0]])
    with pytest.raises(ValueError) as err:
        env.step(TensorDict(td, batch_size=[2]))
    message = str(err.value)
    assert "\n" not in message
    assert message == "OffRoad: NaN in the action; allowed: finite (steering rad, speed m/s) pairs"
