"""``beta-rl-report``: one subcommand per job.

``beta-rl-report [table] SOURCE...`` (a sweep directory or a curves CSV written by ``--curves``,
or several put together) groups the finished runs by their overrides (seed aside), one panel
per environment (or per value of ``--panel KEY``, e.g. ``replay_ratio``), and writes
``report.md`` (one table, printed too) and ``report.png`` (one figure). All statistics are
rliable's (Agarwal et al., NeurIPS 2021; stratified bootstrap over runs, 95% percentile
intervals): per group the final return (the mean of a run's last 3 evaluations) as IQM (from 4
runs on; below, "mean (n = k)" and each run) and mean, Tianshou's metric (the max over
evaluations of the mean curve within the budget), the frames to the preset's threshold per run
and as IQM; Beta against Gaussian the probability of improvement, the ratio of frames to the
threshold, each with its interval, and over several tasks the aggregate.

``beta-rl-report claims`` judges the thesis' claims declared in the presets by one rule, from
``docs/results/<preset>_curves.csv``, and writes ``docs/results/claims.md`` (``--readme
README.md``: its copy in the README too).

``beta-rl-report tuning SOURCE... [--write-tuned conf/tuned]`` prints the table of a tuning
sweep (``+experiment=fig4_1_tune``) and writes each winner's settings as the per-(algo, env,
dist) defaults of the ``tuned`` config group.

``beta-rl-report behaviour SOURCE... [--csv OUT.csv] [--out FILE.md]`` gives what each run's
final evaluations did beside their return (episode length, forward velocity, distance;
:mod:`beta_rl.report.behaviour`).

``beta-rl-report spread REFERENCE SOURCE... [--where KEY=VALUE]`` puts each rerun beside the
spread of the committed seeds of its task and distribution (:mod:`beta_rl.report.spread`).

``beta-rl-report rollouts OUT.png RUN_DIR...`` draws deterministic episodes of each off-road
run's last checkpoint on the same procedural maps (one row per run).

The flags of the earlier interface still work: ``--tuning SOURCE...``, ``--rollouts OUT.png
RUN_DIR...``, ``--claims``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

from beta_rl.errors import ConfigError

COMMANDS = ("table", "claims", "tuning", "behaviour", "spread", "rollouts")
#: The packages of the ``report`` extra (pyproject.toml): the command does not run without them.
EXTRA = ("pandas", "matplotlib", "rliable", "scipy")


def _require_extra() -> None:
    """Exit with one line and code 2 where a package of the ``report`` extra does not import:
    checked before the report's modules are imported, instead of their traceback."""
    for name in EXTRA:
        try:
            importlib.import_module(name)
        except ImportError as err:
            print(f"beta-rl-report: error: needs the report extra ({err}); allowed: pip install "
                  "'beta-rl[report]'", file=sys.stderr)  # fmt: skip
            sys.exit(2)


def _argv(argv: list[str]) -> list[str]:
    """The earlier flags as subcommands: ``--tuning`` → ``tuning``, ``--rollouts OUT`` →
    ``rollouts OUT``, ``--claims`` → ``claims``; no subcommand → ``table``."""
    if argv and argv[0] in (*COMMANDS, "-h", "--help"):
        return argv
    for flag in ("--tuning", "--claims"):
        if flag in argv:
            return [flag[2:], *(a for a in argv if a != flag)]
    if "--rollouts" in argv:
        i = argv.index("--rollouts")
        return ["rollouts", *argv[i + 1 : i + 2], *argv[:i], *argv[i + 2 :]]
    return ["table", *argv]


def _parser() -> argparse.ArgumentParser:
    from beta_rl.report.stats import REPS

    parser = argparse.ArgumentParser(
        prog="beta-rl-report", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    reps = dict(type=int, default=REPS, help=f"bootstrap replications (default {REPS:,})")
    curves = dict(type=Path, metavar="OUT.csv", help="also write every run's curve to one CSV")
    table = sub.add_parser("table", help="the report of sweeps or curves CSVs (the default)")
    table.add_argument("sources", type=Path, nargs="+", help="sweeps or curves CSVs, together")
    table.add_argument("--metric", default="eval/return")
    table.add_argument("--panel", default="env", help="env, or an override key (replay_ratio)")
    table.add_argument(
        "--versus",
        default="dist",
        metavar="KEY",
        help="compare groups that differ in this override: dist (Beta against Gaussian, the"
        " default), or e.g. replay_ratio (each value against the panel's lowest; with --panel"
        " dist)",
    )
    table.add_argument(
        "--threshold",
        type=float,
        help="the return to reach (default: the preset's experiment.thresholds.<env>)",
    )
    table.add_argument("--budget", type=float, metavar="FRAMES", help="cut the curves here")
    table.add_argument("--reps", **reps)
    table.add_argument(
        "--out", type=Path, metavar="DIR", help="write report.md/.png here (default: the sweep)"
    )
    table.add_argument("--curves", **curves)
    claims = sub.add_parser("claims", help="judge the thesis' claims; write claims.md")
    claims.add_argument("--results", type=Path, default=Path("docs/results"), metavar="DIR")
    claims.add_argument("--out", type=Path, metavar="FILE", help="default: RESULTS/claims.md")
    claims.add_argument("--readme", type=Path, metavar="README.md", help="copy the table in")
    claims.add_argument("--reps", **reps)
    tuning = sub.add_parser("tuning", help="the table and winners of a tuning sweep")
    tuning.add_argument("sources", type=Path, nargs="+", help="sweeps or curves CSVs, together")
    tuning.add_argument(
        "--write-tuned", type=Path, metavar="DIR", help="write the winners' YAMLs here"
    )
    tuning.add_argument("--metric", default="eval/return", help="the metric --curves writes")
    tuning.add_argument("--curves", **curves)
    behaviour = sub.add_parser("behaviour", help="episode length, velocity, distance per run")
    behaviour.add_argument("sources", type=Path, nargs="+", help="sweeps or behaviour CSVs")
    behaviour.add_argument("--csv", type=Path, metavar="OUT.csv", help="write the per-run rows")
    behaviour.add_argument("--out", type=Path, metavar="FILE.md", help="write the markdown")
    spread = sub.add_parser("spread", help="reruns against the committed seeds' spread")
    spread.add_argument("reference", type=Path, help="the committed runs (a curves CSV)")
    spread.add_argument("sources", type=Path, nargs="+", help="the reruns: sweeps or CSVs")
    spread.add_argument("--where", metavar="KEY=VALUE", help="reference runs with this override")
    rollouts = sub.add_parser("rollouts", help="draw deterministic off-road episodes")
    rollouts.add_argument("out", type=Path, metavar="OUT.png")
    rollouts.add_argument("runs", type=Path, nargs="+", metavar="RUN_DIR")
    rollouts.add_argument("--episodes", type=int, default=3)
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    _require_extra()
    parser = _parser()
    args = parser.parse_args(_argv(list(sys.argv[1:] if argv is None else argv)))
    if getattr(args, "reps", 1) < 1:
        parser.error(f"--reps {args.reps}: allowed: a positive number of replications")

    def run(action):
        """The action's result, or its one-line error and exit code 2."""
        try:
            return action()
        except (FileNotFoundError, KeyError, ConfigError) as err:
            # A KeyError's str() quotes its message; an OSError's names the file.
            msg = err.args[0] if isinstance(err, KeyError) and err.args else err
            print(f"beta-rl-report: error: {msg}", file=sys.stderr)
            sys.exit(2)

    def curves() -> None:
        """``--curves``, after the table has read the sources: OUT may be one of them."""
        from beta_rl.report.runs import export_curves

        if args.curves:
            print(f"wrote {run(lambda: export_curves(args.sources, args.curves, args.metric))}")

    if args.command == "claims":
        from beta_rl.report import claims

        out = args.out or args.results / "claims.md"
        print(f"wrote {run(lambda: claims.write(out, args.results, args.reps, args.readme))}")
    elif args.command == "tuning":
        from beta_rl.report.tuned import tuning

        print(run(lambda: tuning(args.sources, args.write_tuned)), end="")
        curves()
    elif args.command == "behaviour":
        from beta_rl.report.behaviour import behaviour_report

        print(run(lambda: behaviour_report(args.sources, args.out, args.csv)), end="")
    elif args.command == "spread":
        from beta_rl.report.spread import spread_markdown, spread_rows

        print(spread_markdown(run(lambda: spread_rows(args.reference, args.sources, args.where))),
              end="")  # fmt: skip
    elif args.command == "rollouts":
        from beta_rl.envs.offroad_rollouts import atv_rollouts

        print(f"wrote {run(lambda: atv_rollouts(args.runs, args.out, args.episodes))}")
    else:
        from beta_rl.report.sweep import report

        png, md = run(
            lambda: report(args.sources, args.metric, args.panel, args.threshold, args.budget,
                           args.reps, args.out, args.versus)
        )  # fmt: skip
        print(md.read_text(), end="")
        print(f"wrote {png} and {md}")
        curves()
