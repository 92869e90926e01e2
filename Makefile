# `make test` and `make demo` each set everything up from a fresh clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-fast docs demo bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[all]'
	$(PY) -m core.kernels  # compile the numba kernels into their cache once (about a minute)
	-$(VENV)/bin/rerun analytics disable >/dev/null 2>&1
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest tests --durations=15

test-fast: $(STAMP)  # everything but the tests marked slow (training, Ray, servers)
	$(PY) -m pytest tests -m "not slow"

docs: $(STAMP)  # the docs site, from docs/ into site/ (any broken link fails it)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

demo: $(STAMP)
	$(PY) -m clients.demo --model hard-s2-n10-m5

bench: $(STAMP)
	$(PY) benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) .pytest_cache site
