# Two commands set up a fresh machine: `make demo` and `make test`
# (lint, typecheck, the documentation's strict build and the tests).
# Each creates .venv when it is missing or older than pyproject.toml.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# The CPU wheel of torch; plain `torch` would pull a multi-GB CUDA build.
TORCH := torch==2.13.0
OUT ?= out
# Installed without their declared dependencies (see pyproject.toml, extra "baselines").
NO_DEPS_BASELINES := extremitypathfinder==2.7.2 gym-collision-avoidance==0.0.3

.PHONY: demo test lint typecheck docs pytest bench fuzz soak clean

$(VENV)/.stamp-demo: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH)
	$(PIP) install -q -e '.[qp,plot,learning]'
	touch $@

$(VENV)/.stamp-dev: pyproject.toml $(VENV)/.stamp-demo
	$(PIP) install -q -e '.[qp,plot,learning,gym,docs,dev,baselines,distributed]'
	$(PIP) install -q --no-deps $(NO_DEPS_BASELINES)
	touch $@

demo: $(VENV)/.stamp-demo
	$(VENV)/bin/safefilter demo --out $(OUT)/demo

lint: $(VENV)/.stamp-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: $(VENV)/.stamp-dev
	$(VENV)/bin/mypy solvers safefilter learning verification

docs: $(VENV)/.stamp-dev
	$(VENV)/bin/mkdocs build --strict --site-dir $(OUT)/site

pytest: $(VENV)/.stamp-dev
	$(PY) -m pytest

test: lint typecheck docs pytest

bench: $(VENV)/.stamp-dev
	$(PY) bench/run.py --out $(OUT)/bench

# The solvers' and the filter's promises under NaN, ±inf, huge and tiny inputs: 10⁵ QPs
# on every back-end against an exact reference, 5·10⁴ filter steps (counts as JSON; hours).
fuzz: $(VENV)/.stamp-dev
	$(PY) bench/fuzz_solvers.py --problems 100000 --out $(OUT)/fuzz/solvers.json
	$(PY) bench/filter_fuzz.py --steps 50000 --seed 0 --out $(OUT)/fuzz/filter.json

# 10⁶ filter steps per back-end, resident memory every 50 000.
soak: $(VENV)/.stamp-dev
	$(PY) bench/soak.py --steps 1000000 --every 50000 --solvers default osqp_direct --out $(OUT)/bench/soak.json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache
