# mbrig: `make demo` runs the main job on the virtual rig, `make test` runs the whole suite.
# Both create .venv and install mbrig into it when needed.
#
# Torch: with no CUDA on the machine, a CPU build is installed first (TORCH_SPEC); override
# it for your machine, e.g. `make test TORCH_SPEC='torch>=2.2'` or add an index with
# TORCH_PIP_ARGS='--index-url URL'.

PYTHON ?= python3
VENV ?= .venv
HAVE_CUDA := $(shell command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 && echo yes)
ifeq ($(HAVE_CUDA),yes)
TORCH_SPEC ?= torch>=2.2
else
TORCH_SPEC ?= torch==2.13.0
endif
TORCH_PIP_ARGS ?=
PYTEST_ARGS ?=
# Test processes (pytest-xdist; one file per process, so module fixtures run once). 0: in one process.
PYTEST_JOBS ?= 2
DEMO_ARGS ?=

BIN := $(VENV)/bin
STAMP := $(VENV)/.mbrig-installed

.PHONY: demo test test-fast install clean help

help:
	@echo "make demo   - the main job on the virtual rig (creates $(VENV), installs)"
	@echo "make test   - the whole test suite (creates $(VENV), installs)"
	@echo "make test-fast - the tests not marked slow: the inner loop (about a minute)"

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml setup.py
	$(BIN)/python -m pip install --quiet --disable-pip-version-check $(TORCH_PIP_ARGS) "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e ".[test]"
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/mbrig demo $(DEMO_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -n $(PYTEST_JOBS) --dist loadfile $(PYTEST_ARGS)

# the inner loop: every test not marked slow (training, the demo, the GPU check's dry run, ...)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n $(PYTEST_JOBS) --dist loadfile -m "not slow" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
