# Set-up is part of every target: a fresh clone needs only `make train` or `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= experiments/cpu_small.json
PYTEST_ARGS ?=

.PHONY: install test test-fast train eval deploy bench notebooks clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" $(PYTEST_ARGS)

train: $(STAMP)
	$(BIN)/python -m wbcl_jax.train --config $(CONFIG) --out runs/$(basename $(notdir $(CONFIG)))

EVAL_ARGS ?=
eval: $(STAMP)
	$(BIN)/python -m wbcl_jax.eval --experiment all --out runs/eval $(EVAL_ARGS)

DEPLOY_ARGS ?= --scene flat --checkpoint runs/cpu_small --duration 2 --command 0.5 0 0
deploy: $(STAMP)
	$(BIN)/python -m wbcl_jax.deploy $(DEPLOY_ARGS)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_env.py --quick
	$(BIN)/python benchmarks/bench_hqp.py --quick
	$(BIN)/python benchmarks/bench_follower.py --quick
	$(BIN)/python benchmarks/bench_deploy.py --seconds 0.5 --realtime-seconds 0.5

notebooks: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_notebooks.py

clean:
	rm -rf $(VENV) runs .pytest_cache
