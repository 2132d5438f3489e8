# Two commands on a fresh machine: `make demo` (serve the bundled model, drive an episode over gRPC) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch 2.13.0's CPU build ("+cpu") where the machine has no NVIDIA GPU, its CUDA build where it has one;
# `make setup TORCH=torch==2.13.0` forces the CUDA build, `TORCH=torch==2.13.0+cpu` the CPU one.
TORCH ?= $(if $(shell command -v nvidia-smi 2>/dev/null),torch==2.13.0,torch==2.13.0+cpu)
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: setup demo test lint typecheck unit bench clean

$(VENV)/.installed: pyproject.toml setup.py requirements/smax-no-deps.txt requirements/offline-rl-no-deps.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e ".[dev,smax,offline-rl]"
	$(BIN)/pip install -q --no-deps -r requirements/smax-no-deps.txt
	$(BIN)/pip install -q --no-deps -r requirements/offline-rl-no-deps.txt
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/python -m comat_eval.demo

lint: setup
	$(BIN)/ruff check .

typecheck: setup
	$(BIN)/mypy

unit: setup
	$(BIN)/python -m pytest -q

test: lint typecheck unit

bench: setup
	$(BIN)/python bench/train_throughput.py
	$(BIN)/python bench/plan_latency.py
	$(BIN)/python bench/registry.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis
