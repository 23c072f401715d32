"""A small real multirun sweep, then the report on its directory."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from beta_rl.loggers import read_metrics
from beta_rl.report import bootstrap_ci, export_curves, final_return, find_runs, iqm, report


def test_sweep_then_report_agrees_with_the_runs(main, tmp_path):
    """The sweep in this process (cli.main), the report through its installed command."""
    sweep = tmp_path / "sweep"
    result = main(
        "-m",
        "dist=beta,gaussian",
        "seed=0,1",
        "total_frames=320",
        "logger=none",
        "eval.episodes=2",
        "eval.interval_frames=160",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("beta-rl: done") == 4
    groups = find_runs(sweep)
    assert set(groups) == {"pendulum"}
    assert {k: len(v) for k, v in groups["pendulum"].items()} == {
        "dist=beta": 2,
        "dist=gaussian": 2,
    }
    # The installed command, as a user runs it; it prints the table and the files it wrote.
    script = Path(sys.executable).with_name("beta-rl-report")
    out = subprocess.run([str(script), str(sweep)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    png, md = (Path(p) for p in out.stdout.strip().splitlines()[-1][len("wrote ") :].split(" and "))
    assert png.stat().st_size > 5000 and md.read_text() in out.stdout
    table = md.read_text()
    for label, dirs in groups["pendulum"].items():
        finals = np.array(
            [np.mean([v for _, v in read_metrics(d)["eval/return"][-3:]]) for d in dirs]
        )
        assert final_return(dirs[0]) == finals[0]
        row = f"| pendulum | {label} | 2 | {finals.mean():.1f} ± {finals.std():.1f} | "
        assert row in table and f"{row}{finals.mean():.1f} [" in table
        assert "— (n = 2)" in table  # no IQM of 2 runs
    # Beta against Gaussian (final means), and the threshold column.
    beta, gauss = (
        np.mean([final_return(d) for d in groups["pendulum"][k]])
        for k in ("dist=beta", "dist=gaussian")
    )
    # Pendulum's returns are negative: a ratio would read backwards, so only the difference.
    assert f"| pendulum | — | — | {beta - gauss:+.1f} |" in table
    curves = export_curves(sweep, tmp_path / "curves.csv").read_text().splitlines()
    assert curves[0] == "algo,env,dist,seed,frames,value"
    n_evals = sum(
        len(read_metrics(d)["eval/return"]) for runs in groups["pendulum"].values() for d in runs
    )
    assert len(curves) == 1 + n_evals
    assert any(row.startswith("ac,pendulum,gaussian[clip=env;sigma=softplus") for row in curves)
    _, md = report(sweep, threshold=-1e9)
    assert "frames to -1e+09" in md.read_text() and "| 0 | 2/2, 0 |" in md.read_text()


def test_iqm_and_bootstrap_interval():
    x = np.array([1.0, 2.0, 3.0, 4.0, 100.0, -50.0, 2.5, 3.5])
    assert iqm(x) == np.mean(np.sort(x)[2:6])  # the middle half
    low, high = bootstrap_ci(x)
    assert low <= iqm(x) <= high and low < high
    assert bootstrap_ci(x) == bootstrap_ci(x)  # seeded
    assert bootstrap_ci(np.full(5, 7.0)) == (7.0, 7.0)
