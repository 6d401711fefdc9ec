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
# The main job on the embedded default (configs/study/demo.py): generate the procedural driving dataset,
# NS-MAE pre-train the tiny BEVFusion, fine-tune it with 10 % of the labels from scratch and from the
# pre-trained embedding, evaluate both, draw the renders, boxes and learning curves, print one table.
DEMO_STUDY ?= configs/study/demo.py
DEMO_WORK_DIR ?= work_dirs/demo
DEMO_DATA ?= data/synthetic
PYTEST_ARGS ?=

.PHONY: setup demo toy-demo test test-slow bench bench-anchors bench-readme lint clean system-deps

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
	$(PY) data_tools/study.py --config $(DEMO_STUDY)
	$(PY) data_tools/visualize_dataset.py --infos $(DEMO_DATA)/infos_val.json --index 0 \
		--out $(DEMO_WORK_DIR)/dataset_panel.png
	@echo "demo: dataset in $(DEMO_DATA)/; in $(DEMO_WORK_DIR)/: study.md (the table), study.json, study.png,"
	@echo "      pretrain_nsmae_s0/ (NS-MAE run: learning_curves.png, renders/, embedding.pth),"
	@echo "      finetune_{scratch,nsmae}_r0.25_s0/ (learning_curves.png, show/ boxes, results_nusc.json),"
	@echo "      dataset_panel.png"

toy-demo: setup
	$(PY) train.py examples/toy_regression/toy_regression_cfg.py --work-dir work_dirs/toy_demo

test: setup
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-slow: setup
	NSMAE_FUZZ_EXAMPLES=$${NSMAE_FUZZ_EXAMPLES:-2000} $(PY) -m pytest -q -m "slow or fuzz" $(PYTEST_ARGS)

bench: setup
	@set -e; for b in benchmarks/bench_*.py; do [ -e "$$b" ] || continue; echo "== $$b"; $(PY) "$$b"; done

# The kernel benchmarks against the REAL anchor libraries, side by side in one run: an ignored .venv-anchors/
# with torch (the CPU wheel), spconv 2.3.8 (its CPU wheel), nerfacc 0.5.3 and numpy only (nsmae's ops need no
# more; it is imported from plugin/ via PYTHONPATH, not installed). Without it each benchmark skips its anchor
# rows and says so. BENCH_ANCHORS_ARGS goes to every benchmark, e.g. BENCH_ANCHORS_ARGS="--threads 1".
ANCHORS_VENV := .venv-anchors
ANCHORS_PY := $(ANCHORS_VENV)/bin/python
ANCHORS_STAMP := $(ANCHORS_VENV)/.installed
ANCHORS_SPEC := spconv==2.3.8 nerfacc==0.5.3 numpy
KERNEL_BENCHES := benchmarks/bench_volume_rendering.py benchmarks/bench_bev_pool.py benchmarks/bench_voxelize.py \
	benchmarks/bench_sparse_conv.py
BENCH_ANCHORS_ARGS ?=

$(ANCHORS_STAMP):
	@test -x $(ANCHORS_PY) || $(PYTHON) -m venv $(ANCHORS_VENV)
	$(ANCHORS_PY) -m pip install -q "$(TORCH_SPEC)" $(ANCHORS_SPEC)
	$(ANCHORS_PY) -c "import torch, numpy, spconv, nerfacc; print('anchors ready: torch', torch.__version__, \
		'spconv', spconv.__version__, 'nerfacc', nerfacc.__version__)"
	@touch $(ANCHORS_STAMP)

bench-anchors: $(ANCHORS_STAMP)
	@set -e; for b in $(KERNEL_BENCHES); do echo "== $$b"; PYTHONPATH=plugin $(ANCHORS_PY) "$$b" $(BENCH_ANCHORS_ARGS); done

# The README's benchmark table, regenerated from what the scripts print: the kernel benchmarks as bench-anchors runs
# them, each with --json $(BENCH_README_DIR)/<name>.json, then bench_training.py --sizes design (the main venv;
# BENCH_TRAINING_ARGS goes to it, e.g. "--threads 1"), then benchmarks/readme_table.py rewrites the lines between
# README.md's benchmarks:start / benchmarks:end markers from those files (the machine named from them). The folder's
# old JSON files are removed first, so that a benchmark that no longer runs leaves no stale row.
BENCH_README_DIR := work_dirs/bench_readme
BENCH_TRAINING_ARGS ?=

bench-readme: $(ANCHORS_STAMP) setup
	@set -e; mkdir -p $(BENCH_README_DIR); rm -f $(BENCH_README_DIR)/*.json; \
	for b in $(KERNEL_BENCHES); do echo "== $$b"; PYTHONPATH=plugin $(ANCHORS_PY) "$$b" \
		--json $(BENCH_README_DIR)/$$(basename "$$b" .py).json $(BENCH_ANCHORS_ARGS); done; \
	echo "== benchmarks/bench_training.py --sizes design"; \
	$(PY) benchmarks/bench_training.py --sizes design --json $(BENCH_README_DIR)/bench_training_design.json \
		$(BENCH_TRAINING_ARGS); \
	$(PY) benchmarks/readme_table.py --dir $(BENCH_README_DIR)

# ruff (style, imports, line length) and the package's layering (the import-linter contracts in pyproject.toml).
lint: setup
	$(VENV)/bin/ruff check plugin tests train.py test.py data_tools benchmarks examples configs
	$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache work_dirs
