# Two commands do everything on a fresh machine:
#   make demo   set up, then run the main job on the embedded default
#   make test   set up, then the test suite (what CI runs)
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# The CPU wheel: a plain `torch` would pull a multi-GB CUDA build.
TORCH_SPEC := torch==2.13.0
STAMP := $(VENV)/.installed
DEMO_CONFIG ?= examples/toy_regression/toy_regression_cfg.py
DEMO_WORK_DIR ?= work_dirs/demo
PYTEST_ARGS ?=

.PHONY: setup demo test test-slow bench lint clean system-deps

setup: $(STAMP)

# open3d's shared library links Debian's libusb-1.0; install it when it is missing.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then \
		echo "installing Debian's libusb-1.0-0 (needed by open3d)"; \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq libusb-1.0-0; \
	fi

$(STAMP): pyproject.toml | system-deps
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[dev]"
	$(PY) -c "import torch, numpy, cv2, open3d, mcap, tqdm, matplotlib; print('environment ready: torch', torch.__version__)"
	@touch $(STAMP)

demo: setup
	$(PY) train.py $(DEMO_CONFIG) --work-dir $(DEMO_WORK_DIR)
	$(PY) test.py $(DEMO_CONFIG) $(DEMO_WORK_DIR)/latest.pth --out $(DEMO_WORK_DIR)/results.json
	@echo "demo outputs (config, logs, checkpoints, results.json) are in $(DEMO_WORK_DIR)/"

test: setup
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-slow: setup
	$(PY) -m pytest -q -m slow $(PYTEST_ARGS) || [ $$? -eq 5 ]  # 5: no slow tests collected yet

bench: setup
	@set -e; for b in benchmarks/bench_*.py; do [ -e "$$b" ] || continue; echo "== $$b"; $(PY) "$$b"; done

lint: setup
	$(VENV)/bin/ruff check plugin tests train.py test.py data_tools benchmarks examples

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache work_dirs
