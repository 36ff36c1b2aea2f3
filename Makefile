# fleetdata — the verbs users type. `make help` lists them.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
FD     := $(VENV)/bin/fleetdata
STAMP  := $(VENV)/.installed

SEED    ?= 0
MINUTES ?= 1
SAMPLE  ?= data/sample
SPEC    ?= dags/specs/demo.yaml
BUILD   ?= build/demo
PYTEST_ARGS ?=

.DEFAULT_GOAL := help
.PHONY: help setup demo mixture sample-data build anchors shards stats validate train-smoke test test-all test-ci-slow test-core lint typecheck lock bench clean

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  make %-12s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

setup: $(STAMP) ## create .venv: fleetdata with the build and test extras, exactly the locked set (constraints.txt)

sample-data: $(STAMP) ## generate the built-in sample fleet data into SAMPLE (MINUTES, SEED)
	$(FD) sample-data $(SAMPLE) --seed $(SEED) --minutes $(MINUTES)

demo: $(STAMP) ## sample data -> whole pipeline -> report, from nothing
	$(FD) sample-data $(SAMPLE) --seed $(SEED) --minutes $(MINUTES)
	$(FD) build $(SPEC) --out $(BUILD) --root $(SAMPLE)
	$(FD) validate $(BUILD)

# The pretraining mixture: every dataset's sample in its release layout, one build of them all.
MIXTURE_DATASETS := fleet scand sacson gnm musohu gnd coda egowalk frodobots navsim physical_ai_av
mixture: SAMPLE = data/mixture
mixture: BUILD = build/mixture
mixture: $(STAMP) ## every dataset of the pretraining mixture: sample data of each -> one build -> validate
	$(FD) sample-data $(SAMPLE) --seed $(SEED) --minutes $(MINUTES) --only $(MIXTURE_DATASETS)
	$(FD) build dags/specs/mixture.yaml --out $(BUILD) --root $(SAMPLE)
	$(FD) validate $(BUILD)

build: $(STAMP) ## run the build graph of SPEC into BUILD (incremental: only what changed re-runs)
	$(FD) build $(SPEC) --out $(BUILD)

anchors: $(STAMP) ## build SPEC into BUILD up to the trajectory anchors
	$(FD) build $(SPEC) --out $(BUILD) --until anchors

shards: $(STAMP) ## build SPEC into BUILD up to the Parquet and WebDataset shards
	$(FD) build $(SPEC) --out $(BUILD) --until shards

stats: $(STAMP) ## (re)write the statistics report BUILD/report/index.html
	$(FD) report $(BUILD)

train-smoke: $(STAMP) ## a few hundred steps of a tiny model fed from BUILD's shards; reports data-wait share
	$(PY) examples/train_tiny.py --build $(BUILD) --steps 200

validate: $(STAMP) ## re-check BUILD against its manifest and the schemas
	$(FD) validate $(BUILD)

test: $(STAMP) ## the default (fast) test suite
	$(PY) -m pytest -q $(PYTEST_ARGS)

lint: $(STAMP) typecheck ## ruff (lint rules and formatting) and mypy (make typecheck): the tree is kept clean under all
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# mypy cannot read the package-dir mapping from the editable install: fleetdata.typecheck checks a
# symlink tree of the installed layout in build/typecheck (its cache there: a rerun takes seconds).
typecheck: $(STAMP) ## mypy: strict on schemas/, loaders/ and storage/, mypy's defaults elsewhere (pyproject.toml [tool.mypy])
	$(PY) -m fleetdata.typecheck

test-all: $(STAMP) ## every test, slow ones included
	$(PY) -m pytest -q -m '' $(PYTEST_ARGS)

# The slow cases that fit CI's time after `make test` (about 1.5 min on 2 cores): the many-seed fuzz
# and the strided-dataset build. The rest of `slow` (real-store failures, bench quick runs) stays in test-all.
CI_SLOW_TESTS := tests/pipeline/test_fuzz.py tests/dags/test_context_stride.py
test-ci-slow: $(STAMP) ## the slow cases CI runs too: fuzz (many seeds), context stride
	$(PY) -m pytest -q -m slow $(CI_SLOW_TESTS) $(PYTEST_ARGS)

# The core install (pip install fleetdata: shard reader and numpy loaders, no torch, no pipeline) in
# fresh venvs: Python 3.12 at the oldest versions pyproject.toml admits, Python 3.13 at the lock.
PY312 ?= $(firstword $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12) $(shell command -v python3.12))
PY313 ?= $(firstword $(wildcard $(HOME)/.pyenv/versions/3.13*/bin/python3.13) $(shell command -v python3.13))
# bin/pytest, not python -m pytest: the repository root on sys.path would shadow the installed package.
CORE_TESTS := -q -p no:cacheprovider --noconftest -o addopts='' -m core tests/loaders/test_core_reader.py
test-core: ## the core install's tests on Python 3.12 (oldest bounds) and 3.13 (locked set), in build/core-py*
	@test -n "$(PY312)" -a -n "$(PY313)" || { echo "test-core needs python3.12 and python3.13 (PY312=, PY313=)"; exit 1; }
	rm -rf build/core-py3.12 build/core-py3.13
	$(PY312) -m venv build/core-py3.12
	build/core-py3.12/bin/pip install --quiet -c constraints-oldest.txt . pytest
	build/core-py3.12/bin/pytest $(CORE_TESTS)
	$(PY313) -m venv build/core-py3.13
	build/core-py3.13/bin/pip install --quiet -c constraints.txt . pytest
	build/core-py3.13/bin/pytest $(CORE_TESTS)

lock: ## rebuild .venv from pyproject.toml's ranges and write what it installed to constraints.txt
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -m fleetdata.lockfile constraints.txt
	touch $(STAMP)

bench: $(STAMP) ## all benchmarks, JSON on stdout
	$(FD) bench all --json

clean: ## remove generated data and builds (keeps .venv)
	rm -rf data build .pytest_cache
