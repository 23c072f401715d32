"""Start-up: what each entry point imports, signals while a run starts, the threads of a run's
processes, and the ATV map build whatever the caller's threads. Imports are checked in fresh
interpreters (``sys.modules`` of a subprocess); timings are benchmarks/startup.py's."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch
from omegaconf import OmegaConf

from beta_rl.errors import ConfigError
from beta_rl.threads import concurrent_jobs, intra_op_threads, job_threads, one_thread
from tests.conftest import ROOT, beta_rl_command

HEAVY = ("gymnasium", "mujoco", "wandb", "matplotlib", "torchrl", "tensordict")


def _python(code: str, **env: str) -> str:
    """Run ``code`` in a fresh interpreter from the checkout; its stdout."""
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "WANDB_MODE": "offline", **env},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_importing_the_distributions_loads_no_task_logger_or_plotting_library():
    out = _python(
        "import sys, beta_rl.distributions as d\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])\n"
        # the TruncatedNormal KL is registered once TorchRL's modules are imported
        "import torch, torchrl.modules as m\n"
        "p = m.TruncatedNormal(torch.zeros(2), torch.ones(2), low=-1.0, high=1.0)\n"
        "q = m.TruncatedNormal(torch.full((2,), 0.5), torch.ones(2), low=-1.0, high=1.0)\n"
        "print(float(torch.distributions.kl_divergence(p, p)),"
        " float(torch.distributions.kl_divergence(p, q)))\n"
    )
    loaded, kls = out.splitlines()
    assert loaded == "[]"
    same, other = map(float, kls.split())
    assert abs(same) < 1e-6 and other > 1e-3


@pytest.mark.parametrize("first", ["beta_rl", "gymnasium"])
def test_the_offroad_task_is_registered_whichever_is_imported_first(first):
    second = {"beta_rl": "gymnasium", "gymnasium": "beta_rl"}[first]
    out = _python(
        f"import sys, {first}, {second}\n"
        "import gymnasium as gym\n"
        "loaded = 'beta_rl.envs.offroad' in sys.modules\n"  # registered, not yet imported
        "obs, _ = gym.make('beta_rl/OffRoad-v0').reset(seed=3)\n"
        "print(loaded, obs['local_map'].shape)\n"
    )
    assert out.split() == ["False", "(1,", "20,", "20)"]


@pytest.mark.parametrize(
    "args, code",
    [
        (["--help"], 0),
        (["dist=nope"], 2),
        (["foo=["], 2),
        (["-m", "env=pendulum,moon"], 2),
        (["--cfg", "job", "algo=trpo"], 0),
    ],
    ids=["help", "unknown-option", "override-syntax", "sweep-option", "cfg"],
)
def test_the_cli_imports_no_torch_before_the_config_has_composed(args, code, tmp_path):
    out = _python(
        "import sys\n"
        f"sys.argv = ['beta-rl', *{args!r}, 'hydra.run.dir={tmp_path}/run']\n"
        "import beta_rl.cli\n"
        "try:\n    beta_rl.cli.main()\n    code = 0\n"
        "except SystemExit as exit_:\n    code = exit_.code\n"
        f"print('RESULT', code, [m for m in ('torch', *{HEAVY!r}) if m in sys.modules])\n"
    )
    assert out.splitlines()[-1] == f"RESULT {code} []"
    assert not (tmp_path / "run").exists()


def test_a_bad_value_loads_no_logger_or_plotting_library(tmp_path):
    out = _python(
        "import sys\n"
        f"sys.argv = ['beta-rl', 'seed=abc', 'hydra.run.dir={tmp_path}/run']\n"
        "import beta_rl.cli\n"
        "try:\n    beta_rl.cli.main()\n"
        "except SystemExit as exit_:\n    code = exit_.code\n"
        "print('RESULT', code, [m for m in ('wandb', 'matplotlib', 'scipy') if m in sys.modules])\n"
    )
    assert out.splitlines()[-1] == "RESULT 2 []"


# Any of the three lines a stop can end with: before training began (this file's case), at once
# (a signal while the run builds its logger inside train()), or the graceful stop of a run.
STOPPED = re.compile(
    r"^beta-rl: (stopped by (SIGINT|SIGTERM) before training began"
    r"|interrupted at once; resume=auto continues from the last checkpoint"
    r"|stopped by (SIGINT|SIGTERM) at [\d,]+ frames; resume with .*)$"
)


@pytest.mark.parametrize(
    "signum, delay",
    [(signal.SIGINT, 0.3), (signal.SIGINT, 1.5), (signal.SIGTERM, 1.0), (signal.SIGINT, 4.0)],
    ids=["SIGINT-0.3s", "SIGINT-1.5s", "SIGTERM-1s", "SIGINT-4s"],
)
def test_a_signal_at_any_moment_of_start_up_is_one_line_and_128_plus_the_signal(
    signum, delay, tmp_path
):
    """The issue's case, TRPO on InvertedDoublePendulum, signalled as Ctrl-C does (the whole
    process group) while Python, the libraries, the preflight or the run start up."""
    proc = subprocess.Popen(
        [
            *beta_rl_command(),
            "algo=trpo",
            "env=inverted_double_pendulum",
            "algo.num_workers=2",
            "algo.envs_per_worker=2",
            "logger=csv",
            f"hydra.run.dir={tmp_path}/run",
        ],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"},
    )
    time.sleep(delay)
    os.killpg(proc.pid, signum)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signum, err[-3000:]
    assert "Traceback" not in out + err, err[-3000:]
    lines = [line for line in err.splitlines() if line.strip()]
    assert STOPPED.match(lines[-1]), err[-3000:]
    if "before training began" in lines[-1]:
        assert len(lines) == 1, err[-3000:]


def test_a_signal_where_python_ignores_exceptions_still_stops_start_up_in_one_line():
    """The handler's exception raised inside a ``__del__`` (as inside the import system's
    module-lock weakref callback, which make test saw once) is ignored by Python: the CLI raises
    it again in the main code rather than printing "Exception ignored" and training on."""
    code = (
        "import os, signal, sys, time, types\n"
        "import beta_rl, beta_rl.cli as cli\n"
        "class Dying:\n"
        "    def __del__(self):\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(1)  # the handler raises here, inside __del__\n"
        "def main():\n"
        "    Dying()\n"
        "    time.sleep(5)\n"
        "    print('not stopped')\n"
        "app = types.ModuleType('beta_rl.app')\n"
        "app.main = main\n"
        "sys.modules['beta_rl.app'] = beta_rl.app = app\n"
        "cli.main()\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 128 + signal.SIGTERM, done.stdout + done.stderr
    assert done.stdout == ""
    assert done.stderr == "beta-rl: stopped by SIGTERM before training began\n"


def test_a_signal_during_torchs_import_waits_for_it_then_stops_in_one_line():
    """Ctrl-C while torch's import runs (where a raising handler can abort the process from a
    C++ callback): the signal waits until torch's modules are all loaded, then stops start-up
    with the one line and exit code 130."""
    code = (
        "import sys, types\n"
        "import beta_rl, beta_rl.cli as cli\n"
        "def main():\n"
        "    print('importing', flush=True)\n"
        "    try:\n"
        "        import torch\n"
        "    except KeyboardInterrupt:\n"
        "        print(all(m in sys.modules for m in ('torch.nn', 'torch.functional')), flush=True)\n"
        "        raise\n"
        "app = types.ModuleType('beta_rl.app')\n"
        "app.main = main\n"
        "sys.modules['beta_rl.app'] = beta_rl.app = app\n"
        "cli.main()\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline() == "importing\n"
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGINT, err[-3000:]
    assert out == "True\n"
    assert err == "beta-rl: stopped by SIGINT before training began\n"


def test_threads_auto_is_the_jobs_share_of_the_cores(monkeypatch):
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "8")  # the cores this job may use
    monkeypatch.setattr(os, "getloadavg", lambda: (0.2, 0.0, 0.0))  # a quiet machine
    assert job_threads("auto") == 8
    assert job_threads("auto", 3) == 2
    assert job_threads("auto", 20) == 1
    assert job_threads(5, 4) == 5
    monkeypatch.setattr(os, "getloadavg", lambda: (5.6, 0.0, 0.0))  # others keep 6 cores busy
    assert job_threads("auto") == 2 and job_threads("auto", 3) == 2 and job_threads(5) == 5
    monkeypatch.setattr(os, "getloadavg", lambda: (11.0, 0.0, 0.0))
    assert job_threads("auto") == 1
    for bad in (0, -1, 1.5, True, "many"):
        with pytest.raises(ConfigError, match=rf"^threads={bad}: must be an integer >= 1 or auto$"):
            job_threads(bad)

    def hydra(mode: str, **launcher) -> OmegaConf:
        return OmegaConf.create({"mode": mode, "launcher": launcher})

    joblib = "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"
    basic = "hydra._internal.core_plugins.basic_launcher.BasicLauncher"
    assert concurrent_jobs(hydra("RUN", _target_=basic)) == 1
    assert concurrent_jobs(hydra("MULTIRUN", _target_=basic)) == 1  # one job after another
    assert concurrent_jobs(hydra("MULTIRUN", _target_=joblib, n_jobs=4)) == 4
    assert concurrent_jobs(hydra("MULTIRUN", _target_=joblib, n_jobs=-1)) == 8  # all cores
    assert concurrent_jobs(hydra("MULTIRUN", _target_=joblib, n_jobs=-3)) == 6
    submitit = "hydra_plugins.hydra_submitit_launcher.submitit_launcher."
    assert concurrent_jobs(hydra("MULTIRUN", _target_=submitit + "LocalLauncher")) == 8
    assert concurrent_jobs(hydra("MULTIRUN", _target_=submitit + "SlurmLauncher")) == 1


def test_a_run_uses_its_threads_and_starts_its_processes_on_one(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    child = "import torch; print(torch.get_num_threads())"
    with intra_op_threads(2):
        assert torch.get_num_threads() == 2
        assert _python(child).strip() == "1"  # a collector worker, an ACER learner
    assert torch.get_num_threads() == before and "OMP_NUM_THREADS" not in os.environ


def test_the_map_build_does_not_depend_on_the_callers_threads(monkeypatch):
    """A bank's build runs on one intra-op thread and gives the caller its threads back; the
    maps are the same whatever the caller had set."""
    from beta_rl.envs.offroad import MapBank
    from beta_rl.envs.terrain import TerrainConfig

    set_num_threads, calls = torch.set_num_threads, []

    def recording(n: int) -> None:
        calls.append(n)
        set_num_threads(n)

    maps = []
    try:
        for threads in (1, 2):
            set_num_threads(threads)
            calls.clear()
            monkeypatch.setattr(torch, "set_num_threads", recording)
            bank = MapBank(
                seed=77, size=64, terrain=TerrainConfig(), start_margin=2.0, device="cpu"
            )
            bank.ensure(torch.arange(64))
            monkeypatch.undo()
            assert torch.get_num_threads() == threads
            assert calls == ([] if threads == 1 else [1, 2])
            maps.append(bank.grid.clone())
    finally:
        set_num_threads(1)  # tests/conftest.py's setting
    assert torch.equal(maps[0], maps[1])
    with one_thread():
        assert torch.get_num_threads() == 1
