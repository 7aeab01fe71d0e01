# Every target bootstraps .venv when it is missing or older than pyproject.toml (stamp file).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CONFIG ?= configs/fit/quick.yaml
PYTEST_ARGS ?=

.PHONY: all train test bench tensorboard study system-deps clean

all: test

system-deps:
	@bash scripts/system_deps.sh

$(STAMP): pyproject.toml | system-deps
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

train: $(STAMP)
	$(PY) evaluate.py --config $(CONFIG)

study: $(STAMP)
	$(PY) evaluate.py --config configs/fit/thesis_tables.yaml

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/ransac_speed.py

tensorboard: $(STAMP)
	$(VENV)/bin/tensorboard --logdir runs --bind_all

clean:
	rm -rf $(VENV) runs outputs .pytest_cache
