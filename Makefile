# drive-r1. `make demo` and `make test` do all set-up on a fresh machine.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
PYTHON  := $(BIN)/python
# The CPU build of torch 2.13.0 that lies on this machine's disk. An unpinned torch would pull a CUDA build.
TORCH_PIN ?= torch==2.13.0
STAMP   := $(VENV)/.installed
PRESET  ?= small
RUNS    ?= runs/$(PRESET)
DATA    ?= $(RUNS)/data
NPROC   ?= 1

.PHONY: setup test lint demo data train-sft train-grpo eval bench clean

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

demo: setup
	$(PYTHON) -m drive_r1.demo --preset $(PRESET) --out $(RUNS)

clean:
	rm -rf runs .pytest_cache
