"""The tuning protocol's table and winners (``beta-rl-report tuning``, thesis §4.1's "tuned by the
same protocol"): every setting of a tuning sweep scored by its mean final return over the
selection seeds, the best per (algo, env, dist) written as the ``tuned`` config group."""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from beta_rl.report.runs import LAST, csv_table, final_return, finished, runs_of
from beta_rl.report.runs import sources as sources_of
from beta_rl.report.tables import markdown

#: The config keys a tuning sweep (``+experiment=fig4_1_tune``) varies, besides the seed.
TUNED_KEYS = (
    "algo.lr_actor",
    "algo.lr_critic",
    "algo.normalize_advantage",
    "dist.sigma",
    "dist.sigma_init",
)


def _tuning_runs(source: Path) -> list[tuple[tuple, int, float]]:
    """``((algo, env, dist, settings), seed, score)`` of every finished run of a tuning sweep
    directory, or of a curves CSV written from one (``--curves``): ``settings`` are the run's
    :data:`TUNED_KEYS` values, ``score`` its :func:`final_return` (−inf for a failed run)."""
    runs = []
    if source.suffix == ".csv":
        table = csv_table(source)
        finals = table.groupby("run", sort=False).value.agg(lambda v: np.mean(v.to_numpy()[-LAST:]))
        for run in runs_of(table):
            if not isinstance(run.overrides, tuple):
                raise KeyError(f"{source}: no overrides column; write it again with --curves")
            cfg = _composed(tuple(o for o in run.overrides if not o.startswith("seed=")))
            runs.append((_tuning_key(cfg), run.seed, float(finals[run.run])))
        return runs
    for config_file in sorted(source.glob("**/.hydra/config.yaml")):
        run = config_file.parent.parent
        failed = (run / "FAILED").exists()  # diverged or crashed: the setting cannot win
        if not failed and not finished(run):
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        cfg = OmegaConf.load(config_file)
        score = float("-inf") if failed else final_return(run)
        runs.append((_tuning_key(cfg), int(cfg.seed), score))
    return runs


def _tuning_key(cfg) -> tuple:
    settings = tuple(
        (k, OmegaConf.select(cfg, k)) for k in TUNED_KEYS if OmegaConf.select(cfg, k) is not None
    )
    return (cfg.algo.name, cfg.env.name, cfg.dist.name, settings)


@cache
def _composed(overrides: tuple[str, ...]):
    """The config a run with these command-line overrides composes to (without ``hydra``)."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("beta_rl.conf", version_base=None):
        return compose("config", overrides=list(overrides))


def tuning(sources: str | Path | Sequence[str | Path], write: str | Path | None = None) -> str:
    """The table of a tuning sweep and its winners.

    ``sources`` are the sweep's directories and curves CSVs written from them (``--curves``),
    put together: e.g. the committed CSV of the first selection seeds and a sweep that adds
    seeds. Every finished run is grouped by (env, dist, the :data:`TUNED_KEYS` it sets); a
    group's score is the mean over its seeds of :func:`final_return`, −inf if a run failed
    (diverged: a NaN stopped it, see ``<run>/FAILED``). A group that lacks a seed another group
    of its (env, dist) has (a run that failed before a CSV was written, or did not finish) is
    listed with its seeds but cannot win. Per (env, dist) the complete group with the
    highest score wins; with ``write``, those of its settings that differ from the config
    groups' own values go to ``write/<algo>_<env>_<dist>.yaml``, the ``tuned`` config group that
    ``conf/config.yaml`` reads for that combination (a winner equal to the groups' values gets no
    file, and a stale one is removed: the default job's values stay in ``conf/algo/ac.yaml``).

    Returns:
        The markdown table (winners in bold), one row per group.

    Raises:
        FileNotFoundError: no finished run in any source.
        KeyError: a run (seed and settings) in two sources, or a CSV without overrides.
    """
    paths = sources_of(sources)
    groups: dict[tuple, list[tuple[int, float]]] = defaultdict(list)
    for source in paths:
        for key, seed, value in _tuning_runs(source):
            if seed in (s for s, _ in groups.get(key, ())):
                raise KeyError(f"{source}: seed {seed} of {_settings(key)} is in two sources")
            groups[key].append((seed, value))
    sweep_dir = ", ".join(map(str, paths))
    if not groups:
        raise FileNotFoundError(f"no finished runs under {sweep_dir}")
    score = {k: float(np.mean([v for _, v in runs])) for k, runs in groups.items()}
    seeds_of: dict[tuple, set[int]] = defaultdict(set)
    for key, runs in groups.items():
        seeds_of[key[:3]] |= {s for s, _ in runs}
    best: dict[tuple, tuple] = {}
    for key in groups:
        head = key[:3]
        if {s for s, _ in groups[key]} != seeds_of[head]:
            continue  # incomplete: cannot win
        if head not in best or score[key] > score[best[head]]:
            best[head] = key
    rows = []
    for key in sorted(groups, key=lambda k: (k[:3], -score[k])):
        runs = sorted(groups[key])
        mark = "**" if best.get(key[:3]) == key else ""
        rows.append([
            *key[:3], f"{mark}{_settings(key)}{mark}", ",".join(str(s) for s, _ in runs),
            ", ".join(f"{v:.1f}" for _, v in runs), f"{mark}{score[key]:.1f}{mark}",
        ])  # fmt: skip
    head = ["algo", "env", "dist", "settings", "seeds", "final return per seed", "mean"]
    lines = markdown(head, rows)
    if write is not None:
        Path(write).mkdir(parents=True, exist_ok=True)
        for (algo, env, dist), key in sorted(best.items()):
            defaults = _untuned_config(algo, env, dist)
            body: dict = {}
            for k, v in key[3]:
                if OmegaConf.select(defaults, k) != v:  # only what differs from the groups' YAML
                    group, name = k.split(".")
                    body.setdefault(group, {})[name] = v
            target = Path(write) / f"{algo}_{env}_{dist}.yaml"
            if not body:  # the winner is the groups' own default (e.g. conf/algo/ac.yaml's)
                target.unlink(missing_ok=True)
                continue
            seeds = ",".join(str(s) for s, _ in sorted(groups[key]))
            named = " + ".join(
                p.name if p.suffix == ".csv" else f"{p.resolve().parent.name}/{p.resolve().name}"
                for p in paths
            )
            n = len([k for k in groups if k[:3] == (algo, env, dist)])
            text = (
                f"# @package _global_\n# Chosen by `beta-rl-report --tuning` from "
                f"{named}:\n# the best mean final return "
                f"({score[key]:.1f}) over seeds {seeds} among {n} settings.\n"
                "# Command-line overrides still win.\n"
            )
            target.write_text(text + OmegaConf.to_yaml(OmegaConf.create(body)))
    return "\n".join(lines) + "\n"


def _settings(key: tuple) -> str:
    """A tuning group's settings as ``lr_actor=0.1 lr_critic=1.0 ...``."""
    return " ".join(f"{k.split('.')[-1]}={v}" for k, v in key[3])


def _untuned_config(algo: str, env: str, dist: str):
    """The composed config of ``algo=… env=… dist=…`` without the ``tuned`` group, resolved."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("beta_rl.conf", version_base=None):
        cfg = compose("config", overrides=[f"algo={algo}", f"env={env}", f"dist={dist}", "~tuned"])
    OmegaConf.resolve(cfg)
    return cfg
