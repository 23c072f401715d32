"""The report's markdown: one table of the groups, one of the pairs compared, and the caption."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from beta_rl.report.runs import LAST
from beta_rl.report.stats import (
    MIN_RUNS_IQM,
    MIXED,
    REPS,
    REVERSED,
    SUPPORTED,
    Group,
    aggregate_over_tasks,
    compare,
    verdict,
)

#: Tianshou's TRPO benchmark on the same three tasks (1M environment steps, 10 seeds):
#: the max over evaluations of the mean curve within the budget, ± 1 std over seeds. Source: the
#: TRPO table of Tianshou's MuJoCo benchmark, examples/mujoco/README.md of
#: https://github.com/thu-ml/tianshou ("TRPO": Humanoid 810.1 ± 126.1, InvertedDoublePendulum
#: 8435.2 ± 1073.3, InvertedPendulum 1000.0 ± 0.0).
TIANSHOU_TRPO_1M: dict[str, tuple[float, float]] = {
    "humanoid": (810.1, 126.1),
    "inverted_double_pendulum": (8435.2, 1073.3),
    "inverted_pendulum": (1000.0, 0.0),
}
#: Tianshou's PPO benchmark, the same README's PPO table, "Tianshou (1M)" column (code at commit
#: 6426a39; gym 0.17.3, mujoco 2.0.2.13; the -v3 locomotion tasks, Reacher, InvertedPendulum and
#: InvertedDoublePendulum -v2): "the max average return over 10 trails (different seeds) ± a
#: single standard deviation over trails. Each trial is averaged on another 10 test seeds. Only
#: the first 1M steps data will be considered."
TIANSHOU_PPO_1M: dict[str, tuple[float, float]] = {
    "hopper": (2609.3, 700.8),
    "walker2d": (3588.5, 756.6),
    "halfcheetah": (5783.9, 1244.0),
    "ant": (3258.4, 1079.3),
    "humanoid": (787.1, 193.5),
    "inverted_double_pendulum": (9231.3, 270.4),
    "inverted_pendulum": (1000.0, 0.0),
    "swimmer": (66.7, 99.1),
    "reacher": (-4.1, 0.3),
}
#: CleanRL's ppo_continuous_action.py (docs/rl-algorithms/ppo.md, "MuJoCo v4", the runs tagged
#: pr-424; gymnasium -v4 tasks, 3 seeds, 1M steps, the script's default): the Open RL
#: Benchmark's table, each seed's mean return of its last 100 *training* episodes (the
#: stochastic policy), mean ± std over seeds. Ant, InvertedDoublePendulum, Swimmer and Reacher
#: have no 1M figure there.
CLEANRL_PPO_1M: dict[str, tuple[float, float]] = {
    "hopper": (2382.86, 271.74),
    "walker2d": (2287.95, 571.78),
    "halfcheetah": (1442.64, 46.03),
    "humanoid": (716.11, 49.08),
    "inverted_pendulum": (963.09, 22.20),
}
#: The peers' columns: (head, {algo: {env: (mean, std)}}).
PUBLISHED = (
    ("Tianshou 1M (max of mean curve ± std, 10 seeds)",
     {"trpo": TIANSHOU_TRPO_1M, "ppo": TIANSHOU_PPO_1M}),
    ("CleanRL 1M (last 100 training episodes ± std, 3 seeds)", {"ppo": CLEANRL_PPO_1M}),
)  # fmt: skip


def _published(groups: Sequence) -> list[int]:
    """The indices of :data:`PUBLISHED`'s columns that hold a figure for one of the groups."""
    return [
        i
        for i, (_, refs) in enumerate(PUBLISHED)
        if any(g.env in refs.get(g.algo, {}) for g in groups)
    ]


def markdown(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A markdown table's lines: the header, the rule, one line per row."""
    return [
        "| " + " | ".join(head) + " |",
        "|" + " --- |" * len(head),
        *("| " + " | ".join(row) + " |" for row in rows),
    ]


def ci(p: tuple, fmt: str = "{:.1f}") -> str:
    """``point [lo, hi]``."""
    return f"{fmt.format(p[0])} [{fmt.format(p[1])}, {fmt.format(p[2])}]"


def _k(frames: float) -> str:
    """Frames in 3 significant digits: 59.9k, 400k, 1M."""
    return f"{frames / 1e6:.3g}M" if frames >= 1e6 else f"{frames / 1e3:.3g}k"


def value_of(g, key: str) -> str | None:
    """The value of override ``key`` in a group's (or a run's) label, or None."""
    return next((t.split("=", 1)[1] for t in g.label.split() if t.startswith(f"{key}=")), None)


def _order(value: str) -> tuple:
    """Numbers in numeric order (0.25 < 1 < 4), before other values in text order."""
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)


def pairs(groups: Sequence, versus: str = "dist") -> list[tuple]:
    """``(a, b, rest)``: groups of one panel whose labels differ only in the ``versus`` override:
    Beta against each Gaussian for ``dist``; for another key, each of its values against the
    panel's lowest (e.g. ``replay_ratio=4`` against ``replay_ratio=0.25``). Only ``panel``,
    ``label`` and ``dist`` are read, so a run (a row of the table) can stand for its group."""

    def rest(g) -> str:
        return " ".join(t for t in g.label.split() if not t.startswith(f"{versus}=")) or "—"

    out = []
    if versus == "dist":
        for b in groups:
            if b.dist != "beta":
                continue
            for g in groups:
                if g.dist.startswith("gaussian") and g.panel == b.panel and rest(g) == rest(b):
                    out.append((b, g, rest(b)))
        return out
    alike: dict[tuple[str, str], list] = defaultdict(list)  # (panel, rest): its groups
    for g in groups:
        if value_of(g, versus) is not None:
            alike[(g.panel, rest(g))].append(g)
    for (_, r), same in alike.items():
        base, *others = sorted(same, key=lambda g: _order(value_of(g, versus)))
        out += [(a, base, r) for a in others]
    return out


def _group_row(g: Group, any_iqm: bool, any_threshold: bool, published: list[int]) -> list[str]:
    row = [g.panel, g.label, str(g.n), f"{g.budget:,.0f}"]
    if g.stats is not None:
        row += [ci(g.stats["iqm"])] * any_iqm + [ci(g.stats["mean"])]
    else:
        runs = " / ".join(f"{v:.1f}" for v in g.finals)
        row += [f"— (n = {g.n})"] * any_iqm
        row.append(f"mean (n = {g.n}): {g.finals.mean():.1f} (runs {runs})")
    best, std, at = g.best_of_mean_curve
    row.append(f"{best:.1f} ± {std:.1f} ({at:,.0f})")
    if any_threshold and g.threshold is None:
        row += ["—"] * 4
    elif any_threshold:
        per_run = " ".join(
            _k(f) if hit else f"≥{_k(f)}" for f, hit in zip(g.reach, g.reached, strict=True)
        )
        row += [f"{g.threshold:g}", f"{per_run} ({int(g.reached.sum())}/{g.n} reach it)"]
        if g.reach_stats is not None:
            row.append("IQM " + ci(g.reach_stats, "{:,.0f}"))
        else:
            row.append(f"mean (n = {g.n}): {g.reach.mean():,.0f}")
        shares = g.fallback[~np.isnan(g.fallback)]
        row.append(
            f"{shares.mean():.2f} ({int((shares > 0).sum())}/{len(shares)})"
            if len(shares)
            else "— (none reach it)"
        )
    for i in published:
        ref = PUBLISHED[i][1].get(g.algo, {}).get(g.env)
        row.append(f"{ref[0]:,.1f} ± {ref[1]:,.1f}" if ref else "—")
    return row


def _pair_cell(p: tuple | None, note: str) -> str:
    """``point [lo, hi]``, or the point with ``note`` when it has no interval; — for none."""
    if p is None:
        return "—"
    return ci(p, "{:.2f}") if p[1] is not None else f"{p[0]:.2f} ({note})"


def pair_verdict(c: dict, a_name: str = "Beta", b_name: str = "Gaussian") -> str:
    """The one rule (:func:`~beta_rl.report.stats.verdict`, as the claims are judged) on a
    :func:`~beta_rl.report.stats.compare` result: ``A better`` (P(A > B) of the final return
    above 0.5 or the frames ratio A / B to the threshold below 1, and worse on neither), ``B
    better`` likewise, else ``undecided``; ``undecided (mixed)`` when the two metrics disagree,
    ``no verdict`` without an interval (fewer than :data:`MIN_RUNS_IQM` runs)."""
    poi, ratio = c["poi"], c["ratio"]
    if poi is None or poi[1] is None:
        return f"no verdict (fewer than {MIN_RUNS_IQM} runs)"
    found = verdict(poi[1:], ratio[1:] if ratio is not None and ratio[1] is not None else None)
    return {SUPPORTED: f"{a_name} better", REVERSED: f"{b_name} better"}.get(
        found, "undecided (mixed)" if found == MIXED else "undecided"
    )


def _pair_rows(all_pairs, versus: str, reps: int, any_threshold: bool) -> list[list[str]]:
    rows, by_rest = [], defaultdict(list)
    for a, b, rest in all_pairs:
        c = compare(a, b, reps)
        by_rest[(rest, b.label)].append((a, b))
        n = f"n = {a.n}, {b.n}: no interval"
        if versus != "dist":
            name = f"{versus}={value_of(a, versus)} vs {versus}={value_of(b, versus)}"
            name += "" if rest == "—" else f" ({rest})"
        elif len({x.label for _, x, _ in all_pairs if x.panel == a.panel}) == 1:
            name = rest
        else:
            name = f"{rest} vs {b.label}"
        row = [a.panel, name, _pair_cell(c["poi"], n), f"{c['diff']:+.1f}",
               _pair_cell(c["ratio"], f"means, {n}")]  # fmt: skip
        if any_threshold:
            few = f"fewer than {MIN_RUNS_IQM} runs reach it: no interval"
            row.append(_pair_cell(c["steady"], few))
        names = ("Beta", "Gaussian") if versus == "dist" else ("A", "B")
        rows.append([*row, f"**{pair_verdict(c, *names)}**"])
    for (rest, _), tasks in by_rest.items() if versus == "dist" else ():
        agg = aggregate_over_tasks(tasks, reps)
        if agg is not None:
            row = [f"all {len(tasks)}", rest, ci(agg["poi"], "{:.2f}"),
                   f"normalized IQM: Beta {ci(agg['a'], '{:.2f}')}, "
                   f"Gaussian {ci(agg['b'], '{:.2f}')}", "—"]  # fmt: skip
            rows.append(row + ["—"] * any_threshold + ["—"])
    return rows


def report_table(
    groups: Sequence[Group],
    panel: str = "env",
    reps: int = REPS,
    budget_given: bool = False,
    versus: str = "dist",
) -> str:
    """The markdown of the report: the groups' table, the pairs of :func:`pairs` (Beta against
    Gaussian by default), and the caption."""
    any_iqm = any(g.n >= MIN_RUNS_IQM for g in groups)
    any_threshold = any(g.threshold is not None for g in groups)
    published = _published(groups)
    head = [panel, "group", "runs", "budget (frames)"]
    head += ["final return: IQM [95% CI]"] * any_iqm
    head += ["final return: mean [95% CI]", "max of mean curve ± std (at frames)"]
    if any_threshold:
        head += ["threshold", "frames to it, per run"]
        head.append("frames to it: IQM [95% CI]" if any_iqm else "frames to it: mean")
        head.append("fall-back share: mean (runs that fall back / reach it)")
    head += [PUBLISHED[i][0] for i in published]
    lines = markdown(head, [_group_row(g, any_iqm, any_threshold, published) for g in groups])
    all_pairs = pairs(groups, versus)
    a_name, b_name = ("Beta", "Gaussian") if versus == "dist" else ("A", "B")
    if all_pairs:
        cols = [
            panel,
            f"group{'' if versus == 'dist' else ': A vs B'}",
            f"P({a_name} > {b_name}) [95% CI]",
            f"final return: {a_name} − {b_name} "
            f"({'IQM, or mean below 4 runs' if any_iqm else 'means'})",
            f"frames to the threshold: {a_name} / {b_name} [95% CI]",
        ]
        cols += [f"P({a_name} falls back less) [95% CI]"] * any_threshold
        cols.append("verdict (the one rule)")
        lines += ["", *markdown(cols, _pair_rows(all_pairs, versus, reps, any_threshold))]
    return "\n".join(lines + _caption(reps, panel, versus, a_name, bool(all_pairs), any_iqm,
                                      any_threshold, published, budget_given)) + "\n"  # fmt: skip


def _caption(reps, panel, versus, a_name, any_pairs, any_iqm, any_threshold, published,
             budget_given) -> list[str]:  # fmt: skip
    budget = "--budget" if budget_given else "the last evaluation all runs of the group have"
    caption = [
        "",
        f"Final return: the mean of a run's last {LAST} evaluations within the budget ({budget}). "
        "Max of mean curve: Tianshou's metric, the highest point of the mean curve over runs "
        "within the budget, ± the std over runs at that evaluation. "
        + (
            f"IQM (the 25% trimmed mean) only from {MIN_RUNS_IQM} runs on; below, the mean and "
            "each run. 95% intervals: rliable's stratified bootstrap over runs (percentile, "
            f"{reps:,} replications, seed 0)."
            if any_iqm
            else f"Every group has fewer than {MIN_RUNS_IQM} runs: the mean and each run, no "
            "interquartile mean and no bootstrap interval (too few runs to carry one)."
        ),
    ]
    if any_threshold:
        caption.append(
            "Frames to the threshold (fixed in the preset before the runs, `experiment.thresholds`,"
            " or `--threshold`): a run's first evaluation at or above it; a run that never reaches"
            " it within the budget is counted at the budget (marked ≥: right-censored, so its "
            "true value is larger and a group's frames are a lower bound). Ratio below 1: "
            f"{a_name} reaches it in fewer frames. Fall-back share: the fraction of a run's "
            "evaluations after its first one at or above the threshold that lie below it "
            "(runs that never reach it have none); its mean over the runs that reach it. "
            f"P({a_name} falls back less): rliable's probability of improvement of the shares "
            "(lower is better; ties count half), over the runs that reach the threshold."
        )
    if any_pairs:
        b_name = "Gaussian" if versus == "dist" else "B"
        caption.append(
            f"Verdict: the rule the thesis' claims are judged by (`beta-rl-report claims`): "
            f"{a_name} is better when the interval of P({a_name} > {b_name}) lies above 0.5 or "
            f"that of the frames ratio {a_name} / {b_name} below 1, and neither lies on the "
            f"other side; {b_name} is better likewise; otherwise undecided (mixed: the two "
            "disagree). The max of the mean curve decides nothing."
        )
    if any_pairs and versus == "dist":
        caption.append(
            "P(Beta > Gaussian): rliable's probability of improvement of the final returns "
            "(the chance that a random Beta run ends above a random Gaussian run; 0.5: no "
            "difference)"
            + (
                f"; the 'all' rows average it over the {panel} panels and give the IQM of each "
                "distribution's final returns min–max normalized per panel (by the lowest and "
                "highest final return of either distribution in that panel)."
                if any_iqm
                else "."
            )
        )
    elif any_pairs:
        caption.append(
            f"A vs B: two groups of a panel that differ only in {versus}, B the panel's lowest "
            f"{versus}. P(A > B): rliable's probability of improvement of the final returns (the "
            "chance that a random run of A ends above a random run of B; 0.5: no difference)."
        )
    if 0 in published:
        caption.append(
            "Tianshou 1M: Tianshou's MuJoCo benchmark (examples/mujoco/README.md, 10 seeds, gym "
            "0.17.3's -v3/-v2 tasks; PPO's code at commit 6426a39), the max of the mean curve "
            "within 1M steps ± 1 std: compare it with the max-of-mean-curve column."
        )
    if 1 in published:
        caption.append(
            "CleanRL 1M: ppo_continuous_action.py's published table (docs/rl-algorithms/ppo.md, "
            "runs tagged pr-424, gymnasium -v4 tasks, 3 seeds), each seed's mean return over its "
            "last 100 training episodes of the stochastic policy, ± the std over seeds: closest to"
            " the final-return column, though this project evaluates the deterministic policy."
        )
    return caption
