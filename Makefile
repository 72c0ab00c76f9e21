# mu2e-ablate. Every target that needs Python bootstraps .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
OVERRIDES ?=

.DEFAULT_GOAL := help
.PHONY: help install test bench lint fingerprint mutation table tune validate tune-pid figures baseline robustness export quantize docs clean

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  make %-10s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,ray,hls,sbx]'
	touch $(STAMP)

install: $(STAMP) ## make .venv and install the package into it (idempotent)

# Three workers on two cores: the suite's workers wait on their subprocesses, locks and
# files part of the time, and on a shared machine a third keeps both cores busy
# (docs/performance.md, "The test suite").
TEST_JOBS ?= 3
test: $(STAMP) ## run the test suite, one test file per worker process (TEST_JOBS=3)
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile

bench: $(STAMP) ## performance benchmark -> results/bench/bench.json
	$(PY) -m mu2e_ablate bench $(OVERRIDES)

lint: $(STAMP) ## ruff (lint + format check) and mypy on the package
	$(PY) -m ruff check mu2e_ablate tests tools
	$(PY) -m ruff format --check mu2e_ablate tests tools
	$(PY) -m mypy mu2e_ablate

fingerprint: $(STAMP) ## hashes of the numerics: diff its output before and after a change that must not move a number
	@$(PY) -W ignore tools/fingerprint.py

MODULES ?=
WORKERS ?= 1
mutation: $(STAMP) ## mutation testing (mutmut, installed when missing) of the modules behind the numbers, outside CI (MODULES=stats,table WORKERS=1)
	$(PY) tools/mutation.py $(if $(MODULES),--modules $(MODULES),) --workers $(WORKERS)

SEEDS ?=
SEED_ARG := $(if $(SEEDS),seed=$(SEEDS),)

table: $(STAMP) ## main job: run what is missing of sweeps/paper_table.yaml, then table + figures (SEEDS=0,1 OVERRIDES="...")
	$(PY) -m mu2e_ablate sweep paper_table $(SEED_ARG) $(OVERRIDES)

figures: $(STAMP) ## redraw the figures from the run records (OVERRIDES="results_dir=...")
	$(PY) -m mu2e_ablate figures $(OVERRIDES)

baseline: $(STAMP) ## noise vs tuned PID on setting seeds 0..8 (no RL), table + spill figure
	$(PY) -m mu2e_ablate baseline $(OVERRIDES)

tune: $(STAMP) ## Optuna search over the PID gains (TARGET=agent OVERRIDES="experiment=headline" for RL settings)
	$(PY) -m mu2e_ablate optuna target=$(or $(TARGET),pid) $(OVERRIDES)

robustness: $(STAMP) ## score the table's trained controllers on shifted simulators -> results/tables/robustness.*, figures/robustness.png
	$(PY) -m mu2e_ablate robustness $(SEED_ARG) $(OVERRIDES)

export: $(STAMP) ## the table's controllers: linear ones as C99 fixed point checked bit for bit, MLPs as ONNX -> results/exports/<run_id>/
	$(PY) -m mu2e_ablate export $(SEED_ARG) $(OVERRIDES)

quantize: $(STAMP) ## the SDF each exported controller loses per word length -> results/tables/quantization.*, figures/quantization.png
	$(PY) -m mu2e_ablate quantize $(SEED_ARG) $(OVERRIDES)

validate: $(STAMP) ## reduced model vs macro-particle tracking -> results/validation/
	$(PY) -m mu2e_ablate validate $(OVERRIDES)

tune-pid: $(STAMP) ## gradient-tune the PID gains through the simulator
	$(PY) -m mu2e_ablate tune-pid $(OVERRIDES)

docs: $(STAMP) ## regenerate docs/configuration.md (every key: type, default, accepted values) from the schema
	$(PY) -m mu2e_ablate.config.reference docs/configuration.md

clean: ## remove generated results (keeps .venv)
	rm -rf results
