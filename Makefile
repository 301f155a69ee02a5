# Two entry points for a fresh machine: `make demo` (the main job) and `make test`.
# Each creates .venv and installs the package the first time.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-stamp
export HF_HUB_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: demo test test-fast lint install

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet -e ".[dev]"
	touch $(STAMP)

# Both halves' demos, then one answered query joining them (reports/demo/act/).
demo: $(STAMP)
	$(VENV)/bin/probe demo
	$(VENV)/bin/segment demo
	$(VENV)/bin/affprobe demo-act

# The whole suite: tests/core, tests/probing, tests/segmentation, tests/act and the packages'
# doctests, in two worker processes (pytest-xdist), each test file whole in one worker.
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -n 2 --dist loadfile

# The fast tier: everything not marked slow.
test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
