# beta-rl: set-up, training, tests. `make run` and `make test` work on a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
TORCH  ?= torch==2.13.0
BIN    := $(VENV)/bin
# Extra arguments for `make run`, e.g. `make run ARGS="dist=gaussian env=mountaincar"`.
ARGS   ?=

.PHONY: install install-dev install-cluster run test test-all test-cluster mutants lint format clean docs

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Stamps: reinstall only when pyproject.toml changes. torch goes first so that pip keeps the
# pinned wheel (TORCH=... overrides it, e.g. a CUDA build) instead of resolving its own.
# `make run` and `make test` get every extra (`pip install beta-rl` alone is the light core).
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[all]"
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

# The joblib, SLURM and submitit launchers (also in `[all]`); the ray one is apart: pyproject's `ray`.
$(VENV)/.installed-cluster: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e ".[cluster]"
	touch $@

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev
install-cluster: $(VENV)/.installed-cluster

run: install
	$(BIN)/beta-rl $(ARGS)

test: install-dev
	$(BIN)/python -m pytest -q -n auto --dist worksteal

test-all: install-dev
	$(BIN)/python -m pytest -q -n auto --dist worksteal -m "slow or not slow or slurm"

# ACER's update mutated term by term (tests/mutants.py): each mutant must fail a fast test.
mutants: install-dev
	$(BIN)/python tests/mutants.py

# A one-node SLURM cluster on this machine (as root: installs slurm-wlm and munge), the sweep
# test against it (tests/test_slurm.py: 4 jobs, one requeued mid-run), then the cluster stopped.
test-cluster: install-dev install-cluster
	tests/cluster/slurm-up.sh
	$(BIN)/python -m pytest -q -m slurm tests/test_slurm.py; status=$$?; \
		tests/cluster/slurm-down.sh; exit $$status

# The documentation site (mkdocs.yml, docs/) into build/site; --strict: a warning fails the build.
# NO_MKDOCS_2_WARNING: Material for MkDocs prints a notice about MkDocs 2 on every build otherwise.
$(VENV)/.installed-docs: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e ".[docs]"
	touch $@

docs: $(VENV)/.installed-docs
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

lint: install-dev
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install-dev
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) runs .pytest_cache build *.egg-info
