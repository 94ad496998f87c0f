# Two entry points for a fresh machine (see README.md):
#   make demo   set everything up and run the demo (tools/demo.py: Ev-3DOD on a fresh synthetic
#               sequence, streamed at 100 Hz; table and pictures in output/demo)
#   make test   set everything up and run the test suite
# Each creates .venv, installs torch==2.13.0 FIRST (a bare `torch` pulls a multi-GB CUDA build),
# then the package with its test, viz and dsec extras.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.pcdet_ev_installed

.PHONY: demo test setup lint clean

$(STAMP): setup.py pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test,viz,dsec]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) tools/demo.py

# pytest exits 5 when it collects no test: that is not a failure of the suite. -n runs the test
# files on TEST_WORKERS processes (pytest-xdist; --dist loadfile keeps each file's tests, and its
# module-scoped fixtures, on one process); the suite's tensors are tiny and each process uses one
# thread (tests/conftest.py), so two processes fill the 2-core CI machine. --durations=15 lists
# the 15 slowest tests at the end, so the slow ones stay visible in every CI log.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q tests -n $(TEST_WORKERS) --dist loadfile --durations=15; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 0; fi; exit $$rc

lint: $(STAMP)
	$(PY) -m pip install --quiet ruff
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
