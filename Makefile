# Two commands for a fresh clone:  make demo  (set up + main job)  and  make test  (set up + tests).
# The set-up lives in .venv and is reused while pyproject.toml is unchanged.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.semrecon-installed

.PHONY: setup demo test test-all gallery clean-artifacts

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: the CPU wheel on local disk (an unpinned torch pulls a multi-GB CUDA build)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]"
	# numba's kernels compiled into its cache now, as an installer compiles, not in the first run
	$(PY) -m flows.precompile
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/semrecon run

test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m ""

gallery: setup
	$(PY) benchmarks/synthetic_gallery.py

clean-artifacts:
	rm -rf artifacts/*/ outputs/
