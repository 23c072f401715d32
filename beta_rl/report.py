"""Figures and tables from runs' ``metrics.csv`` files.

``beta-rl-report SWEEP_DIR`` groups the finished runs of a sweep by their overrides
(seed aside), draws one panel per environment (or per value of ``--panel KEY``, e.g.
``replay_ratio``) with mean ± 1 std over seeds against frames, and writes ``report.png`` and
``report.md`` into SWEEP_DIR: per group the final return (the mean of a run's last 3
evaluations; mean ± std over runs), the mean and, from 4 runs on, the interquartile mean with 95%
bootstrap intervals, the frames to ``--threshold`` (of the mean curve, and per run), and the
Beta/Gaussian ratio (where both final means are positive) and difference.

``beta-rl-report --tuning SWEEP_DIR [--write-tuned conf/tuned]`` prints the table of a tuning
sweep (``+experiment=fig4_1_tune``) and, with ``--write-tuned``, writes each winner's settings as
the per-(algo, env, dist) defaults of the ``tuned`` config group.

``beta-rl-report --rollouts OUT.png RUN_DIR...`` draws, for each run of the off-road
task, deterministic episodes of its last checkpoint's policy on the same procedural maps (one row
per run): the terrain, the path driven and the vehicle at the end.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend
from matplotlib.ticker import EngFormatter
from omegaconf import OmegaConf

from beta_rl.loggers import read_metrics

__all__ = [
    "aggregate",
    "atv_rollouts",
    "bootstrap_ci",
    "export_curves",
    "find_runs",
    "iqm",
    "plot_learning_curve",
    "report",
    "tuning",
]


def plot_learning_curve(run_dir: str | Path, title: str = "") -> Path:
    """Write ``learning_curve.png``: training episode returns and deterministic evaluation
    returns against environment frames."""
    run_dir = Path(run_dir)
    series = read_metrics(run_dir)
    fig = Figure(figsize=(6, 3.6), dpi=100)
    ax = fig.subplots()
    for key, label, style in (
        ("train/episode_return", "train (stochastic)", dict(alpha=0.5, lw=1)),
        ("eval/return", "eval (mean action)", dict(lw=2, marker="o", ms=3)),
    ):
        if key in series:
            x, y = zip(*series[key], strict=True)
            ax.plot(x, y, label=label, **style)
    ax.set_xlabel("environment frames")
    ax.xaxis.set_major_formatter(EngFormatter())  # 400k, not 400000
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = run_dir / "learning_curve.png"
    fig.savefig(out)
    return out


def aggregate(
    run_dirs: Sequence[str | Path], metric: str = "eval/return", grid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation over runs of one metric, interpolated on a common frame grid.

    Returns:
        ``(frames, mean, std)``; the grid defaults to the first run's logged frames, cut to the
        shortest run.
    """
    curves = []
    for d in run_dirs:
        x, y = zip(*read_metrics(d)[metric], strict=True)
        curves.append((np.asarray(x, float), np.asarray(y, float)))
    if grid is None:
        end = min(c[0][-1] for c in curves)
        grid = curves[0][0][curves[0][0] <= end]
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, values.mean(0), values.std(0)


def find_runs(sweep_dir: str | Path, panel: str = "env") -> dict[str, dict[str, list[Path]]]:
    """Finished runs under ``sweep_dir`` as ``{panel value: {group label: [run dirs]}}``.

    A run is finished when it has written ``learning_curve.png`` (the last thing a run does);
    others are skipped with a line on stderr. ``panel`` is ``env`` (the task's name) or an
    override key shared by the sweep (e.g. ``replay_ratio``). The label is the run's overrides
    minus ``seed``, the panel key and every override all runs of that panel share.
    """
    runs = []
    for overrides_file in sorted(Path(sweep_dir).glob("**/.hydra/overrides.yaml")):
        run = overrides_file.parent.parent
        if not (run / "learning_curve.png").exists():
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        overrides = dict(o.split("=", 1) for o in OmegaConf.load(overrides_file))
        if panel == "env":
            key = OmegaConf.load(run / ".hydra" / "config.yaml").env.name
        elif panel in overrides:
            key = f"{panel}={overrides[panel]}"
        else:
            raise KeyError(f"--panel {panel}: not an override of {run}")
        runs.append((run, key, overrides))
    by_env: dict[str, list[tuple[Path, dict[str, str]]]] = defaultdict(list)
    for run, env, overrides in runs:
        by_env[env].append((run, overrides))
    groups: dict[str, dict[str, list[Path]]] = {}
    for env, env_runs in by_env.items():
        shared = set.intersection(*(set(o.items()) for _, o in env_runs))
        groups[env] = defaultdict(list)
        for run, overrides in env_runs:
            label = " ".join(
                f"{k}={v}"
                for k, v in overrides.items()
                if k not in ("seed", "env", panel) and (k, v) not in shared
            )
            groups[env][label or "runs"].append(run)
        groups[env] = dict(groups[env])
    return groups


def iqm(values: np.ndarray) -> float:
    """The interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean)."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(values, float), 0.25))


def bootstrap_ci(
    values: np.ndarray, stat=iqm, samples: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """A percentile bootstrap interval of ``stat`` over runs (resampled with replacement)."""
    values = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    draws = [stat(rng.choice(values, size=values.size, replace=True)) for _ in range(samples)]
    low, high = np.percentile(draws, [50 * (1 - level), 50 * (1 + level)])
    return float(low), float(high)


def report(
    sweep_dir: str | Path,
    metric: str = "eval/return",
    panel: str = "env",
    threshold: float | None = None,
) -> tuple[Path, Path]:
    """Write ``report.png`` (one panel per env or ``panel`` value, mean ± 1 std over seeds) and
    ``report.md``: per group the final value (mean ± std), its interquartile mean with a 95%
    bootstrap interval over seeds, the frames at which the mean curve first reaches
    ``threshold`` (when given), and the Beta/Gaussian ratio of final means for groups that differ
    only in the distribution."""
    sweep_dir = Path(sweep_dir)
    groups = find_runs(sweep_dir, panel)
    if not groups:
        raise FileNotFoundError(f"no finished runs under {sweep_dir}")
    fig = Figure(figsize=(5.5 * len(groups), 3.8), dpi=100)
    axes = fig.subplots(1, len(groups), squeeze=False)
    reach = (
        f" | frames to {threshold:g}: mean curve | runs reaching it, median frames"
        if threshold is not None
        else ""
    )
    lines = [
        f"| {panel} | group | seeds | final (mean ± std) | mean [95% CI] | IQM [95% CI]{reach} |",
        "| --- | --- | --- | --- | --- | ---"
        + (" | --- | --- |" if threshold is not None else " |"),
    ]
    ratios = []
    for ax, (env, by_label) in zip(axes[0], sorted(groups.items()), strict=True):
        finals_by_label = {}
        for label, dirs in sorted(by_label.items()):
            x, mean, std = aggregate(dirs, metric)
            ax.plot(x, mean, label=f"{label} (n={len(dirs)})")
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
            finals = np.array([final_return(d, metric) for d in dirs])
            finals_by_label[label] = finals
            low, high = bootstrap_ci(finals, stat=np.mean)
            row = (
                f"| {env} | {label} | {len(dirs)} | {finals.mean():.1f} ± {finals.std():.1f} | "
                f"{finals.mean():.1f} [{low:.1f}, {high:.1f}] | "
            )
            if len(dirs) >= 4:  # an IQM of fewer runs trims nothing: it is the mean
                low, high = bootstrap_ci(finals)
                row += f"{iqm(finals):.1f} [{low:.1f}, {high:.1f}]"
            else:
                row += f"— (n = {len(dirs)})"
            if threshold is not None:
                hit = np.nonzero(mean >= threshold)[0]
                row += f" | {int(x[hit[0]]):,}" if hit.size else " | not reached"
                per_run = [frames_to(d, threshold, metric) for d in dirs]
                reached = [f for f in per_run if f is not None]
                row += f" | {len(reached)}/{len(dirs)}" + (
                    f", {int(np.median(reached)):,}" if reached else ""
                )
            lines.append(row + " |")
        for label, finals in finals_by_label.items():
            other = label.replace("dist=beta", "dist=gaussian")
            if "dist=beta" in label and other in finals_by_label:
                b, g = finals.mean(), finals_by_label[other].mean()
                # A ratio reads "Beta better" only above 1 when both returns are positive.
                ratio = f"{b / g:.2f}" if b > 0 and g > 0 else "—"
                ratios.append(
                    f"| {env} | {label.replace('dist=beta', '').strip() or '—'} | {ratio} "
                    f"| {b - g:+.1f} |"
                )
        ax.set_title(f"{env}: mean, band ± 1 std over seeds")
        ax.set_xlabel("environment frames")
        ax.xaxis.set_major_formatter(EngFormatter())
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if ratios:
        lines += [
            "",
            f"| {panel} | group | Beta / Gaussian (final means; both > 0) | Beta − Gaussian |",
            "| --- | --- | --- | --- |",
        ]
        lines += ratios
    fig.tight_layout()
    png, md = sweep_dir / "report.png", sweep_dir / "report.md"
    fig.savefig(png)
    md.write_text("\n".join(lines) + "\n")
    return png, md


#: The config keys a tuning sweep (``+experiment=fig4_1_tune``) varies, besides the seed.
TUNED_KEYS = ("algo.lr_actor", "algo.lr_critic", "dist.sigma", "dist.sigma_init")


def final_return(run_dir: str | Path, metric: str = "eval/return", last: int = 3) -> float:
    """The selection rule's number: the mean of a run's last ``last`` evaluations."""
    values = [v for _, v in read_metrics(run_dir)[metric][-last:]]
    return float(np.mean(values))


def export_curves(sweep_dir: str | Path, out: str | Path, metric: str = "eval/return") -> Path:
    """Write the ``metric`` curve of every finished run under ``sweep_dir`` to one compact CSV
    (``algo,env,dist,seed,frames,value``; a Gaussian's σ options in ``dist``, e.g.
    ``gaussian[sigma=tanh]``), small enough to commit beside the figures it makes."""
    rows = ["algo,env,dist,seed,frames,value"]
    for config_file in sorted(Path(sweep_dir).glob("**/.hydra/config.yaml")):
        run = config_file.parent.parent
        if not (run / "learning_curve.png").exists():
            continue
        cfg = OmegaConf.load(config_file)
        options = ";".join(
            f"{k}={cfg.dist[k]}"
            for k in ("clip", "sigma", "sigma_init")
            if cfg.dist.get(k) is not None
        )
        dist = f"{cfg.dist.name}[{options}]" if options else cfg.dist.name
        for frames, value in read_metrics(run)[metric]:
            rows.append(
                f"{cfg.algo.name},{cfg.env.name},{dist},{cfg.seed},{int(frames)},{value:.4g}"
            )
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text("\n".join(rows) + "\n")
    return Path(out)


def frames_to(run_dir: str | Path, threshold: float, metric: str = "eval/return") -> int | None:
    """The frames of a run's first evaluation at or above ``threshold`` (None: never)."""
    for frames, value in read_metrics(run_dir)[metric]:
        if value >= threshold:
            return int(frames)
    return None


def tuning(sweep_dir: str | Path, write: str | Path | None = None) -> str:
    """The table of a tuning sweep and its winners.

    Every finished run is grouped by (env, dist, the :data:`TUNED_KEYS` it sets); a group's score
    is the mean over its seeds of :func:`final_return`, −inf if a run failed (diverged: a NaN
    stopped it, see ``<run>/FAILED``). Per (env, dist) the group with the
    highest score wins; with ``write``, those of its settings that differ from the config
    groups' own values go to ``write/<algo>_<env>_<dist>.yaml``, the ``tuned`` config group that
    ``conf/config.yaml`` reads for that combination (a winner equal to the groups' values gets no
    file, and a stale one is removed: the default job's values stay in ``conf/algo/ac.yaml``).

    Returns:
        The markdown table (winners in bold), one row per group.
    """
    groups: dict[tuple, list[tuple[int, float]]] = defaultdict(list)
    for config_file in sorted(Path(sweep_dir).glob("**/.hydra/config.yaml")):
        run = config_file.parent.parent
        failed = (run / "FAILED").exists()  # diverged or crashed: the setting cannot win
        if not failed and not (run / "learning_curve.png").exists():
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        cfg = OmegaConf.load(config_file)
        settings = tuple(
            (k, OmegaConf.select(cfg, k))
            for k in TUNED_KEYS
            if OmegaConf.select(cfg, k) is not None
        )
        key = (cfg.algo.name, cfg.env.name, cfg.dist.name, settings)
        groups[key].append((int(cfg.seed), float("-inf") if failed else final_return(run)))
    if not groups:
        raise FileNotFoundError(f"no finished runs under {sweep_dir}")
    score = {k: float(np.mean([v for _, v in runs])) for k, runs in groups.items()}
    best: dict[tuple, tuple] = {}
    for key in groups:
        head = key[:3]
        if head not in best or score[key] > score[best[head]]:
            best[head] = key
    lines = [
        "| algo | env | dist | settings | seeds | final return per seed | mean |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key in sorted(groups, key=lambda k: (k[:3], -score[k])):
        runs = sorted(groups[key])
        mark = "**" if best[key[:3]] == key else ""
        settings = " ".join(f"{k.split('.')[-1]}={v}" for k, v in key[3])
        per_seed = ", ".join(f"{v:.1f}" for _, v in runs)
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {mark}{settings}{mark} | "
            f"{','.join(str(s) for s, _ in runs)} | {per_seed} | {mark}{score[key]:.1f}{mark} |"
        )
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
            sweep = Path(sweep_dir).resolve()
            n = len([k for k in groups if k[:3] == (algo, env, dist)])
            text = (
                f"# @package _global_\n# Chosen by `beta-rl-report --tuning` from the sweep "
                f"{sweep.parent.name}/{sweep.name}:\n# the best mean final return "
                f"({score[key]:.1f}) over seeds {seeds} among {n} settings.\n"
                "# Command-line overrides still win.\n"
            )
            target.write_text(text + OmegaConf.to_yaml(OmegaConf.create(body)))
    return "\n".join(lines) + "\n"


def _untuned_config(algo: str, env: str, dist: str):
    """The composed config of ``algo=… env=… dist=…`` without the ``tuned`` group, resolved."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("beta_rl.conf", version_base=None):
        cfg = compose("config", overrides=[f"algo={algo}", f"env={env}", f"dist={dist}", "~tuned"])
    OmegaConf.resolve(cfg)
    return cfg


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

    from beta_rl.checkpoint import load_checkpoint
    from beta_rl.envs import env_kwargs
    from beta_rl.envs.offroad import GYM_ID
    from beta_rl.trainers.loop import algorithm_class

    fig = Figure(figsize=(2.6 * episodes, 2.9 * len(run_dirs)), dpi=100)
    axes = fig.subplots(len(run_dirs), episodes, squeeze=False)
    for row, run in zip(axes, run_dirs, strict=True):
        state = load_checkpoint(Path(run) / "checkpoints" / "last.pt")
        cfg = OmegaConf.create(state["config"])
        if cfg.env.id != GYM_ID:
            raise KeyError(f"{run}: env.id={cfg.env.id}; --rollouts draws the off-road task only")
        algo = algorithm_class(cfg)(cfg, torch.device("cpu"))  # the run's networks
        algo.loss.load_state_dict(state["loss"])
        actor = algo.actor
        env = gym.make(GYM_ID, render_mode="rgb_array", **env_kwargs(cfg.env))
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
                ratio = f" r={cfg.replay_ratio}" if cfg.algo.name == "acer" else ""
                ax.set_ylabel(f"{cfg.algo.name} {cfg.dist.name}{ratio} s{cfg.seed}", fontsize=8)
        env.close()
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="beta-rl-report", description=__doc__)
    parser.add_argument(
        "sweep_dir", type=Path, nargs="+", help="a sweep (or, with --rollouts, runs)"
    )
    parser.add_argument("--metric", default="eval/return")
    parser.add_argument("--panel", default="env", help="env, or an override key (replay_ratio)")
    parser.add_argument("--threshold", type=float, help="report the frames to reach this value")
    parser.add_argument("--rollouts", type=Path, metavar="OUT.png", help="draw ATV rollouts")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument(
        "--tuning", action="store_true", help="the table and winners of a tuning sweep"
    )
    parser.add_argument(
        "--write-tuned", type=Path, metavar="DIR", help="with --tuning: write the winners' YAMLs"
    )
    parser.add_argument(
        "--curves", type=Path, metavar="OUT.csv", help="also write every run's curve to one CSV"
    )
    args = parser.parse_args(argv)
    if args.curves:
        print(f"wrote {export_curves(args.sweep_dir[0], args.curves, args.metric)}")
    if args.tuning:
        try:
            print(tuning(args.sweep_dir[0], args.write_tuned), end="")
        except FileNotFoundError as err:
            print(f"beta-rl-report: error: {err}", file=sys.stderr)
            sys.exit(2)
        return
    if args.rollouts:
        try:
            print(f"wrote {atv_rollouts(args.sweep_dir, args.rollouts, args.episodes)}")
        except (FileNotFoundError, KeyError) as err:
            print(f"beta-rl-report: error: {err}", file=sys.stderr)
            sys.exit(2)
        return
    if len(args.sweep_dir) != 1:
        parser.error("give one sweep directory (several run directories only with --rollouts)")
    try:
        png, md = report(args.sweep_dir[0], args.metric, args.panel, args.threshold)
    except (FileNotFoundError, KeyError) as err:
        print(f"beta-rl-report: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(md.read_text(), end="")
    print(f"wrote {png} and {md}")


if __name__ == "__main__":
    main()
