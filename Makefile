# mpic_fenicsx: `make demo` and `make test` each set up .venv from nothing.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
MPIEXEC := $(VENV)/bin/mpiexec
NP ?= 2
DEMO ?= demos/shear_bands.py
PYTEST := -m mpi4py -m pytest -q --strict-markers
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-serial test-mpi bench atlas docs lint clean

venv: $(STAMP)

# Re-install only when the package metadata changes; a second run takes seconds.
$(STAMP): pyproject.toml
	@set -e; \
	if [ ! -x "$(PY)" ]; then \
	  pybin=$$(./.ci/find_python); \
	  echo "creating $(VENV) with $$pybin"; \
	  "$$pybin" -m venv "$(VENV)"; \
	fi; \
	"$(PY)" -m pip install -q --upgrade pip; \
	"$(PY)" -m pip install -q -e ".[wheel,demos,test]"; \
	touch "$(STAMP)"

demo: venv
	$(MPIEXEC) -n $(NP) $(PY) $(DEMO)

# A hang that holds the GIL escapes pytest-timeout; the wall-clock limit of each run
# turns it into a failure too.
RUN_LIMIT ?= timeout -k 30 1800

test: venv
	$(RUN_LIMIT) $(PY) $(PYTEST) tests
	$(RUN_LIMIT) $(MPIEXEC) -n 2 $(PY) $(PYTEST) tests
	$(RUN_LIMIT) $(MPIEXEC) -n 3 $(PY) $(PYTEST) tests

test-serial: venv
	$(PY) $(PYTEST) tests

bench: venv
	@set -e; for b in benchmarks/*.py; do \
	  grep -q '__main__' $$b || continue; \
	  echo "== $$b"; $(PY) $$b --quick; done  # modules without a main (shared cases) are not run

# The full speed-accuracy atlas (hours on a shared machine): output/atlas/atlas.json and
# one PNG per study; `make bench` runs its --quick size with the other benchmarks.
atlas: venv
	$(PY) benchmarks/atlas.py

# Warnings are errors (-W): a docstring or page that does not render fails the build.
docs: venv
	$(PY) -m pip install -q -e ".[docs]"
	$(VENV)/bin/sphinx-build -q -W --keep-going -b html docs docs/_build/html

# DOLFINx's ruff configuration (pyproject.toml [tool.ruff]): findings and formatting.
lint: venv
	$(PY) -m pip install -q -e ".[lint]"
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf output docs/_build
