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
# The main job on the embedded default: generate the procedural driving dataset,
# NS-MAE pre-train the tiny BEVFusion-like embedding, evaluate, look at the renders.
DEMO_DATA ?= data/synthetic
DEMO_CONFIG ?= configs/nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py
DEMO_WORK_DIR ?= work_dirs/demo
DEMO_EPOCHS ?= 20
DEMO_SCENES ?= 6
DEMO_FRAMES ?= 6
PYTEST_ARGS ?=

.PHONY: setup demo toy-demo test test-slow bench lint clean system-deps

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

$(DEMO_DATA)/infos_train.json: | setup
	$(PY) data_tools/create_synthetic.py --out $(DEMO_DATA) --scenes $(DEMO_SCENES) \
		--frames-per-scene $(DEMO_FRAMES) --sweeps 0 --seed 0 --workers 2

demo: setup $(DEMO_DATA)/infos_train.json
	$(PY) train.py $(DEMO_CONFIG) --work-dir $(DEMO_WORK_DIR) \
		--cfg-options train_cfg.max_epochs=$(DEMO_EPOCHS) \
		train_dataloader.dataset.data_root=$(DEMO_DATA) val_dataloader.dataset.data_root=$(DEMO_DATA)
	$(PY) test.py $(DEMO_CONFIG) $(DEMO_WORK_DIR)/latest.pth --out $(DEMO_WORK_DIR)/results.json \
		--cfg-options val_dataloader.dataset.data_root=$(DEMO_DATA)
	$(PY) data_tools/export_embedding.py $(DEMO_WORK_DIR)/latest.pth $(DEMO_WORK_DIR)/embedding.pth
	$(PY) data_tools/visualize_render.py $(DEMO_CONFIG) $(DEMO_WORK_DIR)/latest.pth --index 0 \
		--out $(DEMO_WORK_DIR)/renders --cfg-options val_dataloader.dataset.data_root=$(DEMO_DATA)
	$(PY) data_tools/visualize_dataset.py --infos $(DEMO_DATA)/infos_val.json --index 0 \
		--out $(DEMO_WORK_DIR)/dataset_panel.png
	@echo "demo: dataset in $(DEMO_DATA)/; config, logs, checkpoints, learning_curves.png, results.json,"
	@echo "      embedding.pth (for fine-tuning), renders/ and dataset_panel.png in $(DEMO_WORK_DIR)/"

toy-demo: setup
	$(PY) train.py examples/toy_regression/toy_regression_cfg.py --work-dir work_dirs/toy_demo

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
