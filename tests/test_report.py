"""beta-rl-report's statistics on synthetic sweeps: hand-made ``metrics.csv`` curves in the layout
of a Hydra multirun (``<sweep>/<job>/.hydra/{overrides,config}.yaml``), so that every number can be
checked by hand and the whole file runs in seconds. A real sweep and its report are in
``tests/test_experiments.py``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from beta_rl.report import (
    COLUMNS,
    bootstrap_ci,
    compare,
    csv_table,
    export_curves,
    fallback_share,
    find_runs,
    iqm,
    labelled,
    load_table,
    main,
    probability_of_improvement,
    report,
    report_table,
    summarize,
    tuning,
    write_summary,
)
from beta_rl.report.runs import runs_of

REPS = 300  # bootstrap replications in tests (the product's default is 2,000)
FRAMES = np.arange(0, 1100, 100)  # 11 evaluations, budget 1,000 frames


def _job(sweep: Path, job: int, values, *, seed, dist="beta", env="pendulum", algo="ac", lr=None):
    """One finished run: its overrides, config, metrics.csv and its summary.json."""
    run = sweep / str(job)
    (run / ".hydra").mkdir(parents=True)
    overrides = [f"dist={dist}", f"seed={seed}"] + ([f"algo.lr_actor={lr}"] if lr else [])
    if env != "pendulum":
        overrides.insert(0, f"env={env}")
    OmegaConf.save(OmegaConf.create(overrides), run / ".hydra" / "overrides.yaml")
    cfg = {
        "seed": seed,
        "algo": {"name": algo} | ({"lr_actor": lr} if lr else {}),
        "env": {"name": env},
        "dist": {"name": dist} | ({"clip": "env"} if dist == "gaussian" else {}),
    }
    OmegaConf.save(OmegaConf.create(cfg), run / ".hydra" / "config.yaml")
    rows = ["frames,metric,value,wall_time"]
    rows += [f"{f},eval/return,{v:.6g},0.0" for f, v in zip(FRAMES, values, strict=True)]
    rows += [
        f"{f},train/episode_return,{v - 1:.6g},0.0" for f, v in zip(FRAMES, values, strict=True)
    ]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    write_summary(run, {"final_return": float(values[-1]), "frames": int(FRAMES[-1])})
    return run


def _sweep(tmp_path: Path, seeds: int, envs=("pendulum",), algo="ac", name="sweep") -> Path:
    """Beta learns faster and ends higher than the Gaussian, with seed-to-seed noise."""
    sweep, job = tmp_path / name, 0
    rng = np.random.default_rng(1)
    for env in envs:
        for dist, rate, top in (("beta", 0.02, -150.0), ("gaussian", 0.008, -250.0)):
            for seed in range(seeds):
                curve = (
                    top + (-1200 - top) * np.exp(-rate * FRAMES) + rng.normal(0, 20, FRAMES.size)
                )
                _job(sweep, job, curve, seed=seed, dist=dist, env=env, algo=algo)
                job += 1
    return sweep


def _curves(*runs, algo="ac", env="p") -> pd.DataFrame:
    """A labelled table of hand-made runs, each ``(label, seed, dist, frames, values)``, in one
    panel ``p``."""
    return pd.DataFrame([
        {"run": f"{label}/{seed}", "algo": algo, "env": env, "dist": dist, "options": "",
         "seed": seed, "overrides": (), "threshold": np.nan, "frames": f, "metric": "eval/return",
         "value": v, "panel": "p", "label": label}
        for label, seed, dist, frames, values in runs
        for f, v in zip(frames, values, strict=True)
    ])  # fmt: skip


def _runs(table: pd.DataFrame) -> int:
    return table.run.nunique()


def _table(capsys, *args) -> str:
    main([*map(str, args), "--reps", str(REPS)])
    return capsys.readouterr().out


def test_four_seeds_two_dists_print_iqm_intervals_and_the_probability_of_improvement(
    tmp_path, capsys
):
    sweep = _sweep(tmp_path, seeds=4)
    out = _table(capsys, sweep, "--threshold", -400)
    assert "final return: IQM [95% CI]" in out and "P(Beta > Gaussian) [95% CI]" in out
    groups = find_runs(sweep)["pendulum"]
    for label, dirs in groups.items():
        finals = np.sort([np.mean(np.loadtxt(d / "metrics.csv", delimiter=",", skiprows=1,
                                             usecols=2, max_rows=11)[-3:]) for d in dirs])  # fmt: skip
        middle = finals[1:3].mean()  # the IQM of 4 runs: the middle two
        row = next(r for r in out.splitlines() if r.startswith(f"| pendulum | {label} | 4 |"))
        assert f"| {middle:.1f} [" in row and f"| {finals.mean():.1f} [" in row
    # Every Beta run ends above every Gaussian run: P = 1 and its whole interval.
    assert "| pendulum | — | 1.00 [1.00, 1.00] |" in out
    assert "wrote " in out.splitlines()[-1]
    assert (sweep / "report.png").stat().st_size > 10000


def test_three_seeds_print_the_mean_and_no_iqm(tmp_path, capsys):
    out = _table(capsys, _sweep(tmp_path, seeds=3))
    assert "mean (n = 3): " in out and "IQM" not in out
    assert "(n = 3, 3: no interval)" in out  # no interval of 3 runs either


def test_the_two_metrics_on_a_hand_made_curve():
    frames = np.arange(6) * 100.0
    runs = _curves(
        ("g", 0, "beta", frames, np.array([0, 10, 30, 20, 25, 15.0])),
        ("g", 1, "beta", frames, np.array([0, 20, 10, 40, 15, 5.0])),
        env="pendulum",
    )
    g = summarize(runs, threshold=25.0, reps=REPS)
    # Final return: the mean of the last 3 evaluations; 20 for both runs.
    np.testing.assert_allclose(g.finals, [20.0, 20.0])
    # Tianshou's metric: the max of the mean curve [0, 15, 20, 30, 20, 10]: 30 at 300 frames,
    # with the std over runs there (20 and 40: 10).
    assert g.best_of_mean_curve == (30.0, 10.0, 300.0)
    np.testing.assert_array_equal(g.reach, [200.0, 300.0])
    assert g.stats is None and g.reach_stats is None  # 2 runs: no IQM, no interval
    # Within a budget of 400 frames: the last 3 evaluations up to 400.
    cut = summarize(runs, threshold=35.0, budget=400, reps=REPS)
    np.testing.assert_allclose(cut.finals, [25.0, 65 / 3])
    assert cut.budget == 400 and cut.best_of_mean_curve[0] == 30.0
    np.testing.assert_array_equal(cut.reached, [False, True])
    np.testing.assert_array_equal(cut.reach, [400.0, 300.0])  # never: counted at the budget


def test_frames_to_the_threshold_ratio_with_its_interval(tmp_path):
    frames = np.arange(6) * 100.0

    def group(dist, firsts):
        runs = _curves(
            *((f"dist={dist}", seed, dist, frames, np.where(frames >= first, 1.0, 0.0))
              for seed, first in enumerate(firsts))
        )  # fmt: skip
        return summarize(runs, threshold=1.0, reps=REPS)

    beta = group("beta", [100, 100, 100, 100])
    gauss = group("gaussian", [200, 200, 200, 10_000])  # the last never reaches it
    np.testing.assert_array_equal(gauss.reach, [200, 200, 200, 500])  # at the budget
    assert beta.reach_stats[0] == 100 and gauss.reach_stats[0] == 200  # IQM: the middle two
    c = compare(beta, gauss, reps=REPS)
    point, low, high = c["ratio"]
    assert point == 0.5 and low <= 0.5 <= high and low >= 100 / 500 and high <= 0.5
    # Final returns: Beta 1, 1, 1, 1; the Gaussian 1, 1, 1, 0: P = (4 wins + 12 ties / 2) / 16.
    assert c["poi"][0] == 0.625


def test_the_fall_back_share_and_which_distribution_falls_back_less():
    """C6's "unstable" (conf/experiment/fig4_2_acer.yaml): the share of a run's evaluations
    after it first reaches the threshold that lie below it, compared by P(share_B < share_G)."""
    assert fallback_share(np.array([0, 600, 400, 700, 300.0]), 500) == 2 / 3
    assert fallback_share(np.array([0, 100, 500.0]), 500) == 0.0  # reached at the last one
    assert fallback_share(np.array([0, 600, 600.0]), 500) == 0.0
    assert np.isnan(fallback_share(np.array([0, 100, 499.0]), 500))  # never reached: none
    frames = np.arange(6) * 100.0
    steady, plummets = np.array([0, 1, 1, 1, 1, 1.0]), np.array([0, 1, 0, 1, 0, 1.0])

    def group(dist, runs):
        curves = _curves(*((f"dist={dist}", s, dist, frames, v) for s, v in enumerate(runs)))
        return summarize(curves, threshold=1.0, reps=REPS)

    beta = group("beta", [steady] * 4 + [np.zeros(6)])  # the last never reaches it: left out
    gauss = group("gaussian", [plummets] * 3 + [steady])
    np.testing.assert_allclose(gauss.fallback, [0.5, 0.5, 0.5, 0.0])
    assert np.isnan(beta.fallback[-1])
    c = compare(beta, gauss, reps=REPS)
    # Beta's 4 shares of 0 against 0.5, 0.5, 0.5, 0: 12 wins and 4 ties of 16 pairs.
    point, low, high = c["steady"]
    assert point == (12 + 4 / 2) / 16 and low <= point <= high and high <= 1.0
    assert compare(gauss, beta, reps=REPS)["steady"][0] == 1 - point
    # Fewer than 4 runs that reach the threshold: the point alone.
    assert compare(group("beta", [steady] * 3), gauss, reps=REPS)["steady"][1] is None
    assert compare(group("beta", [np.zeros(6)] * 4), gauss, reps=REPS)["steady"] is None
    table = report_table([beta, gauss])
    assert "| 0.00 (0/4) |" in table and "| 0.38 (3/4) |" in table
    row = next(line for line in table.splitlines() if line.startswith("| p | — |"))
    assert row.split(" | ")[-2].startswith(f"{point:.2f} [")  # the column before the verdict


def test_each_pair_gets_the_one_rules_verdict():
    """The pairs table's verdict is the claims' rule: Beta better when it ends higher on every
    run, the Gaussian better the other way round, undecided on equal runs or when the two
    metrics disagree (Beta ends higher, the Gaussian reaches the threshold sooner), and no
    verdict below 4 runs a group."""
    frames = np.arange(4) * 100.0
    early = np.array([0, 2, 2, 2.0])  # reaches 1.5 at 100 frames, ends at 2

    def group(dist, *curves):
        rows = _curves(*((f"dist={dist}", s, dist, frames, v) for s, v in enumerate(curves)))
        return summarize(rows, threshold=1.5, reps=REPS)

    def verdict_of(a, b):
        row = next(r for r in report_table([a, b]).splitlines() if r.startswith("| p | — |"))
        return row.split(" | ")[-1].strip(" |*")

    high = [early + 1 + 0.1 * i for i in range(5)]
    low = [early + 0.01 * i for i in range(5)]
    assert verdict_of(group("beta", *high), group("gaussian", *low)) == "Beta better"
    assert verdict_of(group("beta", *low), group("gaussian", *high)) == "Gaussian better"
    assert verdict_of(group("beta", *low), group("gaussian", *low)) == "undecided"
    slow_but_higher = [np.array([0, 0, 1, 8.0]) + 0.1 * i for i in range(5)]  # 300; 3
    fast_but_lower = [early + 0.01 * i for i in range(5)]
    mixed = verdict_of(group("beta", *slow_but_higher), group("gaussian", *fast_but_lower))
    assert mixed == "undecided (mixed)"
    assert verdict_of(group("beta", *high[:3]), group("gaussian", *low)).startswith("no verdict")


def test_the_curves_csv_gives_the_same_table_as_its_sweep(tmp_path):
    sweep = _sweep(tmp_path, seeds=4, envs=("pendulum", "mountaincar"))
    csv = export_curves(sweep, tmp_path / "curves.csv")
    assert csv.read_text().splitlines()[0] == "algo,env,dist,seed,frames,value,overrides"
    assert _runs(csv_table(csv)) == 16
    # The table of the CSV is the sweep's, run for run and value for value, but for where each
    # run is (its directory, or its line of the CSV).
    table = load_table(sweep)
    assert list(table.columns) == COLUMNS and set(table.metric) == {"eval/return"}
    assert table.run.iloc[0] == str(sweep / "0") and csv_table(csv).run.iloc[0] == f"{csv}:2"
    pd.testing.assert_frame_equal(table.drop(columns="run"), csv_table(csv).drop(columns="run"))
    assert set(labelled(table).label) == {"dist=beta", "dist=gaussian"}
    _, md_sweep = report(sweep, reps=100)
    _, md_csv = report(csv, reps=100, out=tmp_path / "from_csv")
    assert md_csv.read_text() == md_sweep.read_text()
    table = md_sweep.read_text()
    # The presets' thresholds (fig4_1: Pendulum -400, MountainCar 80), and the aggregate row.
    assert "| -400 |" in table and "| 80 |" in table
    assert "| all 2 | — | " in table and "normalized IQM: Beta" in table


def test_several_sweeps_are_put_together(tmp_path, capsys):
    """One sweep per task (as Figure 4.1's runs): the report and the curves CSV of both are
    those of one sweep holding both tasks; no source is dropped."""
    both = _sweep(tmp_path, seeds=4, envs=("pendulum", "mountaincar"), name="both")
    pend = _sweep(tmp_path, seeds=4, envs=("pendulum",), name="pend")
    mc = _sweep(tmp_path, seeds=4, envs=("mountaincar",), name="mc")
    # _sweep draws the noise in order: "mc"'s curves are not "both"'s second half; so compare
    # the split sweeps with a CSV of themselves, and the task count with the joint sweep.
    csv = export_curves([pend, mc], tmp_path / "curves.csv")
    assert _runs(csv_table(csv)) == 16 == _runs(csv_table(export_curves(both, tmp_path / "b.csv")))
    _, md_dirs = report([pend, mc], reps=100, out=tmp_path / "dirs")
    _, md_csv = report(csv, reps=100, out=tmp_path / "csv")
    assert md_csv.read_text() == md_dirs.read_text()
    assert "| mountaincar | dist=beta | 4 |" in md_dirs.read_text()
    assert "| pendulum | dist=beta | 4 |" in md_dirs.read_text()
    out = _table(capsys, pend, mc, "--out", tmp_path / "cli", "--curves", tmp_path / "c.csv")
    assert "| all 2 | — | " in out and _runs(csv_table(tmp_path / "c.csv")) == 16
    # A committed CSV takes the runs of a later sweep: the same file as both sweeps' at once.
    grown = export_curves([export_curves(pend, tmp_path / "grown.csv"), mc], tmp_path / "grown.csv")
    assert grown.read_bytes() == csv.read_bytes()
    with pytest.raises(KeyError, match="is also in"):
        export_curves([grown, mc], tmp_path / "twice.csv")
    with pytest.raises(KeyError, match="is in two of"):
        report([grown, mc], reps=100, out=tmp_path / "twice")
    # The command: the table reads the sources before --curves rewrites one of them.
    export_curves(pend, tmp_path / "cmd.csv")
    cmd = tmp_path / "cmd.csv"
    main([str(cmd), str(mc), "--reps", "100", "--out", str(tmp_path / "cmd"), "--curves", str(cmd)])
    assert (tmp_path / "cmd" / "report.md").read_text() == md_dirs.read_text()
    assert cmd.read_bytes() == csv.read_bytes()
    # A sweep with no finished run yet is left out, with a line; all of them empty is an error.
    (tmp_path / "empty").mkdir()
    _, md_more = report([pend, mc, tmp_path / "empty"], reps=100, out=tmp_path / "more")
    assert md_more.read_text() == md_dirs.read_text()
    assert f"no finished runs under {tmp_path / 'empty'}; left out" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no finished runs under"):
        report([tmp_path / "empty", tmp_path / "empty"], reps=100, out=tmp_path / "none")


def test_sweeps_that_differ_in_one_override_stay_apart(tmp_path):
    # Within each sweep every run has the same lr (so it is not in that sweep's labels); put
    # together, the lr is what tells the two sweeps' runs apart.
    for name, lr in (("a", 0.1), ("b", 0.3)):
        for seed in range(2):
            curve = -1000 + (lr * 1000) * np.ones(FRAMES.size) + seed
            _job(tmp_path / name, seed, curve, seed=seed, lr=lr)
    assert set(labelled(load_table(tmp_path / "a")).label) == {"runs"}
    _, md = report([tmp_path / "a", tmp_path / "b"], reps=100, out=tmp_path / "out")
    rows = [r for r in md.read_text().splitlines() if r.startswith("| pendulum | algo.lr_actor=")]
    assert len(rows) == 2 and "| 2 |" in rows[0] and "| 2 |" in rows[1]


def test_the_committed_curves_of_figure_4_1_give_the_table(tmp_path, capsys):
    committed = Path(__file__).parents[1] / "docs" / "results" / "fig4_1_curves.csv"
    out = _table(capsys, committed, "--out", tmp_path)
    rows = [r for r in out.splitlines() if r.startswith("| pendulum | dist=")]
    assert len(rows) == 2 and all("| 10 | 400,000 |" in r for r in rows)
    assert "| -400 |" in rows[0] and "P(Beta > Gaussian)" in out
    table = csv_table(committed)
    beta = table[(table.env == "pendulum") & (table.dist == "beta")]
    finals = sorted(beta.groupby("run").value.agg(lambda v: np.mean(v.to_numpy()[-3:])))
    assert f"| {np.mean(finals[2:8]):.1f} [" in rows[0]  # IQM of 10: the middle 6 (trim 2.5 → 2)
    mc = [r for r in out.splitlines() if r.startswith("| mountaincar | dist=")]
    assert len(mc) == 2 and all("| 10 | 200,000 |" in r and "| 80 |" in r for r in mc)


@pytest.mark.slow  # ~20 s: composes the overrides of the 535 committed tuning runs
def test_the_committed_tuning_curves_give_the_tuned_defaults(tmp_path):
    committed = Path(__file__).parents[1] / "docs" / "results" / "fig4_1_tune_curves.csv"
    table = tuning(committed, write=tmp_path)
    tuned = Path(__file__).parents[1] / "conf" / "tuned"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in tuned.iterdir())
    for p in tmp_path.iterdir():
        assert OmegaConf.load(p) == OmegaConf.load(tuned / p.name), p.name
    assert table.count("**") == 4 * 4  # one winner per (task, dist)


def test_the_committed_trpo_reruns_give_their_table(tmp_path, capsys):
    committed = Path(__file__).parents[1] / "docs" / "results" / "fig4_2_trpo_curves.csv"
    out = _table(capsys, committed, "--out", tmp_path)
    rows = [r for r in out.splitlines() if r.startswith("| inverted_pendulum | dist=")]
    assert len(rows) == 2 and all("| 10 | 1,004,800 |" in r and "| 500 |" in r for r in rows)
    # 10 seeds per task and dist (their numbers: the slow test below; the claims: test_claims.py).
    rows = [r for r in out.splitlines() if r.startswith("| inverted_double_pendulum | dist=")]
    assert len(rows) == 2 and all("| 10 | 1,011,968 |" in r and "| 4670.5 |" in r for r in rows)
    rows = [r for r in out.splitlines() if r.startswith("| humanoid | dist=")]
    assert len(rows) == 2 and all("| 10 | 1,000,960 |" in r and "| 287.9 |" in r for r in rows)


def test_the_committed_atv_reruns_give_their_tables(tmp_path, capsys):
    """The groups and pairs of both ATV tables (their numbers: test_the_committed_tables_are_
    what_their_curves_give, and the claims, tests/test_claims.py)."""
    committed = Path(__file__).parents[1] / "docs" / "results" / "fig4_3_curves.csv"
    out = _table(capsys, committed, "--panel", "replay_ratio", "--out", tmp_path)
    for r in ("0.25", "1", "4"):
        rows = [x for x in out.splitlines() if x.startswith(f"| replay_ratio={r} | dist=")]
        assert len(rows) == 2 and all("| 5 | 500,000 |" in x and "| 22.05 |" in x for x in rows)
        assert f"| replay_ratio={r} | — | " in out
    assert "| all 3 | — | " in out
    out = _table(
        capsys, committed, "--panel", "dist", "--versus", "replay_ratio", "--out", tmp_path
    )
    for dist in ("beta", "gaussian"):
        for r in ("1", "4"):
            assert f"| dist={dist} | replay_ratio={r} vs replay_ratio=0.25 | " in out


def test_the_committed_acer_reruns_give_their_table(tmp_path, capsys):
    committed = Path(__file__).parents[1] / "docs" / "results" / "fig4_2_acer_curves.csv"
    lines = _table(capsys, committed, "--out", tmp_path).splitlines()
    for env, n in (("inverted_pendulum", 10), ("inverted_double_pendulum", 10), ("humanoid", 5)):
        rows = [r for r in lines if r.startswith(f"| {env} | dist=")]
        assert len(rows) == 2 and all(f"| {n} | 1,000,000 |" in r for r in rows)
        assert f"({n}/{n} reach it)" in rows[0]
        assert sum(r.startswith(f"| {env} | — | ") for r in lines) == 1


@pytest.mark.slow  # ~40 s: every table at the committed 2,000 replications
@pytest.mark.parametrize(
    "name, panel, versus",
    [
        ("fig4_1", "env", "dist"),
        ("fig4_2_trpo", "env", "dist"),
        ("fig4_2_acer", "env", "dist"),
        ("fig4_3", "replay_ratio", "dist"),
        ("fig4_3", "dist", "replay_ratio"),
        ("mujoco_ppo", "env", "dist"),
    ],
)
def test_the_committed_tables_are_what_their_curves_give(name, panel, versus):
    """docs/results/<preset>.md holds the report's tables of its curves, number for number;
    the README holds mujoco_ppo's Beta-against-Gaussian table."""
    results = Path(__file__).parents[1] / "docs" / "results"
    curves = labelled(csv_table(results / f"{name}_curves.csv"), panel)
    groups = dict(iter(curves.groupby(["panel", "label"])))
    table = report_table([summarize(groups[k]) for k in sorted(groups)], panel, versus=versus)
    blocks = table.split("\n\n")[:2]  # the groups' table and the pairs' (not the caption)
    for block in blocks if versus == "dist" else blocks[1:]:  # C8's page: its pairs only
        assert block in (results / f"{name}.md").read_text()
    if name == "mujoco_ppo":
        readme = (Path(__file__).parents[1] / "README.md").read_text()
        begin, end = (
            readme.index("<!-- mujoco_ppo: begin -->"),
            readme.index("<!-- mujoco_ppo: end -->"),
        )
        assert blocks[1] in readme[begin:end]


def test_the_mujoco_benchmarks_curves_hold_whole_tasks():
    """docs/results/mujoco_ppo_curves.csv: each task it has, whole (issue 33: seeds 0-4 of both
    distributions, each run to 1M frames with an evaluation every 20,480 frames or so), and only
    the preset's runs; its page names those tasks."""
    results = Path(__file__).parents[1] / "docs" / "results"
    table = pd.read_csv(results / "mujoco_ppo_curves.csv")
    tasks = {"hopper", "walker2d", "halfcheetah", "ant", "humanoid", "inverted_double_pendulum",
             "inverted_pendulum", "swimmer", "reacher"}  # fmt: skip
    assert set(table.env) <= tasks and (table.algo == "ppo").all()
    assert table.overrides.str.contains("+experiment=mujoco_ppo", regex=False).all()
    for env, runs in table.groupby("env"):
        seeds = runs.groupby(runs.dist.str.split("[").str[0]).seed.unique()
        assert sorted(seeds.index) == ["beta", "gaussian"], env  # gaussian[clip=env;...]
        assert all(sorted(s) == [0, 1, 2, 3, 4] for s in seeds), env
        per_run = runs.groupby(["dist", "seed"]).frames
        assert (per_run.max() >= 1_000_000).all() and (per_run.size() >= 50).all(), env
    page = (results / "mujoco_ppo.md").read_text()
    assert f"{table.env.nunique()} of 9 tasks" in page.splitlines()[0]
    assert all(f"| {env} | dist=beta |" in page for env in set(table.env))


def test_trpo_rows_carry_tianshous_published_figure(tmp_path, capsys):
    sweep = _sweep(tmp_path, seeds=3, envs=("humanoid",), algo="trpo")
    out = _table(capsys, sweep)
    assert "Tianshou 1M" in out and "| 810.1 ± 126.1 |" in out
    assert "CleanRL" not in out  # no published TRPO figure of CleanRL's
    assert "| 287.9 |" in out  # fig4_2_trpo's threshold for Humanoid


def test_the_installed_command_on_a_sweep(tmp_path):
    sweep = _sweep(tmp_path, seeds=2)
    script = Path(sys.executable).with_name("beta-rl-report")
    out = subprocess.run(
        [str(script), str(sweep), "--reps", "100"], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    png, md = (Path(p) for p in out.stdout.strip().splitlines()[-1][len("wrote ") :].split(" and "))
    assert png.stat().st_size > 5000 and md.read_text() in out.stdout


#: The command's code, run where pandas does not import (as without the report extra).
WITHOUT_PANDAS = """
import sys

class NoPandas:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "pandas":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

sys.meta_path.insert(0, NoPandas())
from beta_rl.report import main

main()
"""


def test_without_the_report_extra_the_command_is_one_line_and_exit_code_2(tmp_path):
    for argv in (["claims", "--results", str(tmp_path)], [str(tmp_path)]):
        out = subprocess.run(
            [sys.executable, "-c", WITHOUT_PANDAS, *argv],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 2 and out.stdout == "", out.stderr[-2000:]
        assert out.stderr == (
            "beta-rl-report: error: needs the report extra (No module named 'pandas'); "
            "allowed: pip install 'beta-rl[report]'\n"
        )


def test_every_exported_name_is_its_modules():
    """The package imports its names on first use: each one listed resolves, and ``tuning`` is
    the function (no module of the package has an exported name)."""
    import beta_rl.report as package

    assert sorted(package.__all__) == sorted([*package._LAZY, "main"])
    for name in package.__all__:
        assert getattr(package, name) is getattr(
            sys.modules[package._LAZY.get(name, "beta_rl.report.cli")], name
        )
    assert package.tuning.__module__ == "beta_rl.report.tuned"


def test_versus_compares_the_values_of_another_override(tmp_path, capsys):
    """``--panel dist --versus KEY`` (C8: does a higher replay ratio help each distribution?):
    per distribution, each value of KEY against the lowest, in numeric order."""
    sweep, job = tmp_path / "sweep", 0
    for dist in ("beta", "gaussian"):
        for lr, level in ((0.1, -100.0), (0.01, -300.0), (0.05, -200.0)):
            for seed in range(4):
                # The Gaussian: the same return whatever the lr or seed.
                top = level + seed if dist == "beta" else -300.0
                _job(sweep, job, np.full(FRAMES.size, top), seed=seed, dist=dist, lr=lr)
                job += 1
    out = _table(capsys, sweep, "--panel", "dist", "--versus", "algo.lr_actor", "--threshold", -250)
    assert "| dist | group: A vs B | P(A > B) [95% CI] |" in out
    row = "| dist=beta | algo.lr_actor=0.1 vs algo.lr_actor=0.01 | 1.00 [1.00, 1.00] | +200.0 | "
    assert row in out and "| dist=beta | algo.lr_actor=0.05 vs algo.lr_actor=0.01 | 1.00 [" in out
    # Equal runs: P = 0.5 exactly (every pair a tie), and no 'all' row across the panels.
    row = "| dist=gaussian | algo.lr_actor=0.1 vs algo.lr_actor=0.01 | 0.50 [0.50, 0.50] | +0.0 | "
    assert row in out
    assert "| all " not in out and "B the panel's lowest algo.lr_actor" in out
    with pytest.raises(SystemExit) as exit_:
        main([str(sweep), "--panel", "dist", "--versus", "seed"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "--versus seed" in err


def test_a_bad_panel_is_one_line_and_exit_code_2(tmp_path, capsys):
    sweep = _sweep(tmp_path, seeds=1)
    with pytest.raises(SystemExit) as exit_:
        main([str(sweep), "--panel", "replay_ratio"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "--panel replay_ratio" in err


def test_tuning_table_of_a_synthetic_sweep(tmp_path):
    sweep = tmp_path / "tune"
    for job, (lr, seed, level) in enumerate(
        [(0.1, 100, -200.0), (0.1, 101, -220.0), (0.01, 100, -100.0), (0.01, 101, -500.0)]
    ):
        _job(sweep, job, np.full(FRAMES.size, level), seed=seed, lr=lr)
    table = tuning(sweep)
    assert (
        "| ac | pendulum | beta | **lr_actor=0.1** | 100,101 | -200.0, -220.0 | **-210.0** |"
        in table
    )
    assert "| lr_actor=0.01 | 100,101 | -100.0, -500.0 | -300.0 |" in table


def test_iqm_and_bootstrap_interval():
    x = np.array([1.0, 2.0, 3.0, 4.0, 100.0, -50.0, 2.5, 3.5])
    assert iqm(x) == np.mean(np.sort(x)[2:6])  # the middle half
    low, high = bootstrap_ci(x, reps=REPS)
    assert low <= iqm(x) <= high and low < high
    assert bootstrap_ci(x, reps=REPS) == (low, high)  # seeded
    assert bootstrap_ci(np.full(5, 7.0), reps=REPS) == (7.0, 7.0)
    state = np.random.get_state()[1].copy()
    bootstrap_ci(x, reps=10)
    assert (np.random.get_state()[1] == state).all()  # numpy's global generator left as it was


def test_iqm_and_the_probability_of_improvement_are_rliables_bit_for_bit():
    """The two statistics inside every bootstrap, computed without scipy's dispatch: equal to
    rliable's ``aggregate_iqm`` and ``probability_of_improvement``, ties and several tasks
    included."""
    from rliable import metrics

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4, 5, 7, 10, 21):
        for _ in range(10):
            x = rng.normal(size=(n, 3))
            y = np.round(rng.normal(size=(n + 2, 3)), 1)
            x[: n // 2] = np.round(x[: n // 2], 1)  # ties with y
            assert iqm(x) == metrics.aggregate_iqm(x)
            assert probability_of_improvement(x, y) == metrics.probability_of_improvement(x, y)
            assert probability_of_improvement(x, x) == 0.5


def test_a_run_is_finished_by_its_summary_or_an_older_runs_learning_curve(tmp_path, capsys):
    sweep = _sweep(tmp_path, seeds=1)
    runs = sorted(p for p in sweep.iterdir())
    summary = json.loads((runs[0] / "summary.json").read_text())
    table = load_table(sweep)
    first = table[table.run == str(runs[0])].value.to_numpy()
    assert summary["frames"] == 1000 and summary["final"] == pytest.approx(
        np.mean(first[-3:]), abs=1e-3
    )
    (runs[0] / "summary.json").unlink()  # unfinished: skipped
    (runs[1] / "summary.json").unlink()
    (runs[1] / "learning_curve.png").write_bytes(b"")  # a run older than the summary
    assert [r.dist for r in runs_of(load_table(sweep))] == ["gaussian"]
    assert f"skipping unfinished run {runs[0]}" in capsys.readouterr().err


def test_behaviour_gives_each_runs_final_length_velocity_and_distance(tmp_path, capsys):
    """Per run the mean of its last 3 evaluations of each behaviour metric; the CSV it writes
    gives the same table; a run without the velocity (a task with none) shows a dash."""
    from beta_rl.report import behaviour_table

    sweep = tmp_path / "sweep"
    for job, (dist, seed, speed) in enumerate([("beta", 0, 0.1), ("beta", 1, 0.3),
                                                ("gaussian", 0, 2.0)]):  # fmt: skip
        run = _job(sweep, job, np.linspace(0, 5000, FRAMES.size), seed=seed, dist=dist,
                   env="humanoid")  # fmt: skip
        extra = [f"{f},eval/episode_length,{1000 if i > 5 else 100},0.0"
                 for i, f in enumerate(FRAMES)]  # fmt: skip
        extra += [f"{f},eval/x_velocity,{speed * i / 10:.6g},0.0" for i, f in enumerate(FRAMES)]
        extra += [f"{f},eval/distance,{speed * i * 1.5:.6g},0.0" for i, f in enumerate(FRAMES)]
        with open(run / "metrics.csv", "a") as f:
            f.write("\n".join(extra) + "\n")
    _job(sweep, 3, np.full(FRAMES.size, 9000.0), seed=0, env="inverted_double_pendulum")
    table = behaviour_table(sweep)
    seed1 = table[(table.env == "humanoid") & (table.dist == "beta") & (table.seed == 1)].iloc[0]
    assert seed1["eval/return"] == pytest.approx(np.mean(np.linspace(0, 5000, 11)[-3:]))
    assert seed1["eval/episode_length"] == 1000
    assert seed1["eval/x_velocity"] == pytest.approx(0.3 * 0.9)  # i = 8, 9, 10
    assert seed1["eval/distance"] == pytest.approx(0.3 * 9 * 1.5)
    assert np.isnan(table[table.env == "inverted_double_pendulum"].iloc[0]["eval/x_velocity"])
    out = tmp_path / "behaviour.csv"
    main(["behaviour", str(sweep), "--csv", str(out), "--out", str(tmp_path / "b.md")])
    text = capsys.readouterr().out
    assert "| gaussian[clip=env] | 1 | 4500.0 | 1000 | 1.80 | 27.0 |" in text
    assert "| beta | 2 | 4500.0 | 1000 | 0.18 (0.09 to 0.27) | 2.7 (1.3 to 4.0) |" in text
    assert "| beta, seed 0 | 9000.0 | — | — | — |" in text  # inverted_double_pendulum
    pd.testing.assert_frame_equal(behaviour_table(out), table, check_exact=False, rtol=1e-5)
    assert (tmp_path / "b.md").read_text() == text


def test_spread_sets_each_rerun_beside_the_reference_seeds(tmp_path, capsys):
    """A rerun inside the reference seeds' range at every evaluation, and one below it."""
    ref = tmp_path / "ref"
    for seed in range(3):
        _job(ref, seed, np.linspace(0, 100 + 10 * seed, FRAMES.size), seed=seed)
    rerun = tmp_path / "rerun"
    _job(rerun, 0, np.linspace(0, 105, FRAMES.size), seed=0)
    _job(rerun, 1, np.linspace(0, 50, FRAMES.size), seed=1)
    main(["spread", str(ref), str(rerun)])
    out = capsys.readouterr().out
    top = np.linspace(0, 105, FRAMES.size)[-3:].mean()
    assert f"| pendulum | beta | 0 | {top:.1f} | {np.linspace(0, 100, 11)[-3:].mean():.1f} |" in out
    assert "| yes | 100% of 11 |" in out
    assert "| **no** | 9% of 11 |" in out  # seed 1: only frame 0 (all curves start at 0)


def test_the_readmes_acer_reruns_are_what_their_curves_give():
    from beta_rl.report.spread import spread_markdown, spread_rows

    results = Path(__file__).parents[1] / "docs" / "results"
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    for name, where in (("fig4_2_acer", None), ("fig4_3", "replay_ratio=4")):
        rows = spread_rows(results / f"{name}_curves.csv", results / f"{name}_reruns_curves.csv",
                           where)  # fmt: skip
        assert spread_markdown(rows) in readme


def test_the_committed_behaviour_table_is_what_its_csv_gives():
    from beta_rl.report.behaviour import behaviour_markdown, behaviour_table

    results = Path(__file__).parents[1] / "docs" / "results"
    table = behaviour_table(results / "mujoco_ppo_behaviour.csv")
    assert behaviour_markdown(table) == (results / "mujoco_ppo_behaviour.md").read_text()
