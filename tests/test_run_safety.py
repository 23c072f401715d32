"""Runs that cannot be hijacked, doubled or stranded: checkpoints read with ``weights_only=True``
(a crafted file runs nothing), one run per run directory (``beta_rl.runlock``), ``resume=auto``
falling back past a bad newest checkpoint, and a full disk stopping a run with its last checkpoint
intact. Every case is the real CLI (``cli.main`` in this process) on tiny real runs."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from beta_rl import runlock
from beta_rl.checkpoint import load_checkpoint, safe_load
from beta_rl.errors import ConfigError, DiskFull
from beta_rl.loggers import RunLogger, read_metrics
from tests.conftest import ROOT

TINY = (
    "algo.num_envs=4",
    "algo.rbf.samples=50",
    "logger=csv",
    "eval.episodes=1",
    "+env.kwargs={max_episode_steps: 12}",
    "log_interval_frames=4",
    "eval.interval_frames=8",
    "checkpoint.interval_frames=4",
    "checkpoint.keep=10",
)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _one_line(result, expected_start: str, code: int = 2) -> str:
    """Exit ``code`` and one line of the program's own (the progress bar aside), no traceback."""
    lines = [line for line in result.stderr.splitlines() if line.strip() and "frames/s" not in line]
    assert result.returncode == code, result.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith(expected_start), result.stderr[-2000:]
    assert "Traceback" not in result.stdout + result.stderr
    return lines[0]


def _strictly_increasing(run: Path) -> dict[str, list[tuple[int, float]]]:
    series = read_metrics(run)
    for metric, points in series.items():
        frames = [f for f, _ in points]
        assert frames == sorted(set(frames)), (metric, frames)  # no row doubled, none reordered
    return series


@pytest.fixture
def finished(tmp_path, main):
    """A finished 16-frame actor-critic run, a checkpoint every 4 frames, all kept."""
    run = tmp_path / "run"
    result = main(*TINY, "total_frames=16", f"hydra.run.dir={run}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    return run


# -- safe loading ----------------------------------------------------------------------------------
EVIL = """
import os, sys, torch
class P:
    def __reduce__(self):
        return (os.system, ("touch " + sys.argv[2],))
torch.save({"format": "beta-rl/1", "x": P()}, sys.argv[1])
"""


def _evil_checkpoint(path: Path, marker: Path) -> Path:
    # Written by another interpreter: this one never defines the class it pickles.
    subprocess.run([sys.executable, "-c", EVIL, str(path), str(marker)], check=True)
    return path


def test_a_checkpoint_carrying_code_is_refused_and_runs_nothing(tmp_path, main):
    marker = tmp_path / "pwned"
    evil = _evil_checkpoint(tmp_path / "evil.pt", marker)
    result = main(*TINY, f"resume={evil}", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    line = _one_line(result, f"beta-rl: error: resume={evil}: refused")
    assert "posix.system" in line or "os.system" in line
    assert not marker.exists()
    assert not (tmp_path / "run").exists()  # nothing written for the refused run
    with pytest.raises(ConfigError):
        safe_load(evil, "policy")
    assert not marker.exists()


def test_a_crafted_policy_given_to_the_rollouts_runs_nothing(tmp_path, capsys):
    from beta_rl.report import main as report

    marker = tmp_path / "pwned"
    run = tmp_path / "shared_policy"
    _evil_checkpoint(
        (run / "checkpoints").mkdir(parents=True) or run / "checkpoints" / "last.pt", marker
    )
    with pytest.raises(SystemExit) as exit_:
        report(["rollouts", str(tmp_path / "out.png"), str(run)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and ": refused: " in err, err
    assert not marker.exists() and not (tmp_path / "out.png").exists()
    with pytest.raises(SystemExit):  # the earlier spelling of the command, the same path
        report(["--rollouts", str(tmp_path / "out.png"), str(run)])
    assert not marker.exists()


def test_the_numbered_checkpoint_replaced_by_a_crafted_one_is_skipped_not_run(finished, main):
    marker = finished / "pwned"
    ckpts = finished / "checkpoints"
    (ckpts / "last.pt").unlink()
    newest = sorted(ckpts.glob("frames_*.pt"))[-1]
    _evil_checkpoint(newest, marker)
    result = main(*TINY, "total_frames=24", "resume=auto", f"hydra.run.dir={finished}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert f"skipped {newest.name}: refused" in result.stderr
    assert not marker.exists()


def test_checkpoints_hold_only_plain_data_and_the_earlier_rng_format_still_loads(finished):
    ckpt = finished / "checkpoints" / "last.pt"
    assert torch.serialization.get_unsafe_globals_in_checkpoint(ckpt) == []
    state = torch.load(ckpt, weights_only=True)  # torch's own strict loader, nothing allowed
    # A checkpoint of the earlier format: numpy's legacy RNG tuple (an ndarray inside).
    import numpy as np

    state["rng"]["numpy"] = np.random.get_state()
    old = finished / "old.pt"
    torch.save(state, old)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(old) != []
    loaded = load_checkpoint(old)
    assert loaded["frames"] == 16 and loaded["rng"]["numpy"][0] == "MT19937"


# -- the run-directory lock -------------------------------------------------------------------------
HOLDER = """
import sys, time
from beta_rl import runlock
runlock.acquire(sys.argv[1]); runlock.announce(sys.argv[1])
print("held", flush=True)
time.sleep(120)
"""


@pytest.fixture
def holder():
    """Another process holding a directory's lock through the real ``runlock``."""
    procs = []

    def _hold(folder: Path) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-c", HOLDER, str(folder)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        procs.append(proc)
        assert proc.stdout.readline().strip() == "held"
        return proc

    yield _hold
    for proc in procs:
        proc.kill()
        proc.wait()


def test_a_second_run_on_a_held_directory_names_the_holder_and_changes_no_file(
    finished, main, holder
):
    proc = holder(finished)
    before = _digest(finished)
    result = main(*TINY, "total_frames=24", "resume=auto", f"hydra.run.dir={finished}")
    line = _one_line(result, f"beta-rl: error: hydra.run.dir={finished}: in use by pid {proc.pid}")
    assert os.uname().nodename in line and "started" in line
    assert _digest(finished) == before
    proc.kill()
    proc.wait()  # the OS releases the lock with the process: the next run takes it over
    result = main(*TINY, "total_frames=24", "resume=auto", f"hydra.run.dir={finished}")
    assert result.returncode == 0, result.stderr[-2000:]
    _strictly_increasing(finished)
    assert runlock.holder(finished)["pid"] == os.getpid()


def test_a_sweep_launched_into_a_held_sweep_directory_stops_before_writing(tmp_path, main, holder):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    proc = holder(sweep)
    before = _digest(sweep)
    result = main("-m", *TINY, "total_frames=8", "seed=0,1", f"hydra.sweep.dir={sweep}")
    _one_line(result, f"beta-rl: error: hydra.sweep.dir={sweep}: in use by pid {proc.pid}")
    assert _digest(sweep) == before


def test_a_sweep_launched_again_into_its_directory_needs_resume_auto(tmp_path, main):
    sweep = tmp_path / "sweep"
    args = ("-m", *TINY, "total_frames=8", "seed=0,1", f"hydra.sweep.dir={sweep}")
    assert main(*args, cwd=tmp_path).returncode == 0
    before = _digest(sweep)
    result = main(*args, cwd=tmp_path)
    _one_line(result, f"beta-rl: error: hydra.sweep.dir={sweep}: already holds a sweep")
    assert _digest(sweep) == before
    again = main(*args, "resume=auto", cwd=tmp_path)  # finished jobs return their result
    assert again.returncode == 0, again.stderr[-2000:]
    for job in sweep.glob("*_s*"):
        _strictly_increasing(job)


def test_a_fresh_run_into_a_directory_holding_a_run_is_refused(finished, main):
    before = _digest(finished)
    result = main(*TINY, "total_frames=16", f"hydra.run.dir={finished}")
    _one_line(result, f"beta-rl: error: hydra.run.dir={finished}: already holds a run")
    assert _digest(finished) == before


def test_a_requeued_job_waits_for_its_old_instance(tmp_path, monkeypatch):
    folder = tmp_path / "job"
    monkeypatch.setenv("SLURM_JOB_ID", "4242")
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER.replace("time.sleep(120)", "time.sleep(2)"), str(folder)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "SLURM_JOB_ID": "4242"},
    )
    assert holder.stdout.readline().strip() == "held"
    start = time.monotonic()
    runlock.acquire(folder)  # the same job id: it waits for the old instance to exit
    try:
        assert time.monotonic() - start > 0.5
        assert holder.wait(timeout=10) == 0
    finally:
        runlock.release(folder)


# -- resume=auto past a bad newest checkpoint ------------------------------------------------------
def test_a_truncated_last_checkpoint_resumes_from_the_newest_numbered_one(finished, main):
    ckpts = finished / "checkpoints"
    last = ckpts / "last.pt"
    data = last.read_bytes()
    last.unlink()  # last.pt is a hard link to the newest numbered file: cut both ways
    last.write_bytes(data[:1000])
    newest = sorted(ckpts.glob("frames_*.pt"))[-1]
    newest.write_bytes(data[:500])
    good = sorted(ckpts.glob("frames_*.pt"))[-2]
    result = main(*TINY, "total_frames=24", "resume=auto", f"hydra.run.dir={finished}")
    assert result.returncode == 0, result.stderr[-2000:]
    said = [line for line in result.stderr.splitlines() if "resume=auto" in line]
    assert len(said) == 1, result.stderr
    assert f"continuing from {good}" in said[0]
    assert "skipped last.pt: not a readable checkpoint" in said[0]
    assert f"skipped {newest.name}: not a readable checkpoint" in said[0]
    series = _strictly_increasing(finished)
    assert [f for f, _ in series["train/frames"]] == [4, 8, 12, 16, 20, 24]
    assert load_checkpoint(last)["frames"] == 24


def test_no_readable_checkpoint_is_an_error_never_a_silent_fresh_start(finished, main):
    for path in (finished / "checkpoints").glob("*.pt"):
        path.unlink()
        path.write_bytes(b"not a checkpoint")
    before = _digest(finished)
    result = main(*TINY, "total_frames=24", "resume=auto", f"hydra.run.dir={finished}")
    _one_line(result, "beta-rl: error: resume=auto: no readable checkpoint in")
    assert _digest(finished) == before


def test_a_run_killed_before_its_first_checkpoint_starts_afresh_without_doubled_rows(
    finished, main
):
    for path in (finished / "checkpoints").glob("*.pt"):
        path.unlink()  # as if killed after logging, before any checkpoint
    result = main(*TINY, "total_frames=8", "resume=auto", f"hydra.run.dir={finished}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "starting afresh" in result.stderr
    series = _strictly_increasing(finished)
    assert [f for f, _ in series["train/frames"]] == [4, 8]


# -- a full disk ---------------------------------------------------------------------------------
@pytest.fixture
def small_fs(tmp_path):
    """A tmpfs the test mounts (as root), unmounted afterwards."""
    mounted = []

    def _mount(folder: Path, size: str) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'not root'})")
        mounted.append(folder)
        return folder

    yield _mount
    for folder in reversed(mounted):
        subprocess.run(["umount", "-l", str(folder)], check=False)


def test_a_full_disk_stops_the_run_with_one_line_and_resume_continues(tmp_path, main, small_fs):
    run = tmp_path / "run"
    # Room for one numbered checkpoint (about 40 kB) and not for the second.
    ckpts = small_fs(run / "checkpoints", "60k")
    result = main(*TINY, "total_frames=16", f"hydra.run.dir={run}", cwd=tmp_path)
    line = _one_line(result, "beta-rl: error: no space left on the disk", code=DiskFull.exit_code)
    assert "resume=auto" in line
    first = load_checkpoint(ckpts / "last.pt")  # the previous checkpoint is intact
    assert first["frames"] == 4 and not list(ckpts.glob("*.tmp"))
    subprocess.run(["mount", "-o", "remount,size=2m", str(ckpts)], check=True)  # space freed
    result = main(*TINY, "total_frames=16", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr[-2000:]
    series = _strictly_increasing(run)
    assert [f for f, _ in series["train/frames"]] == [4, 8, 12, 16]


def test_metrics_on_a_full_disk_stop_with_one_error_and_a_cut_row_is_dropped(tmp_path, small_fs):
    folder = small_fs(tmp_path / "fs", "16k")
    logger = RunLogger(folder, "none", name="t")
    with pytest.raises(DiskFull) as err:
        for frames in range(100_000):
            logger.log({"train/frames": frames, "train/episode_return": 1.0 / 3}, frames)
    assert "\n" not in str(err.value) and "resume=auto" in str(err.value)
    logger.close()
    reached = frames
    subprocess.run(["mount", "-o", "remount,size=8m", str(folder)], check=True)
    resumed = RunLogger(folder, "none", name="t", resume_frames=reached - 10)
    resumed.close()
    rows = (folder / "metrics.csv").read_text().splitlines()
    assert all(len(r.split(",")) == 4 for r in rows)  # the half-written row is gone
    series = _strictly_increasing(folder)
    assert series["train/frames"][-1][0] <= reached - 10


@pytest.mark.slow  # two whole processes side by side: make test-all
def test_two_commands_started_together_one_trains_the_other_exits_2(tmp_path):
    from tests.conftest import beta_rl_command

    run = tmp_path / "run"
    args = [*TINY, "total_frames=2000", "resume=auto", f"hydra.run.dir={run}"]
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            [*beta_rl_command(), *args], cwd=tmp_path, env=env, text=True, stderr=subprocess.PIPE
        )
        for _ in range(2)
    ]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    err = next(e for code, e in results if code == 2)
    lines = [line for line in err.splitlines() if line.strip() and "frames/s" not in line]
    assert len(lines) == 1 and "in use by pid" in lines[0], err
    series = _strictly_increasing(run)
    assert [f for f, _ in series["train/frames"]] == list(range(4, 2001, 4))


def test_acer_learner_states_of_the_earlier_format_load_and_crafted_ones_are_refused(tmp_path):
    import io
    import random

    import numpy as np

    from beta_rl.checkpoint import rng_state, set_rng_state
    from beta_rl.trainers.acer import from_bytes, to_bytes

    earlier = io.BytesIO()  # a learner's state as checkpoints held it: numpy's legacy tuple
    rng = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    torch.save({"rng": rng, "updates": 3}, earlier)
    loaded = from_bytes(earlier.getvalue())
    draws = np.random.rand(3)
    set_rng_state(loaded["rng"])
    assert loaded["updates"] == 3 and np.array_equal(np.random.rand(3), draws)
    now = from_bytes(to_bytes({"rng": rng_state()}))
    assert torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(to_bytes(now))) == []
    marker = tmp_path / "pwned"
    evil = _evil_checkpoint(tmp_path / "evil.pt", marker).read_bytes()
    with pytest.raises(ConfigError, match="refused"):
        from_bytes(evil)
    assert not marker.exists()
