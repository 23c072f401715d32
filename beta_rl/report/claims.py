"""The thesis' claims, each judged by one rule from the committed curves (``beta-rl-report claims``).

A claim is declared in the preset whose runs judge it (``experiment.claims`` in
``conf/experiment/<preset>.yaml``): what the thesis says, and one or more comparisons, each of a
group ``better`` (the one the thesis says is better) against a group ``than``, among the runs
``within`` (e.g. one task). A group is a set of ``key=value`` overrides; its runs are those of
``<results>/<preset>_curves.csv`` that have them, and they may differ in their seed only. The
threshold is the preset's ``experiment.thresholds.<env>``.

The rule (:func:`verdict`) reads two metrics, each with its 95% interval: P(A > B) of the final
return, and the frames to the threshold A / B. A metric says A is better when its interval lies
clear of no difference on A's side (P above 0.5, the ratio below 1), worse when on the other
side. Supported: better on one metric and worse on neither; reversed: worse on one and better on
neither; mixed: better on one, worse on the other; not supported: neither. A comparison the thesis
states the other way round ("A is *not* better than B", ``thesis: no better``) holds when the rule
finds A not better. A claim of several comparisons (every task, every replay ratio) has the
verdict they share; when they differ, it is not supported.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from beta_rl.report.runs import csv_table, labelled, presets, runs_of, settings
from beta_rl.report.stats import (
    MIN_RUNS_IQM,
    MIXED,
    NOT_SUPPORTED,
    REPS,
    REVERSED,
    SUPPORTED,
    final_poi,
    frames_ratio,
    per_run,
    verdict,
)
from beta_rl.report.tables import markdown

#: Where the committed curves are, relative to the repository root.
RESULTS = Path("docs") / "results"
#: The README's copy of claims.md lies between these lines.
BEGIN, END = "<!-- claims.md: begin -->", "<!-- claims.md: end -->"


def as_stated(found: str, thesis: str) -> str:
    """A comparison's verdict for the claim: the rule's ``found`` where the thesis says A is
    better; where it says A is no better (``thesis: no better``), A better reverses it, and no
    difference or A worse supports it."""
    if thesis == "better":
        return found
    if thesis != "no better":
        raise KeyError(f"thesis: {thesis}; allowed: better, no better")
    return {SUPPORTED: REVERSED, MIXED: MIXED}.get(found, SUPPORTED)


def combined(parts: list[str]) -> str:
    """A claim's verdict from its comparisons': the one they share, else not supported."""
    return parts[0] if len(set(parts)) == 1 else NOT_SUPPORTED


@dataclass
class Comparison:
    """One comparison of a claim, with its two metrics."""

    where: str  # ``within``: the runs compared, e.g. ``env=humanoid``
    better: str
    than: str
    thesis: str  # better | no better
    runs: tuple[int, int]
    threshold: float
    poi: tuple[float, float, float]
    ratio: tuple[float, float, float]

    @property
    def found(self) -> str:
        """The rule's verdict on "A is better than B"."""
        return verdict(self.poi[1:], self.ratio[1:])

    @property
    def part(self) -> str:
        """The verdict of this part of the claim."""
        return as_stated(self.found, self.thesis)


def _tokens(spec: str | list[str] | None) -> dict[str, str]:
    items = spec.split() if isinstance(spec, str) else list(spec or [])
    try:
        return dict(t.split("=", 1) for t in items)
    except ValueError:
        raise KeyError(f"{spec}: allowed: key=value overrides, e.g. env=humanoid") from None


def _has(run, wanted: dict[str, str]) -> bool:
    fields = {"algo": run.algo, "env": run.env, "dist": run.dist}
    overrides = settings(run)
    return all(overrides.get(k, fields.get(k)) == v for k, v in wanted.items())


def _group(table: pd.DataFrame, name: str, wanted: dict[str, str]) -> pd.DataFrame:
    """The rows of the runs that have ``wanted``: at least MIN_RUNS_IQM, apart in their seed only."""
    mine = [r for r in runs_of(table) if _has(r, wanted)]
    kinds = {frozenset((k, v) for k, v in settings(r).items() if k != "seed") for r in mine}
    if len(mine) < MIN_RUNS_IQM:
        raise KeyError(f"{name}: {len(mine)} runs have {wanted}; the rule needs {MIN_RUNS_IQM}")
    if len(kinds) > 1 or len({r.seed for r in mine}) < len(mine):
        raise KeyError(f"{name}: the runs with {wanted} differ in more than their seed")
    return table[table.run.isin([r.run for r in mine])]


def judge(preset: str, spec: dict, table: pd.DataFrame, thresholds: dict, reps: int):
    """The :class:`Comparison` of one ``compare`` entry of a claim declared in ``preset``, on the
    rows of its curves (:func:`~beta_rl.report.runs.labelled`)."""
    where = _tokens(spec.get("within"))
    a = _group(table, preset, {**where, **_tokens(spec["better"])})
    b = _group(table, preset, {**where, **_tokens(spec["than"])})
    env = sorted({*a.env, *b.env})
    if len(env) > 1 or env[0] not in thresholds:
        raise KeyError(f"{preset}: {spec}: one task with a threshold; got {env}")
    threshold = float(thresholds[env[0]])
    ga, gb = per_run(a, threshold), per_run(b, threshold)
    return Comparison(
        " ".join(f"{k}={v}" for k, v in where.items()), spec["better"], spec["than"],
        spec.get("thesis", "better"), (ga.n, gb.n), threshold, final_poi(ga, gb, reps),
        frames_ratio(ga, gb, reps),
    )  # fmt: skip


def claims(results: str | Path = RESULTS, reps: int = REPS) -> list[dict]:
    """Every claim the presets declare, judged on ``results/<preset>_curves.csv``, in claim
    order: ``{"id", "says", "earlier", "note", "comparisons", "verdict"}``.

    Raises:
        FileNotFoundError: a preset with claims but no curves file.
        KeyError: a declaration that names no runs, or runs that differ in more than the seed.
    """
    out = []
    for preset, (_, block) in presets().items():
        declared = block.get("claims") or {}
        if not declared:
            continue
        path = Path(results) / f"{preset}_curves.csv"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file (the curves of {preset}'s claims)")
        table = labelled(csv_table(path))
        for cid, claim in declared.items():
            found = [judge(preset, s, table, block["thresholds"], reps) for s in claim["compare"]]
            out.append(
                {
                    "id": cid, "says": claim["says"], "earlier": claim.get("earlier"),
                    "note": claim.get("note"), "comparisons": found,
                    "verdict": combined([c.part for c in found]),
                }
            )  # fmt: skip
    return sorted(out, key=lambda c: int(c["id"].lstrip("C")))


def _c9() -> list[str]:
    """C9 (§3.2) by quadrature: no runs, so no rule; the biases of Figure 3.1's example."""
    from beta_rl.analysis import (
        BoundarySetup,
        beta_gradient_fd,
        beta_gradient_quad,
        gaussian_gradients_quad,
    )

    setup, sigmas = BoundarySetup(), (0.1, 0.2, 0.3)
    g = [gaussian_gradients_quad(setup, s) for s in sigmas]
    beta = max(abs(beta_gradient_quad(setup, s) - beta_gradient_fd(setup, s)) for s in sigmas)
    two = " / ".join(f"{x['approach2'] - x['true']:+.3f}" for x in g)
    one = " / ".join(f"{x['approach1'] - x['extended']:+.3f}" for x in g)
    return [
        "C9", "clipping a Gaussian biases its policy gradient; the Beta does not (§3.2)",
        "quadrature, Figure 3.1's example (no runs: the rule does not apply)",
        f"bias at σ = 0.1 / 0.2 / 0.3: approach 2 {two}; approach 1 against an unbounded reward "
        f"{one}", f"Beta: at most {beta:.0e}", "—", f"**{SUPPORTED}** (exact)", "—",
    ]  # fmt: skip


def render(judged: list[dict], reps: int = REPS) -> str:
    """claims.md's text: the rule, the table (one row per comparison) and the notes."""
    head = ["claim", "the thesis says", "A vs B (runs), threshold",
            "P(A > B), final return [95% CI]", "frames to the threshold, A / B [95% CI]",
            "A vs B by the rule", "verdict", "earlier verdict (why it differs)"]  # fmt: skip
    rows = []
    for claim in judged:
        for i, c in enumerate(claim["comparisons"]):
            first = i == 0
            rows.append([
                claim["id"] if first else "", claim["says"] if first else "",
                f"{c.where + ': ' if c.where else ''}{c.better} ({c.runs[0]}) vs {c.than} "
                f"({c.runs[1]}), to {c.threshold:g}"
                + ("; the thesis: A no better" if c.thesis == "no better" else ""),
                "{:.2f} [{:.2f}, {:.2f}]".format(*c.poi),
                "{:.2f} [{:.2f}, {:.2f}]".format(*c.ratio),
                c.found if c.part == c.found else f"{c.found}: the claim's part {c.part}",
                f"**{claim['verdict']}**" if first else "",
                (claim["earlier"] or "the same") if first else "",
            ])  # fmt: skip
    rows.append(_c9())
    notes = [f"- {c['id']}: {c['note']}" for c in judged if c["note"]]
    text = [
        "Generated by `beta-rl-report claims` from `docs/results/<preset>_curves.csv` and the "
        "claims declared in `conf/experiment/<preset>.yaml`; `make test` regenerates it and "
        "compares, so edit neither this table nor its copy in the README by hand.",
        "",
        "**The rule**, one for every claim. Two metrics, each with its 95% interval (rliable's "
        f"stratified bootstrap over runs, percentile, {reps:,} replications, seed 0): P(A > B) of "
        "the final return (the mean of a run's last 3 evaluations; rliable's probability of "
        "improvement) and the frames to the preset's threshold, A / B (of the groups' IQMs; a "
        "run that never reaches it counts at the budget). A is the group the thesis says is "
        "better. A metric says A is better when its interval lies clear of no difference on A's "
        "side (P above 0.5, the ratio below 1), worse when it lies on the other side. "
        "**Supported**: better on one metric, worse on neither; **reversed**: worse on one, "
        "better on neither; **mixed**: better on one, worse on the other; **not supported**: "
        "no difference on either. Where the thesis says A is *not* better, A better reverses "
        "that part and no difference supports it. A claim of several comparisons has the "
        "verdict they share; when they differ, it is not supported.",
        "",
        "**When it was fixed**: now, after all the runs it judges. The thresholds were fixed in "
        "the presets before the runs. C1–C5 had no written rule: each earlier verdict read the "
        "metric its text discussed. C6 had a rule of this kind (better on one metric, worse on "
        "neither) before its runs, C7 and C8 after the replay ratio 0.25 runs and before any "
        "other. The last column gives the earlier verdict where it differs, and why.",
        "",
        *markdown(head, rows),
    ]
    if notes:
        text += ["", *notes]
    return "\n".join(text) + "\n"


def write(out: str | Path, results: str | Path = RESULTS, reps: int = REPS,
          readme: str | Path | None = None) -> Path:  # fmt: skip
    """Write ``out`` (claims.md) and, with ``readme``, its copy between the README's markers."""
    body = render(claims(results, reps), reps)
    out = Path(out)
    out.write_text("# The thesis' claims\n\n" + body)
    if readme is not None:
        text = Path(readme).read_text()
        if BEGIN not in text or END not in text:
            raise KeyError(f"{readme}: no {BEGIN} ... {END} block to write the table into")
        before, rest = text.split(BEGIN, 1)
        Path(readme).write_text(f"{before}{BEGIN}\n{body}{END}{rest.split(END, 1)[1]}")
    return out
