# The two contract commands: `make run` and `make test`. Both build everything from nothing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

# dvc.yaml's stages call `lapcam`, so the venv goes first on PATH; DVC must not phone home.
export PATH := $(abspath $(BIN)):$(PATH)
export DVC_NO_ANALYTICS := 1
# Compiled, validated FMU libraries by content (fmus/build_cache.py): an export that generates
# the code of an earlier one (the test suite's temporary pipelines, a rerun on data that leaves
# the FMUs' tissue row unchanged) skips gcc and FMPy's validation.
export LAPCAM_BUILD_CACHE ?= $(abspath .build-cache)

.PHONY: run test test-inputs venv fmus browser sundials clean bench

venv: $(STAMP)

# Pinned environment: pyproject pins the direct dependencies, requirements.lock the rest.
$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c requirements.lock -e '.[test]'
	touch $@

# The whole pipeline (dvc.yaml): only the stages whose data, code or params changed rerun.
# Each stage prints its own time ("lapcam STAGE: finished in ..."); a second run does nothing.
run: $(STAMP) sundials
	@start=$$(date +%s); dvc repro && \
	  echo "make run: pipeline done in $$(( $$(date +%s) - start )) s; report: reports/index.html"

# The FMUs the tests run: the pipeline up to its fmus stage (data -> fit -> FMUs).
fmus: $(STAMP) sundials
	dvc repro fmus

# What the tests run against: the pipeline's FMUs and its controller (data -> fit -> FMUs, design).
test-inputs: $(STAMP) sundials
	dvc repro fmus design

# The report's rendering test needs Debian's chromium: installed here when missing and possible
# (root with apt-get, as on CI); otherwise that one test is skipped and says why. After sundials:
# one apt-get at a time.
browser: sundials
	@command -v chromium >/dev/null 2>&1 || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }; } || \
	  echo "make: chromium is not installed; the report rendering test will be skipped"

# The FMUs' co-simulation interface links Debian's SUNDIALS (CVODE) statically, and Ecos (the
# co-simulation engine the tests compare with) needs libtbb12: both installed here when missing
# and possible (root with apt-get, as on CI); otherwise the FMUs are model exchange only and the
# tests that need co-simulation are skipped, saying why.
sundials:
	@{ [ -f /usr/include/cvode/cvode.h ] && [ -f /usr/include/suitesparse/klu.h ] && ldconfig -p | grep -q libtbb.so.12; } || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsundials-dev libsuitesparse-dev libtbb12 >/dev/null; }; } || \
	  echo "make: libsundials-dev or libsuitesparse-dev is not installed; the FMUs are built for model exchange only"

# Two pytest-xdist workers (this project's machines have two cores), a test file per work unit
# (module fixtures are built once) in collection order: tests/conftest.py puts the slow
# temporary-repository pipeline tests first, so one worker runs them while the other runs the rest.
# The 20 slowest tests are listed at the end (where the suite's time goes, on any machine).
# The setup runs two jobs at a time: the Debian packages install while pip fills the venv and
# while the pipeline builds the FMUs.
TEST_WORKERS ?= 2
test:
	@$(MAKE) --no-print-directory -j2 test-inputs browser
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=20

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_fit.py

clean:
	rm -rf $(VENV) data/bundled data/processed results reports fmus/*.fmu fmus/build .build-cache
