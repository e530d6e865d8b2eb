# scara-fault: set-up, demo, tests, lints.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
OUT    ?= out

.PHONY: setup setup-train setup-ray build demo bench bench-train bench-kernel test test-rust test-python lint fmt clean docs wheel-check

RUST_SRC := $(shell find src -name '*.rs') Cargo.toml Cargo.lock

## Create the virtualenv, install the pinned tools and build the kernel (release).
setup: $(VENV)/.installed $(VENV)/.built

$(VENV)/.installed: requirements-dev.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -r requirements-dev.txt
	touch $@

## The train extra: stable-baselines3, torch (large: ~5 GB with its CUDA libraries), TensorBoard.
setup-train: setup $(VENV)/.train-installed

$(VENV)/.train-installed: requirements-train.txt
	$(PIP) install --quiet -r requirements-train.txt
	touch $@

## The ray extra: the study's Ray backend.
setup-ray: setup $(VENV)/.ray-installed

$(VENV)/.ray-installed: requirements-ray.txt
	$(PIP) install --quiet -r requirements-ray.txt
	touch $@

## Build the native module in release mode into the virtualenv (editable install).
build: $(VENV)/.built

$(VENV)/.built: $(VENV)/.installed $(RUST_SRC)
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/maturin develop --release --quiet
	touch $@

## The paper's scenario with AnalyticFTC vs NoFTC, the threshold study, one figure.
demo: setup
	$(PY) examples/demo.py --out $(OUT)

## Throughput against MuJoCo (mj_step, rollout.Rollout), EnvPool, CartPole and SyncVectorEnv, by wall and CPU time, in one run (writes $(OUT)/bench.md).
bench: setup $(VENV)/.bench-installed
	$(PY) benchmarks/bench.py --out $(OUT)

## PPO training throughput per recipe (default / fast, torch threads) against the env alone, in one run (needs setup-train; writes $(OUT)/train_speed.md).
bench-train: setup-train
	$(PY) benchmarks/train_speed.py --out $(OUT)

$(VENV)/.bench-installed: requirements-bench.txt
	$(PIP) install --quiet -r requirements-bench.txt
	touch $@

## The documentation site (mkdocs-material + mkdocstrings) into site/; warnings are errors.
docs: setup $(VENV)/.docs-installed
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

$(VENV)/.docs-installed: requirements-docs.txt
	$(PIP) install --quiet -r requirements-docs.txt
	touch $@

## Build the wheel and drive it from a clean venv with third-party clients (SB3, TorchRL, moviepy).
wheel-check: setup
	bash scripts/wheel_check.sh

## Criterion benchmarks of the kernel step alone (no Python).
bench-kernel:
	cargo bench --features internals --bench kernel

## cargo test (no Python needed) and pytest.
test: setup test-rust test-python

test-rust:
	cargo test --quiet

test-python:
	$(PY) -m pytest -q

## cargo fmt --check, clippy -D warnings (kernel and bindings), ruff, mypy and stubtest.
lint: setup
	cargo fmt --check
	cargo clippy --quiet --all-targets -- -D warnings
	cargo clippy --quiet --all-targets --features internals -- -D warnings
	cargo clippy --quiet --features python -- -D warnings
	RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --quiet
	$(VENV)/bin/ruff check python tests examples experiments benchmarks scripts docs
	$(VENV)/bin/ruff format --check python tests examples experiments benchmarks scripts docs
	$(VENV)/bin/python -m mypy -p scara_fault
	$(VENV)/bin/python -m mypy.stubtest scara_fault._core

fmt:
	cargo fmt
	$(VENV)/bin/ruff format python tests examples experiments benchmarks

clean:
	rm -rf target $(VENV) $(OUT)
