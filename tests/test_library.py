"""The algorithms as library objects: keyword arguments whose defaults are conf/algo/*.yaml's,
checked where they are used, ``learn``/``evaluate``/``save``/``load`` on the one loop, and the
minimal Python use of the docs."""

from __future__ import annotations

import inspect
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from beta_rl import ACER, PPO, TRPO, ActorCritic, make_env
from beta_rl.arguments import ALGORITHMS, DIST_OPTIONS, MODEL_OPTIONS
from beta_rl.build import CONFIG_KEYS, NOT_ARGUMENTS
from beta_rl.checks import ArgumentError
from beta_rl.errors import ConfigError
from beta_rl.trainers.loop import COMMON_ARGS

CONF = Path(__file__).resolve().parents[1] / "conf"
CLASSES = {"ac": ActorCritic, "trpo": TRPO, "acer": ACER, "ppo": PPO}


def _flatten(node: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        if isinstance(value, dict):
            out |= _flatten(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_the_class_defaults_are_the_configs(name):
    """One source: every key of conf/algo/<name>.yaml is an argument of the class with the same
    default (or the task's copies per batch), and every argument is a key the CLI can set."""
    cls = CLASSES[name]
    params = {
        p: v.default
        for p, v in inspect.signature(cls.__init__).parameters.items()
        if p not in (*COMMON_ARGS, "self") and v.kind is v.KEYWORD_ONLY
    }
    keys = {v: k for k, v in CONFIG_KEYS.items()}  # config key -> argument
    algo = OmegaConf.to_container(OmegaConf.load(CONF / "algo" / f"{name}.yaml"))
    root = OmegaConf.to_container(OmegaConf.load(CONF / "config.yaml"))
    config = {f"algo.{k}": v for k, v in _flatten(algo).items()}
    config |= {k: v for k, v in _flatten(root).items() if keys.get(k) in params}
    seen = set()
    for key, value in config.items():
        if key.startswith("algo.") and key.split(".")[1] in NOT_ARGUMENTS and key not in keys:
            continue
        argument = keys.get(key, key.removeprefix("algo."))
        assert argument in params, f"{key} is no argument of {cls.__name__}"
        default = params[argument]
        if isinstance(default, tuple):
            default = list(default)
        assert default == value, f"{cls.__name__}({argument}={default!r}), {key}: {value!r}"
        seen.add(argument)
    assert set(params) == seen, f"arguments without a config key: {set(params) - seen}"
    assert cls.ARGS is ALGORITHMS[name].checks and set(cls.ARGS) == set(params)
    assert ALGORITHMS[name].target == f"{cls.__module__}.{cls.__name__}" == algo["_target_"]


def test_the_light_tables_are_the_classes():
    from beta_rl.models import MODEL_OPTIONS as NETWORKS
    from beta_rl.policies import FAMILIES

    assert {name: f.options for name, f in FAMILIES.items()} == DIST_OPTIONS
    assert NETWORKS is MODEL_OPTIONS


def test_a_bad_value_is_found_without_importing_torch():
    """The CLI's check of a config (beta_rl.train.validate, as preflight runs it first) reads
    the built-in classes' checks from beta_rl.arguments: one line, before torch is imported."""
    code = (
        "import sys\n"
        "from hydra import compose, initialize_config_module\n"
        "def compose_config(*overrides):\n"
        "    with initialize_config_module('beta_rl.conf', version_base=None):\n"
        "        return compose('config', list(overrides))\n"
        "from beta_rl.errors import ConfigError\n"
        "from beta_rl.train import validate\n"
        "for case in [['seed=abc'], ['algo=ppo', 'algo.gamma=2'], ['dist=gaussian',\n"
        "             'dist.clip=x'], ['algo=acer', 'replay_ratio=-1'], ['algo=ac', 'env=atv']]:\n"
        "    try:\n"
        "        validate(compose_config(*case))\n"
        "    except ConfigError as err:\n"
        "        print(str(err).split(':')[0])\n"
        "print('torch' in sys.modules)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split("\n")[:-1] == [
        "seed=abc",
        "algo.gamma=2",
        "dist.clip=x; allowed",
        "replay_ratio=-1",
        "algo=ac with env=atv",
        "False",
    ]


def test_the_minimal_python_use_learns_evaluates_saves_and_loads(tmp_path):
    torch.manual_seed(0)
    algo = PPO(make_env("InvertedPendulum-v5", envs=4), dist="beta", lr=3e-4, compile=False)
    assert algo.learn(2048, eval_episodes=2) is algo
    assert algo.frames == 2048 and algo.iteration == 1
    assert [f for f, _ in algo.evaluations] == [0, 2048]
    assert algo.last_eval == algo.evaluations[-1][1]["eval/return"] > 0
    path = algo.save(tmp_path / "ppo.pt")
    again = PPO(make_env("InvertedPendulum-v5", envs=4), dist="beta", compile=False).load(path)
    assert (again.frames, again.iteration) == (2048, 1) and again.last_eval == algo.last_eval
    for a, b in zip(algo.loss.parameters(), again.loss.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    metrics = again.evaluate(episodes=2)
    assert set(metrics) == {"eval/return", "eval/episode_length"}
    again.learn(2048)  # the budget counts what it had: nothing left to do
    assert again.frames == 2048
    again.learn(4096, eval_episodes=2)  # and continues to a larger one
    assert again.frames == 4096


@pytest.mark.parametrize(
    "cls, kwargs, message",
    [
        (PPO, {"gamma": 2}, "gamma=2: must be > 0.0 and <= 1.0"),
        (PPO, {"loss_critic_type": "l3"}, "loss_critic_type=l3; allowed: l2, smooth_l1, l1"),
        (TRPO, {"frames_per_batch": 0}, "frames_per_batch=0: must be an integer >= 1"),
        (ACER, {"use_opc": "yes"}, "use_opc=yes: must be true or false"),
        (ACER, {"dist": "beta_mixture"}, "algo=acer with dist=beta_mixture: "),
        (ActorCritic, {"rbf_bandwidths": [1, -1]}, "rbf_bandwidths=[1, -1]: must be positive"),
        (PPO, {"dist": "gaussian", "dist_options": {"clip": "no"}}, "dist.clip=no; allowed:"),
        (PPO, {"seed": -1}, "seed=-1: must be an integer >= 0"),
        (PPO, {"device": "gpu"}, "device=gpu; allowed: auto, cpu, cuda, cuda:N, mps"),
    ],
)
def test_each_class_checks_its_own_arguments_with_one_line(cls, kwargs, message):
    with pytest.raises(ConfigError) as err:
        cls(make_env("Pendulum-v1"), **kwargs)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_an_argument_error_names_the_config_key_on_the_command_line():
    from beta_rl.train import validate
    from tests.conftest import compose_config

    for override, key in (("algo.gamma=2", "algo.gamma"), ("replay_ratio=-1", "replay_ratio")):
        with pytest.raises(ArgumentError) as err:
            validate(compose_config("algo=acer", override))
        assert err.value.name == key


def test_an_env_the_algorithms_cannot_copy_is_refused():
    from torchrl.envs import GymEnv

    with pytest.raises(TypeError, match="allowed: an env from beta_rl.make_env"):
        PPO(GymEnv("Pendulum-v1"))


ROOT = CONF.parent


def _py_blocks(path: Path) -> list[str]:
    """The ``py`` blocks of a page: the example that runs in ``make test-all`` (below), not in
    the docs' fast test of every ``python`` block."""
    return re.findall(r"```py\n(.*?)```", path.read_text(), flags=re.S)


EXAMPLE = _py_blocks(ROOT / "docs" / "getting-started.md")[0]


def test_the_readme_and_the_docs_show_the_example_that_is_tested():
    assert _py_blocks(ROOT / "README.md") == [EXAMPLE]
    assert len(EXAMPLE.strip().splitlines()) <= 10


@pytest.mark.slow
def test_the_ten_line_example_reaches_1000_on_inverted_pendulum(tmp_path):
    """The docs' example, run from the installed package in a directory without the project's
    config: no Hydra config written by the user."""
    result = subprocess.run(
        [sys.executable, "-c", EXAMPLE], cwd=tmp_path, capture_output=True, text=True, timeout=1800
    )
    assert result.returncode == 0, result.stderr[-3000:]
    score = float(result.stdout.split()[-1])
    assert math.isfinite(score) and score >= 1000, result.stdout
