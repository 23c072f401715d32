"""The claims table: one rule, computed from the committed curves and the presets' declarations.

``docs/results/claims.md`` and its copy in the README are what ``beta-rl-report claims`` writes
from ``docs/results/*_curves.csv`` (2,000 replications, seed 0, as committed: about 10 s on one
core), so a number edited by hand in either fails here."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from beta_rl.report import claims as cl
from beta_rl.report.cli import _argv, main
from beta_rl.report.runs import csv_table, labelled, presets
from beta_rl.report.stats import REPS

ROOT = Path(__file__).parents[1]


CLAIMS_MD = ROOT / "docs" / "results" / "claims.md"


def _block(readme: str) -> str:
    """The README's copy of claims.md."""
    return readme.split(cl.BEGIN + "\n", 1)[1].split(cl.END, 1)[0]


def test_the_rule_on_every_kind_of_interval():
    better, none, worse = (0.6, 0.9), (0.4, 0.7), (0.1, 0.45)  # P(A > B)
    faster, level, slower = (0.5, 0.9), (0.8, 1.2), (1.1, 1.3)  # frames A / B
    assert cl.verdict(better, level) == cl.verdict(none, faster) == cl.SUPPORTED
    assert cl.verdict(better, faster) == cl.SUPPORTED
    assert cl.verdict(worse, level) == cl.verdict(none, slower) == cl.REVERSED
    assert cl.verdict(worse, slower) == cl.REVERSED
    assert cl.verdict(better, slower) == cl.verdict(worse, faster) == cl.MIXED
    assert cl.verdict(none, level) == cl.NOT_SUPPORTED
    # An interval that touches no difference shows none: [0.5, 0.9] is not above 0.5.
    assert cl.verdict((0.5, 0.9), (0.6, 1.0)) == cl.NOT_SUPPORTED
    assert cl.verdict(better, None) == cl.SUPPORTED  # no threshold: the final return alone
    # The thesis says A is no better: A better reverses that part; no difference supports it.
    assert cl.as_stated(cl.SUPPORTED, "no better") == cl.REVERSED
    assert cl.as_stated(cl.NOT_SUPPORTED, "no better") == cl.SUPPORTED
    assert cl.as_stated(cl.REVERSED, "no better") == cl.SUPPORTED
    assert cl.as_stated(cl.MIXED, "no better") == cl.MIXED
    with pytest.raises(KeyError, match="thesis: worse"):
        cl.as_stated(cl.SUPPORTED, "worse")
    # A claim of several comparisons: the verdict they share, else not supported.
    assert cl.combined([cl.SUPPORTED] * 3) == cl.SUPPORTED
    assert cl.combined([cl.MIXED]) == cl.MIXED
    assert cl.combined([cl.SUPPORTED, cl.SUPPORTED, cl.REVERSED]) == cl.NOT_SUPPORTED


def test_claims_md_and_the_readme_are_what_the_curves_give():
    """The one test that computes the claims (about 10 s of CPU at the committed 2,000
    replications); the others read the committed file it checks."""
    judged = cl.claims(ROOT / "docs" / "results", REPS)
    assert {c["id"]: c["verdict"] for c in judged} == {
        "C1": cl.MIXED,  # Beta ends higher, reaches 80 later
        "C2": cl.REVERSED,  # the Gaussian ends higher; no difference in speed
        "C3": cl.NOT_SUPPORTED,
        "C4": cl.MIXED,  # Beta ends higher, reaches the threshold later
        "C5": cl.MIXED,
        "C6": cl.NOT_SUPPORTED,
        "C7": cl.SUPPORTED,  # faster at every ratio, the final returns level
        "C8": cl.NOT_SUPPORTED,  # replay helps both
    }
    body = cl.render(judged, REPS)
    assert CLAIMS_MD.read_text() == "# The thesis' claims\n\n" + body, (
        "run: beta-rl-report claims --readme README.md"
    )
    assert _block((ROOT / "README.md").read_text()) == body


def test_every_verdict_follows_from_its_two_intervals():
    rows = re.findall(
        r"\| (\d\.\d\d) \[(\d\.\d\d), (\d\.\d\d)\] \| (\d\.\d\d) \[(\d\.\d\d), (\d\.\d\d)\] \| "
        r"([a-z ]+)",
        CLAIMS_MD.read_text(),
    )
    assert len(rows) == 13  # C1–C5 one comparison each, C6 and C7 three, C8 two
    for row in rows:
        p, r = [float(x) for x in row[1:3]], [float(x) for x in row[4:6]]
        assert cl.verdict(p, r) == row[6].strip()


def test_a_hand_edited_number_is_caught(tmp_path, capsys):
    readme = tmp_path / "README.md"
    edited = (ROOT / "README.md").read_text().replace("6.42 [5.92, 6.83]", "6.40 [5.92, 6.83]")
    readme.write_text(edited)
    assert _block(edited) != CLAIMS_MD.read_text().split("\n", 2)[2]
    # The command puts the computed table back (cheaply: 50 replications).
    results = tmp_path / "results"
    results.mkdir()
    for name in ("fig4_1", "fig4_2_trpo", "fig4_2_acer", "fig4_3"):
        curves = f"{name}_curves.csv"
        (results / curves).write_bytes((ROOT / "docs" / "results" / curves).read_bytes())
    main(["--claims", "--results", str(results), "--readme", str(readme), "--reps", "50"])
    assert "wrote" in capsys.readouterr().out
    block = _block(readme.read_text())
    assert block == (results / "claims.md").read_text().split("\n", 2)[2]
    assert "50 replications" in block and block.count("| C") == 9
    with pytest.raises(SystemExit) as exit_:
        main(["claims", "--results", str(tmp_path / "nowhere")])
    assert exit_.value.code == 2 and "nowhere" in capsys.readouterr().err


def test_each_claim_declares_its_groups_and_the_thesis_direction():
    declared = {
        cid: c for _, block in presets().values() for cid, c in block.get("claims", {}).items()
    }
    assert sorted(declared) == [f"C{i}" for i in range(1, 9)]
    # C3: the thesis expects the Gaussian to be better.
    assert declared["C3"]["compare"] == [
        {"within": "env=inverted_pendulum", "better": "dist=gaussian", "than": "dist=beta"}
    ]
    assert declared["C8"]["compare"][1]["thesis"] == "no better"


def test_a_declaration_that_names_no_runs_or_mixed_runs_is_an_error():
    curves = pd.DataFrame([
        {"run": f"{d}/{s}", "algo": "ac", "env": "pendulum", "dist": d, "options": "", "seed": s,
         "overrides": (f"dist={d}", f"seed={s}", *(["lr=0.1"] if s == 3 else [])),
         "threshold": np.nan, "frames": f, "metric": "eval/return", "value": f + s}
        for d in ("beta", "gaussian")
        for s in range(4)
        for f in range(0, 500, 100)
    ])  # fmt: skip
    spec = {"within": "env=pendulum", "better": "dist=beta", "than": "dist=gaussian"}
    with pytest.raises(KeyError, match="differ in more than their seed"):
        cl.judge("p", spec, curves, {"pendulum": 100}, 10)
    with pytest.raises(KeyError, match="0 runs have"):
        cl.judge("p", {**spec, "better": "dist=beta_mixture"}, curves, {"pendulum": 100}, 10)
    with pytest.raises(KeyError, match="key=value"):
        cl.judge("p", {**spec, "within": "pendulum"}, curves, {"pendulum": 100}, 10)


def test_the_earlier_flags_are_subcommands(tmp_path, capsys):
    assert _argv(["runs/sweep", "--panel", "replay_ratio"]) == [
        "table", "runs/sweep", "--panel", "replay_ratio",
    ]  # fmt: skip
    assert _argv(["--tuning", "a.csv", "b"]) == ["tuning", "a.csv", "b"]
    assert _argv(["--rollouts", "out.png", "r1", "r2", "--episodes", "1"]) == [
        "rollouts", "out.png", "r1", "r2", "--episodes", "1",
    ]  # fmt: skip
    assert _argv(["r1", "--rollouts", "out.png"]) == ["rollouts", "out.png", "r1"]
    assert _argv(["--claims"]) == ["claims"] and _argv(["claims"]) == ["claims"]
    with pytest.raises(SystemExit) as exit_:  # the earlier flag, a bad path: one line
        main(["--tuning", str(tmp_path / "missing.csv")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "missing.csv" in err


#: Intervals in the results pages' prose that come from curves no docs/results table holds (the
#: diagnostic MountainCar seeds, the 8-seed and the pre-stage-2 states of two claims): listed so
#: that any other interval typed into a page fails below.
NOT_TABULATED = {
    "97.5 [97.2, 97.8]",
    "19,968 [19,968, 24,960]",
    "119,808 [113,152, 133,120]",
    "0.43 [0.18, 0.71]",
    "1.05 [0.57, 2.09]",
    "0.3 [95.1, 95.5]",
    "0.3 [94.4, 94.8]",
    "0.81 [0.58, 1.00]",
}
INTERVAL = r"-?[\d,]+(?:\.\d+)?"
INTERVAL = rf"{INTERVAL} \[{INTERVAL}, {INTERVAL}\]"


def test_every_interval_in_the_readme_and_the_results_pages_is_a_generated_one():
    """Each ``x [lo, hi]`` of the README is claims.md's (the MuJoCo benchmark's table:
    docs/results/mujoco_ppo.md's), and each of the results pages' prose is
    in claims.md or in a docs/results table (those tables are regenerated from their curves by
    test_report.py's slow test)."""
    tables = "".join(p.read_text() for p in (ROOT / "docs" / "results").glob("*.md"))
    generated = set(re.findall(INTERVAL, tables))
    claims = set(re.findall(INTERVAL, (ROOT / "docs" / "results" / "claims.md").read_text()))
    readme = (ROOT / "README.md").read_text()
    begin, end = (
        readme.index("<!-- mujoco_ppo: begin -->"),
        readme.index("<!-- mujoco_ppo: end -->"),
    )
    assert set(re.findall(INTERVAL, readme[:begin] + readme[end:])) <= claims
    # The MuJoCo benchmark's table: mujoco_ppo.md's (the slow test compares the two blocks).
    benchmark = (ROOT / "docs" / "results" / "mujoco_ppo.md").read_text()
    assert set(re.findall(INTERVAL, readme[begin:end])) <= set(re.findall(INTERVAL, benchmark))
    pages = "".join(p.read_text() for p in (ROOT / "docs" / "results-pages").glob("*.md"))
    found = set(re.findall(INTERVAL, pages))
    assert found - NOT_TABULATED <= generated
    assert found >= NOT_TABULATED  # a listed one gone from the pages leaves the list


def test_the_numbers_in_the_prose_of_c5_and_c6_are_the_curves():
    """Two sentences whose numbers are no table's: TRPO Humanoid's last run to the threshold, and
    the fall-back shares of the three ACER InvertedPendulum Gaussian runs that fall back most."""
    from beta_rl.report.stats import per_run

    def groups(name: str) -> dict:
        table = labelled(csv_table(ROOT / "docs" / "results" / f"{name}_curves.csv"))
        return dict(iter(table.groupby(["env", "dist"])))

    trpo = groups("fig4_2_trpo")
    last = max(per_run(trpo[("humanoid", d)]).reach.max() for d in ("beta", "gaussian"))
    assert f"(by {last:,.0f} frames)" in (ROOT / "docs" / "results" / "fig4_2_trpo.md").read_text()
    shares = np.sort(per_run(groups("fig4_2_acer")[("inverted_pendulum", "gaussian")]).fallback)
    top = ", ".join(f"{s:.2f}" for s in shares[-3:])
    page = " ".join((ROOT / "docs" / "results-pages" / "fig4_2_acer.md").read_text().split())
    assert f"(shares {top})" in page and f"{shares.mean():.0%} of their later" in page
