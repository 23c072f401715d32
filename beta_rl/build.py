"""The factory layer: the composed config (``conf/``) in, library objects out.

This is the only module below the CLI and :mod:`beta_rl.train` that reads a ``DictConfig``.
Everything it builds takes typed keyword arguments with defaults: the task
(:class:`~beta_rl.envs.EnvFactory`), the algorithm (the class that ``algo._target_`` names,
e.g. :class:`~beta_rl.trainers.ppo.PPO`, with ``dist``, ``model`` and the ``algo`` group's keys as
its arguments), the logger (:class:`~beta_rl.loggers.RunLogger`) and the schedule of
:meth:`~beta_rl.trainers.loop.Algorithm.learn`.

The config's keys and the classes' arguments have the same names, with these exceptions:

==============================  ===================================================
config key                      argument
==============================  ===================================================
``algo.envs_per_worker``        ``make_env(envs=...)``: the copies of one batch
``algo.num_envs`` (ac)          the same
``algo.rbf.<key>`` (ac)         ``rbf_<key>``
``replay_ratio`` (acer)         ``replay_ratio``
``checkpoint.replay_mb`` (acer) ``checkpoint_replay_mb``
==============================  ===================================================

:func:`validate` runs every check of those classes on the config's values, before anything is
built or written, and names the config key in its one-line errors (``algo.gamma=2: ...``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from omegaconf import DictConfig, OmegaConf

from beta_rl import checks
from beta_rl.arguments import (
    ALGORITHMS,
    DIST_OPTIONS,
    LOGGERS,
    MODELS,
    check_dist_options,
    device_name,
)
from beta_rl.errors import ConfigError
from beta_rl.threads import job_threads

if TYPE_CHECKING:  # the objects this module builds import torch: each function imports its own
    from beta_rl.envs import EnvFactory
    from beta_rl.loggers import RunLogger
    from beta_rl.trainers.loop import Algorithm

__all__ = [
    "algorithm",
    "algorithm_args",
    "algorithm_class",
    "check_logger_settings",
    "check_task",
    "env_factory",
    "from_checkpoint",
    "learn_settings",
    "logger",
    "plain",
    "validate",
]

#: The config key of each argument not named ``algo.<argument>``.
CONFIG_KEYS = {
    "rbf_components": "algo.rbf.components",
    "rbf_bandwidths": "algo.rbf.bandwidths",
    "rbf_samples": "algo.rbf.samples",
    "replay_ratio": "replay_ratio",
    "checkpoint_replay_mb": "checkpoint.replay_mb",
}
#: ``algo`` keys that are not the algorithm's arguments: its name, its class, and the copies of
#: one batch (the task's ``envs``).
NOT_ARGUMENTS = ("name", "_target_", "envs_per_worker", "num_envs", "rbf")
_MISSING = object()
#: The built-in algorithms by ``algo._target_``: their checks without importing their classes.
_KNOWN = {a.target: a for a in ALGORITHMS.values()}


def plain(node: Any) -> Any:
    """A config node as plain Python containers (resolved), anything else as it is."""
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def _get(cfg: DictConfig, key: str, default: Any = _MISSING) -> Any:
    value = OmegaConf.select(cfg, key, default=_MISSING)
    if value is _MISSING:
        if default is _MISSING:
            raise ConfigError(f"{key} is missing from the config")
        return default
    return plain(value)


def algorithm_class(cfg: DictConfig) -> type[Algorithm]:
    """The :class:`~beta_rl.trainers.loop.Algorithm` that ``algo._target_`` names."""
    from hydra.utils import get_class

    from beta_rl.trainers.loop import Algorithm

    target = cfg.algo.get("_target_")
    try:
        cls = get_class(str(target))
    except Exception:  # Hydra wraps every import failure in its own error types
        cls = None
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise ConfigError(
            f"algo._target_={target}: not an algorithm; allowed: a subclass of "
            "beta_rl.trainers.loop.Algorithm (module.Class)"
        )
    return cls


def _parameters(cls: type[Algorithm]) -> dict[str, inspect.Parameter]:
    """The class's own keyword arguments (beside the ones of every algorithm)."""
    from beta_rl.trainers.loop import COMMON_ARGS

    params = inspect.signature(cls.__init__).parameters
    return {
        name: p
        for name, p in params.items()
        if name not in (*COMMON_ARGS, "self") and p.kind is p.KEYWORD_ONLY
    }


def algorithm_args(cfg: DictConfig) -> dict[str, Any]:
    """The algorithm's own keyword arguments from the config (those it leaves out keep the
    class's defaults), checked by the class (:meth:`~beta_rl.trainers.loop.Algorithm.check_args`)
    with the config's key in any error."""
    names, check = _arguments(cfg)
    known = {CONFIG_KEYS.get(name, f"algo.{name}") for name in names}
    for key in cfg.algo:
        if key not in NOT_ARGUMENTS and f"algo.{key}" not in known:
            raise ConfigError(
                f"algo.{key}={_get(cfg, f'algo.{key}')}: algo={cfg.algo.get('name')} has no "
                f"option {key}"
            )
    args = {}
    for name in names:
        value = _get(cfg, CONFIG_KEYS.get(name, f"algo.{name}"), default=_MISSING)
        if value is not _MISSING:
            args[name] = value
    try:
        return check(**args)
    except checks.ArgumentError as err:
        raise err.renamed(CONFIG_KEYS.get(err.name, f"algo.{err.name}")) from None


def _arguments(cfg: DictConfig) -> tuple[list[str], Callable[..., dict[str, Any]]]:
    """The names of the algorithm's own arguments and their check: a built-in algorithm's from
    :data:`~beta_rl.arguments.ALGORITHMS` (no import), another one's from its class."""
    known = _KNOWN.get(str(cfg.algo.get("_target_")))
    if known is not None:
        return list(known.checks), lambda **args: checks.check_all(known.checks, args)
    cls = algorithm_class(cfg)
    return list(_parameters(cls)), cls.check_args


def _envs(cfg: DictConfig) -> int:
    envs_key = "algo.num_envs" if "num_envs" in cfg.algo else "algo.envs_per_worker"
    return checks.integer(1)(envs_key, _get(cfg, envs_key, 1))


def env_factory(cfg: DictConfig) -> EnvFactory:
    """The task of ``env`` (``id``, ``kwargs``, ``forward_velocity``) with the algorithm's copies
    per batch (``algo.envs_per_worker``, or ``algo.num_envs`` for the actor-critic)."""
    from beta_rl.envs import EnvFactory

    kwargs = _get(cfg, "env.kwargs", None) or {}
    return EnvFactory(
        str(_get(cfg, "env.id")), kwargs, _envs(cfg), _get(cfg, "env.forward_velocity", None)
    )


def _dist(cfg: DictConfig) -> tuple[str, dict[str, Any]]:
    dist = _get(cfg, "dist")
    return dist.get("name"), {k: v for k, v in dist.items() if k != "name"}


def _model(cfg: DictConfig) -> tuple[str, dict[str, Any]]:
    model = _get(cfg, "model")
    return model.get("name"), {k: v for k, v in model.items() if k != "name"}


def learn_settings(cfg: DictConfig) -> dict[str, Any]:
    """The keyword arguments of :meth:`~beta_rl.trainers.loop.Algorithm.learn` (the schedule)."""
    return {
        "total_frames": _get(cfg, "total_frames"),
        "log_interval_frames": _get(cfg, "log_interval_frames"),
        "eval_interval_frames": _get(cfg, "eval.interval_frames"),
        "eval_episodes": _get(cfg, "eval.episodes"),
        "checkpoint_interval_frames": _get(cfg, "checkpoint.interval_frames"),
        "checkpoint_keep": _get(cfg, "checkpoint.keep"),
        "video": _get(cfg, "eval.video"),
    }


def validate(cfg: DictConfig) -> None:
    """Check every user-settable value a run depends on, by the checks of the classes that use
    them, before anything is built; raise a one-line ``ConfigError`` naming the config key. The
    built-in algorithms, distributions, models and loggers are checked without importing torch
    (:mod:`beta_rl.arguments`)."""
    rename = {
        "total_frames": "total_frames",
        "log_interval_frames": "log_interval_frames",
        "eval_interval_frames": "eval.interval_frames",
        "eval_episodes": "eval.episodes",
        "checkpoint_interval_frames": "checkpoint.interval_frames",
        "checkpoint_keep": "checkpoint.keep",
        "video": "eval.video",
    }
    checks.integer(0)("seed", _get(cfg, "seed"))
    settings = learn_settings(cfg)
    for name in ("total_frames", "log_interval_frames", "eval_interval_frames", "eval_episodes"):
        checks.integer(1)(rename[name], settings[name])
    job_threads(_get(cfg, "threads"))
    device = device_name(_get(cfg, "device"))
    if device not in ("auto", "cpu"):  # whether it exists here: torch's answer
        from beta_rl.trainers.common import resolve_device

        resolve_device(device)
    dist, options = _dist(cfg)
    if dist in DIST_OPTIONS:
        check_dist_options(dist, DIST_OPTIONS[dist], options)
    else:  # a family registered by user code (beta_rl.policies.register_family)
        from beta_rl.policies import check_dist, policy_family

        policy_family(dist, "dist.name")
        check_dist(dist, options)
    backend = _get(cfg, "logger.backend")
    if backend not in LOGGERS:
        raise ConfigError(f"logger.backend={backend}; allowed: {', '.join(LOGGERS)}")
    if _get(cfg, "model.name") not in MODELS:
        raise ConfigError(f"model={_get(cfg, 'model.name')}; allowed: {', '.join(MODELS)}")
    known = _KNOWN.get(str(cfg.algo.get("_target_")))
    refuse = known.refuse if known is not None else algorithm_class(cfg).check_setting
    refuse(dist, str(_get(cfg, "env.id")))
    _envs(cfg)
    algorithm_args(cfg)
    resume = _get(cfg, "resume", None)
    if resume is not None and resume != "auto" and not Path(str(resume)).is_file():
        raise ConfigError(f"resume={resume}: no such checkpoint file; allowed: a path or auto")
    for name in ("checkpoint_interval_frames", "checkpoint_keep"):
        checks.integer(1)(rename[name], settings[name])
    checks.number(0.0, open_low=False)("checkpoint.replay_mb", _get(cfg, "checkpoint.replay_mb"))
    checks.boolean("eval.video", settings["video"])


def check_task(cfg: DictConfig) -> None:
    """Checks against the task, on one copy: its id, its ``kwargs`` (an ATV map file), an action
    space the distribution fits, observations the model fits."""
    from beta_rl.policies import action_bounds

    env = env_factory(cfg)(1)
    try:
        action_bounds(env.action_spec_unbatched, _get(cfg, "dist.name"))
        algorithm_class(cfg).check_task(env, *_model(cfg))
    finally:
        env.close()


def algorithm(cfg: DictConfig) -> Algorithm:
    """The algorithm of the config, built (its networks, loss and optimizers)."""
    dist, dist_options = _dist(cfg)
    model, model_options = _model(cfg)
    algo = algorithm_class(cfg)(
        env_factory(cfg),
        dist=dist,
        dist_options=dist_options,
        model=model,
        model_options=model_options,
        seed=_get(cfg, "seed"),
        device=_get(cfg, "device"),
        **algorithm_args(cfg),
    )
    algo.config = plain(cfg)  # checkpoints hold the whole run config (check_resumable)
    return algo


def from_checkpoint(state: dict[str, Any], device: str = "cpu") -> Algorithm:
    """The algorithm a run's checkpoint (:func:`~beta_rl.checkpoint.load_checkpoint`) was
    written by, built from the run config it holds, with its trained networks."""
    cfg = OmegaConf.create(state["config"])
    cfg.device = device
    algo = algorithm(cfg)
    algo.loss.load_state_dict(state["loss"])
    return algo


def logger(
    cfg: DictConfig,
    run_dir: str | Path,
    name: str,
    resume_frames: int | None = None,
    resume_state: dict[str, Any] | None = None,
) -> RunLogger:
    """The run's :class:`~beta_rl.loggers.RunLogger` (``logger`` group), with the whole run
    config as its hyper-parameters."""
    from beta_rl.loggers import RunLogger

    group = _get(cfg, "logger")
    return RunLogger(
        run_dir,
        group.get("backend"),
        name=name,
        hparams=plain(cfg),
        tags=group.get("tags") or (),
        mode=group.get("mode", "offline"),
        project=group.get("project", "beta-rl"),
        group=group.get("group"),
        resume_frames=resume_frames,
        resume_state=resume_state,
    )


def check_logger_settings(cfg: DictConfig) -> None:
    """:func:`~beta_rl.loggers.check_logger` on the ``logger`` group."""
    from beta_rl.loggers import check_logger

    check_logger(_get(cfg, "logger.backend"), _get(cfg, "logger.mode", "offline"))
