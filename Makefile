# Two commands on a fresh machine with Python 3.11+ and pip: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# pytest-xdist workers: most of a test's time is one thread compiling small XLA programs, so one
# process per core beats one process. Each module whose tests share compiled programs is one unit
# of work (an xdist group), the longest first (tests/conftest.py; docs/testing.md)
TEST_WORKERS ?= auto
XDIST := -n $(TEST_WORKERS) --dist loadgroup

.PHONY: demo test test-slow test-oldest lint docs bench clean firmware-tools

# The oldest versions that pyproject.toml admits: every dependency (and the build backend) pinned
# to its lower bound (tools/oldest_constraints.py), in a venv of its own; test-oldest runs the
# lint and the suite there, so that each lower bound is one the suite has passed with.
VENV_OLDEST := .venv-oldest
PY_OLDEST := $(VENV_OLDEST)/bin/python
STAMP_OLDEST := $(VENV_OLDEST)/.installed

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --no-compile -e ".[test]"
	$(PY) -m compileall -q -j 0 -x '/tests?/' "$$($(PY) -c 'import sysconfig; print(sysconfig.get_path("purelib"))')" >/dev/null
	touch $(STAMP)

# pip byte-compiles every file of every wheel, one at a time; compileall skips the packages'
# own test suites and uses every core (7 s of the 40 s install on two cores)
# the docs extra (mkdocs-material, mkdocstrings): a third of the install's time, so only for
# the targets that build the site (make docs, and test-slow's mkdocs build --strict)
DOCS_STAMP := $(VENV)/.installed-docs
$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[test,docs]"
	touch $(DOCS_STAMP)

demo: $(STAMP)
	$(PY) experiments/reproduce_paper.py --out results/paper --force

test: $(STAMP) lint
	$(PY) -m pytest -q $(XDIST)

test-slow: $(DOCS_STAMP)
	PIEZOJAX_TEST_FAST_COMPILE=0 $(PY) -m pytest -q $(XDIST) -m slow

$(STAMP_OLDEST): pyproject.toml tools/oldest_constraints.py
	rm -rf $(VENV_OLDEST)
	$(PYTHON) -m venv $(VENV_OLDEST)
	$(PY_OLDEST) -m pip install --quiet --upgrade pip
	$(PY_OLDEST) tools/oldest_constraints.py > $(VENV_OLDEST)/constraints.txt
	$(PY_OLDEST) -m pip install --quiet -c $(VENV_OLDEST)/constraints.txt setuptools wheel
	$(PY_OLDEST) -m pip install --quiet --no-build-isolation -c $(VENV_OLDEST)/constraints.txt \
		-e ".[test]"
	touch $(STAMP_OLDEST)

test-oldest: $(STAMP_OLDEST)
	$(VENV_OLDEST)/bin/ruff check piezojax tests experiments
	$(VENV_OLDEST)/bin/ruff format --check piezojax tests experiments
	$(PY_OLDEST) -m pytest -q $(XDIST)

lint: $(STAMP)
	$(VENV)/bin/ruff check piezojax tests experiments tools benchmarks
	$(VENV)/bin/ruff format --check piezojax tests experiments tools benchmarks

docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet --site-dir site

bench: $(STAMP)
	$(PY) benchmarks/bench_simulate.py --out results/bench

# The cross-compiler of the Cortex-M4F build of `piezojax export` (docs/export.md): Debian's
# packages, through sudo unless root, and QEMU to run check.c on an emulated MPS2 Cortex-M4F.
# tests/test_export.py cross-compiles and emulates where they are on PATH.
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
firmware-tools:
	$(SUDO) apt-get update -q
	$(SUDO) apt-get install -y -q gcc-arm-none-eabi binutils-arm-none-eabi libnewlib-arm-none-eabi
	$(SUDO) apt-get install -y -q --no-install-recommends qemu-system-arm

clean:
	rm -rf $(VENV) $(VENV_OLDEST) results site .pytest_cache
