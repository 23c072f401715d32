"""The documentation site (``docs/``, ``mkdocs.yml``) says what the code does.

Every Python block of a page runs, in order, in one namespace per page (the tutorials are
scripts). Every ``beta-rl`` and ``beta-rl-report`` command of the pages' shell blocks is composed
and validated, and a sample of them runs with a budget of a few hundred frames. No link leaves
the repository or points at a path git ignores. The configuration reference that the build hook
generates from ``conf/`` holds every key of every YAML file.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.conftest import ROOT, compose_config, group_options

DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_hooks" not in p.parts)
# Files the pages include as they are (pymdownx.snippets): their links must hold too.
INCLUDED = [ROOT / "CHANGELOG.md", ROOT / "benchmarks" / "RESULTS.md"]
FENCE = re.compile(
    r"(?:<!-- requires: (?P<requires>[\w.]+) -->\n)?```(?P<lang>\w*)\n(?P<body>.*?)```", re.S
)
TINY = {  # 32 updates of 8 copies, one evaluation episode at the end
    "total_frames": "256",
    "algo.num_envs": "8",
    "eval.interval_frames": "256",
    "eval.episodes": "1",
    "log_interval_frames": "128",
    "logger": "csv",
}
# Launchers a command may name: the packaged one (conf/hydra/launcher/) and the plugins'.
LAUNCHERS = {"joblib", "ray", "submitit_local", "submitit_slurm", *group_options("hydra/launcher")}


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def blocks(path: Path, lang: str) -> list[tuple[str, str | None]]:
    """``(code, required module or None)`` of each fenced block of that language, in order."""
    return [
        (m["body"], m["requires"]) for m in FENCE.finditer(path.read_text()) if m["lang"] == lang
    ]


def commands(prog: str) -> list[tuple[str, list[str]]]:
    """``(page, argv)`` of every ``prog ...`` line of the pages' bash blocks (a trailing ``\\``
    continues a line; ``#`` starts a comment)."""
    found = []
    for page in PAGES:
        for body, _ in blocks(page, "bash"):
            for line in body.replace("\\\n", " ").splitlines():
                argv = shlex.split(line, comments=True)
                if argv and argv[0] == prog:
                    found.append((_rel(page), argv[1:]))
    return found


# -- Python blocks ----------------------------------------------------------------------------

PYTHON_PAGES = [p for p in PAGES if blocks(p, "python")]


def _run_blocks(path: Path, optional: int | None = None) -> None:
    """Execute the page's Python blocks in order, in one namespace. Blocks that need an optional
    package are left out, except block ``optional``, where the run stops."""
    namespace: dict = {"__name__": "__docs__"}
    for i, (code, requires) in enumerate(blocks(path, "python")):
        if requires and i != optional:
            continue
        exec(compile(code, f"{_rel(path)}, python block {i + 1}", "exec"), namespace)  # noqa: S102
        if i == optional:
            return


@pytest.fixture
def docs_env(tmp_path, monkeypatch):
    """Pages run in a scratch directory with the tutorials' small budget."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setenv("BETA_RL_TUTORIAL_FRAMES", "256")
    monkeypatch.setenv("MPLBACKEND", "Agg")


@pytest.mark.parametrize("page", PYTHON_PAGES, ids=[_rel(p) for p in PYTHON_PAGES])
def test_every_python_block_runs(page, docs_env):
    """Blocks that need an optional package (``<!-- requires: MODULE -->``) are left out here,
    and run by the test below where it is installed."""
    _run_blocks(page)


OPTIONAL = [
    (page, i, requires)
    for page in PYTHON_PAGES
    for i, (_, requires) in enumerate(blocks(page, "python"))
    if requires
]


@pytest.mark.parametrize(
    "page, index, requires", OPTIONAL, ids=[f"{_rel(p)}-{i + 1}" for p, i, _ in OPTIONAL]
)
def test_blocks_needing_an_optional_package_run_where_it_is_installed(
    page, index, requires, docs_env
):
    pytest.importorskip(requires)
    _run_blocks(page, optional=index)


def test_the_docs_have_python_blocks_and_a_tutorial_script():
    assert len(PYTHON_PAGES) >= 5
    tutorial = DOCS / "tutorials" / "ppo-loop.md"
    code = "\n".join(body for body, _ in blocks(tutorial, "python"))
    assert 'make_actor(policy_net, env.action_spec, dist="beta")' in code
    assert "ClipPPOLoss(" in code and "ScaledBeta" in code


# -- commands ---------------------------------------------------------------------------------

BETA_RL = commands("beta-rl")
REPORT = commands("beta-rl-report")


def _expand(args: list[str]) -> list[list[str]]:
    """Single runs of a multirun's command line that together hold each of its comma-separated
    values at least once (job j takes value j of every list, cycling); a preset's own grid is
    composed at its defaults."""
    choices = []
    for a in args:
        key, _, value = a.partition("=")
        listed = value and "," in value and not value.startswith(("[", "{"))
        choices.append([f"{key}={v}" for v in value.split(",")] if listed else [a])
    jobs = max(len(c) for c in choices) if choices else 1
    return [[c[j % len(c)] for c in choices] for j in range(jobs)]


def _job_overrides(args: list[str]) -> list[str]:
    """A command's config overrides: ``-m`` dropped, Hydra's own keys checked and dropped, and a
    ``resume=`` placeholder path (``runs/.../last.pt``) checked for its form and dropped."""
    kept = []
    for a in args:
        if a == "-m":
            continue
        key, _, value = a.partition("=")
        if key == "hydra/launcher":
            assert value in LAUNCHERS, a
        elif key.startswith("hydra."):
            assert value, a
        elif key == "resume":
            assert value == "auto" or value.endswith(".pt"), a
        else:
            kept.append(a)
    return kept


def test_the_docs_show_many_commands():
    assert len(BETA_RL) >= 25 and len(REPORT) >= 5
    assert any("-m" in argv for _, argv in BETA_RL), "the docs show sweeps"


@pytest.mark.parametrize(
    "page, argv", BETA_RL, ids=[f"{p}: {' '.join(a)}"[:90] for p, a in BETA_RL]
)
def test_every_beta_rl_command_composes_and_validates(page, argv):
    from beta_rl.train import validate

    if argv in (["--help"], ["--cfg", "job"]):
        return  # Hydra's own flags, run by test_hydra_flags_of_the_docs_work
    overrides = _job_overrides(argv)
    assert all(not a.startswith("-") for a in overrides), (page, argv)
    for job in _expand(overrides):
        validate(compose_config(*job))


def test_hydra_flags_of_the_docs_work(main, tmp_path):
    for args in (["--cfg", "job"], ["--help"]):
        assert (_rel(DOCS / "getting-started.md"), args) in BETA_RL
        result = main(*args, cwd=tmp_path)
        assert result.returncode == 0, result.stderr[-2000:]
    assert "algo:" in main("--cfg", "job", cwd=tmp_path).stdout


def _report_options(capsys) -> set[str]:
    from beta_rl import report

    options: set[str] = set()
    for command in ([], ["table"], ["claims"], ["tuning"], ["rollouts"]):
        with pytest.raises(SystemExit):
            report.main([*command, "--help"])
        options |= set(re.findall(r"(--[a-z][\w-]*)", capsys.readouterr().out))
    return options


def test_every_report_command_names_real_options_and_files(capsys):
    options = _report_options(capsys)
    for page, argv in REPORT:
        for a in argv:
            if a.startswith("--"):
                assert a in options, (page, a)
            elif a.startswith("docs/"):
                assert (ROOT / a).exists(), (page, a)


def _tiny(args: list[str], sweep: Path) -> list[str]:
    """The command with a budget of a few hundred frames, into ``sweep``."""
    given = {a.partition("=")[0]: a for a in args}
    given.update({k: f"{k}={v}" for k, v in TINY.items()})
    given["hydra.sweep.dir"] = f"hydra.sweep.dir={sweep}"
    return list(given.values())


@pytest.mark.slow
def test_the_sweep_tutorial_runs_with_a_tiny_budget(main, tmp_path):
    """The tutorial's sweep and its report, as written but for the budget (4 jobs and a figure:
    slow; the fast suite runs the single run and the committed table below)."""
    from beta_rl import report

    page = _rel(DOCS / "tutorials" / "sweep-and-report.md")
    sweep_args = next(a for p, a in BETA_RL if p == page and "-m" in a and "logger=csv" in a)
    report_args = next(a for p, a in REPORT if p == page and a[0].startswith("runs/"))
    sweep = tmp_path / "sweep"
    result = main(*_tiny(sweep_args, sweep), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert len([p for p in sweep.iterdir() if p.is_dir()]) == 4
    report.main([str(sweep), *report_args[1:], "--reps", "20"])
    text = (sweep / "report.md").read_text()
    assert "dist=beta" in text and "dist=gaussian" in text
    assert (sweep / "report.png").stat().st_size > 1000


def test_a_single_run_of_the_docs_runs_with_a_tiny_budget(main, tmp_path):
    argv = next(
        a
        for p, a in BETA_RL
        if p.endswith("getting-started.md") and "env=mountaincar" in a and "-m" not in a
    )
    run = tmp_path / "run"
    args = [a for a in _tiny(argv, tmp_path) if not a.startswith("hydra.sweep")]
    result = main(
        *args, "+env.kwargs={max_episode_steps: 100}", f"hydra.run.dir={run}", cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "beta-rl: done" in result.stdout
    assert "eval/return" in (run / "metrics.csv").read_text()


def test_a_committed_table_is_recomputed_as_the_docs_say(capsys, tmp_path):
    from beta_rl import report

    argv = next(a for _, a in REPORT if a == ["docs/results/fig4_1_curves.csv"])
    report.main([str(ROOT / argv[0]), "--reps", "20", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "mountaincar" in out and "pendulum" in out
    assert list(tmp_path.glob("*.md")) and list(tmp_path.glob("*.png"))


# -- links ------------------------------------------------------------------------------------

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)[^)]*\)|(?:href|src)=\"([^\"]+)\"")


def _links(path: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # code is not a link
    return [a or b for a, b in LINK.findall(text)]


def _ignored(paths: list[Path]) -> set[str]:
    result = subprocess.run(
        ["git", "check-ignore", "--no-index", *map(str, paths)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    return set(result.stdout.split())


@pytest.mark.parametrize("path", PAGES + INCLUDED, ids=[_rel(p) for p in PAGES + INCLUDED])
def test_no_link_leaves_the_repository_or_points_at_an_ignored_path(path):
    targets = []
    for link in _links(path):
        assert "://" not in link and not link.startswith(("mailto:", "//")), (path.name, link)
        target = link.split("#", 1)[0]
        if not target:
            continue  # an anchor on the same page (mkdocs --strict checks anchors)
        resolved = (path.parent / target).resolve()
        assert resolved.is_relative_to(ROOT), (path.name, link)
        assert resolved.exists(), (path.name, link)
        targets.append(resolved)
    if targets:
        assert not _ignored(targets), (path.name, _ignored(targets))
    if path in PAGES:  # the site's own pages name no file outside the repository either
        text = path.read_text()
        assert "shared/atv" not in text and "/work/" not in text, path.name


def test_the_site_config_loads_nothing_from_outside():
    config = (ROOT / "mkdocs.yml").read_text()
    assert "://" not in config
    assert "font: false" in config and "generator: false" in config
    nav = re.findall(r":\s*([\w/-]+\.md)\s*$|^\s*-\s*([\w/-]+\.md)\s*$", config, flags=re.M)
    for page in {a or b for a, b in nav}:
        assert (DOCS / page).exists(), page


# -- the configuration reference --------------------------------------------------------------


def _hook():
    spec = importlib.util.spec_from_file_location(
        "conf_reference", DOCS / "_hooks" / "conf_reference.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _leaves(node, prefix: str) -> set[str]:
    if isinstance(node, dict) and node:
        return set().union(
            *(_leaves(v, f"{prefix}.{k}" if prefix else str(k)) for k, v in node.items())
        )
    return {prefix}


def test_the_generated_configuration_reference_holds_every_key_of_conf():
    hook = _hook()
    files = [(g, p) for g, paths in hook.conf_files() for p in paths]
    assert len(files) == len(list((ROOT / "conf").rglob("*.yaml"))) - 1  # all but --help's text
    for group, path in files:
        parsed = hook.parse(path, group)
        data = yaml.safe_load(path.read_text()) or {}
        data.pop("defaults", None)
        expected = _leaves(data, parsed.package) if data else set()
        assert {r.path for r in parsed.rows if r.leaf} == expected, path
    page = hook.render()
    assert "| `algo.lr` | `0.0003` | one Adam for the whole network" in page  # conf/algo/acer.yaml
    assert "### `env=atv`" in page and "`env.kwargs.terrain.cells`" in page


def test_every_key_of_the_overview_table_exists():
    """Each key the hand-written overview names is a key of a composed config (or a group)."""
    from omegaconf import OmegaConf

    configs = {
        "": [compose_config(f"dist={d}") for d in ("beta", "gaussian", "beta_mixture")]
        + [compose_config("env=atv")],
        **{p: [compose_config(f"algo={p.lower()}")] for p in ("TRPO", "ACER", "PPO")},
    }

    text = (DOCS / "configuration.md").read_text()
    overview = text.split("## Overview", 1)[1].split("\n## ", 1)[0]
    rows = [
        line.split("|")[1].strip()
        for line in overview.splitlines()
        if line.startswith("| `")
        or line.startswith("| TRPO")
        or line.startswith("| ACER")
        or line.startswith("| PPO")
    ]
    assert len(rows) >= 40
    for cell in rows:
        prefix, _, keys = (
            cell.rpartition(": ") if re.match(r"^(TRPO|ACER|PPO): ", cell) else ("", "", cell)
        )
        names = re.findall(r"`([^`]+)`", keys)
        parent = names[0].rsplit(".", 1)[0] if "." in names[0] else ""
        for i, name in enumerate(names):
            key = name if i == 0 or "." in name else f"{parent}.{name}"
            if "." not in key and (ROOT / "conf" / key).is_dir():
                continue  # an option group: algo, dist, env, model, logger, tuned
            key = key.removesuffix(".*")
            assert any(
                OmegaConf.select(cfg, key, default="<missing>") != "<missing>"
                for cfg in configs[prefix]
            ), (cell, key)


@pytest.mark.slow
def test_the_site_builds_strict(tmp_path):
    """``make docs``'s build, where the docs extra is installed: a warning fails it."""
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "WARNING" not in result.stderr, result.stderr[-3000:]
    assert (tmp_path / "site" / "api" / "distributions.html").exists()
