# Two commands on a fresh machine with Python 3.11+ and pip: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# pytest-xdist workers: most of a test's time is one thread running small XLA loops, so two
# processes on two cores take about 0.6 of the serial time (8.2 against 13.3 min, 2026-12-18);
# work stealing evens out the last minutes (8.5 against 9.4 min back to back)
TEST_WORKERS ?= auto
XDIST := -n $(TEST_WORKERS) --dist worksteal

.PHONY: demo test test-slow lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) experiments/reproduce_paper.py --out results/paper --force

test: $(STAMP) lint
	$(PY) -m pytest -q $(XDIST)

test-slow: $(STAMP)
	$(PY) -m pytest -q $(XDIST) -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check piezojax tests experiments
	$(VENV)/bin/ruff format --check piezojax tests experiments

bench: $(STAMP)
	$(PY) experiments/bench_simulate.py --out results/bench

clean:
	rm -rf $(VENV) results .pytest_cache
