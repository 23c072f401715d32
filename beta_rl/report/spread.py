"""Reruns against committed runs: does each rerun's curve lie within the spread of the committed
seeds of its task and distribution?

``beta-rl-report spread REFERENCE SOURCE... [--where KEY=VALUE]``: for each finished run of the
sources (sweeps or curves CSVs), its final return (the mean of its last
:data:`~beta_rl.report.runs.LAST` evaluations) beside the same seed's in the reference and the
reference seeds' lowest and highest, and the share of its evaluations that lie inside the
reference seeds' pointwise range (their lowest and highest value at the same frames, where every
reference seed has one). ``--where`` keeps the reference runs with that override (e.g.
``replay_ratio=4`` of ``fig4_3_curves.csv``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from beta_rl.report.runs import LAST, load_table, runs_of, settings, sources
from beta_rl.report.tables import markdown


def _curves(table: pd.DataFrame) -> dict[tuple, pd.Series]:
    """``(env, dist, seed) → value by frames`` for every run of the table."""
    out = {}
    for _, rows in table.groupby("run", sort=False):
        r = rows.iloc[0]
        out[(r.env, r.dist, int(r.seed))] = pd.Series(rows.value.to_numpy(), rows.frames.to_numpy())
    return out


def _final(curve: pd.Series) -> float:
    return float(curve.to_numpy()[-LAST:].mean())


def spread_rows(
    reference: str | Path, source: str | Path | Sequence[str | Path], where: str | None = None
) -> list[dict]:
    """One row per run of ``source``: what :mod:`beta_rl.report.spread` reports.

    Raises:
        KeyError: a run whose task and distribution the reference has no run of.
    """
    ref = load_table(reference)
    if where is not None:
        key, _, value = where.partition("=")
        keep = [r.run for r in runs_of(ref) if settings(r).get(key) == value]
        ref = ref[ref.run.isin(keep)]
    refs = _curves(ref)
    rows = []
    for s in sources(source):
        for (env, dist, seed), curve in _curves(load_table(s)).items():
            group = {k[2]: c for k, c in refs.items() if k[:2] == (env, dist)}
            if not group:
                raise KeyError(f"{s}: no reference run of env={env} dist={dist} in {reference}")
            finals = [_final(c) for c in group.values()]
            frame = pd.concat(group.values(), axis=1).dropna()  # frames every seed has
            at = curve[curve.index.isin(frame.index)]
            lo, hi = frame.min(axis=1)[at.index], frame.max(axis=1)[at.index]
            final = _final(curve)
            rows.append({
                "env": env, "dist": dist, "seed": seed, "final": final,
                "same_seed": _final(group[seed]) if seed in group else float("nan"),
                "low": min(finals), "high": max(finals), "seeds": len(finals),
                "within": min(finals) <= final <= max(finals),
                "inside": float(((at >= lo) & (at <= hi)).mean()) if len(at) else float("nan"),
                "points": len(at),
            })  # fmt: skip
    return rows


def spread_markdown(rows: list[dict]) -> str:
    head = ["env", "dist", "seed", "rerun: final return", "committed, same seed",
            "committed seeds: lowest to highest", "final within", "evaluations inside the range"]  # fmt: skip
    body = [
        [r["env"], r["dist"], str(r["seed"]), f"{r['final']:.1f}",
         "—" if np.isnan(r["same_seed"]) else f"{r['same_seed']:.1f}",
         f"{r['low']:.1f} to {r['high']:.1f} ({r['seeds']} seeds)",
         "yes" if r["within"] else "**no**", f"{100 * r['inside']:.0f}% of {r['points']}"]
        for r in rows
    ]  # fmt: skip
    caption = (
        f"Final return: the mean of a run's last {LAST} evaluations. Evaluations inside the "
        "range: the share of the rerun's evaluations that lie between the committed seeds' "
        "lowest and highest value at the same frames."
    )
    return "\n".join([*markdown(head, body), "", caption]) + "\n"
