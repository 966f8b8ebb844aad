# drive-r1. `make demo` and `make test` do all set-up on a fresh machine.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
PYTHON  := $(BIN)/python
# The CPU build of torch 2.13.0 that lies on this machine's disk. An unpinned torch would pull a CUDA build.
TORCH_PIN ?= torch==2.13.0
STAMP   := $(VENV)/.installed
PRESET  ?= tiny-vision
RUNS    ?= runs/$(PRESET)
NPROC   ?= 1
SET     ?=
# SET="stage2_from=stage1 quantile=0.8" overrides keys of configs/$(PRESET)/pipeline.toml; SET="stage0:train.steps=600"
# a key of one training step's config
PIPE    := $(PYTHON) -m drive_r1.pipeline --preset $(PRESET) --runs $(RUNS) --nproc $(NPROC) $(foreach s,$(SET),--set $(s))

.PHONY: setup test lint demo data train-sft train-grpo eval eval-fresh bench bench-setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PYTHON) || $(PY) -m venv $(VENV)
	$(PYTHON) -m pip install -q --upgrade pip
	$(PYTHON) -m pip install -q "$(TORCH_PIN)"
	$(PYTHON) -m pip install -q -e ".[test,plot]"
	touch $(STAMP)

test: setup
	$(BIN)/pytest tests

lint: setup
	$(BIN)/ruff check .

bench-setup: setup
	$(PYTHON) -m pip install -q -e ".[bench]"

bench: bench-setup
	$(PYTHON) -m bench.generate
	$(PYTHON) -m bench.score
	$(PYTHON) -m bench.grpo_step
	$(PYTHON) -m bench.sft_step
	$(PYTHON) -m bench.prefetch
	$(PYTHON) -m bench.trl_race

# The Drive-R1 pipeline on the built-in world (configs/$(PRESET)/). NPROC=2 runs each step under torchrun;
# SET="key=value ..." overrides pipeline.toml keys.
data: setup
	$(PIPE) data

train-sft: setup
	$(PIPE) train-sft

train-grpo: setup
	$(PIPE) train-grpo

eval: setup
	$(PIPE) eval

demo: setup
	$(PIPE) demo --fresh

# The trained models on val scenes of another world seed, which no preset setting was chosen on (RUNS/fresh/)
eval-fresh: setup
	$(PIPE) eval-fresh

clean:
	rm -rf runs .pytest_cache
