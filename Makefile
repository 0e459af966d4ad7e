# Quick start: `make demo` runs the paper scenario, `make test` runs the test suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast test-slow test-min bench report lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/regionreach simulate --preset paper --out out/paper

# The whole suite, the slow checks of the headline claims included (what CI runs), in two
# runs: one process compiling every program of the suite crashed inside XLA's compiler
# (a segfault, then an abort, at 6.8 GB resident) after some 150 tests. Each run spreads its
# tests over TEST_WORKERS processes (pytest-xdist): the suite is compile-bound and XLA
# compiles on one thread, so 2 workers on 2 cores took the fast tests from 23.4 to 14.8 min.
# A test file stays in one worker (--dist loadfile), so its module fixtures compile once.
# Both runs and all their workers share one persistent compile cache (a fresh folder per
# `make test`, removed at the end; REGIONREACH_COMPILE_CACHE set by you is used as it is):
# the same programs recur across files, workers and the two runs. A clean clone on this
# 2-vCPU VM (2026-12-18), once the solver stages became a loop (half the compile): fast
# 15.0 min, slow 9.9 min (before: 16.8 and 17.4); later that day, with the n-D tests added,
# fast 12.1 min (306 tests), slow 7.5 min, 21.1 min for the whole command with its venv;
# on 2026-12-20 (a faster day): fast 10.1 min (328 tests), slow 7.8 min, 18.1 min in all;
# later that day fast 8.7 min (334 tests), slow 6.7 min (20), 16.4 min in all; then
# fast 9.4 min (339), slow 6.1 min (20), 15.7 min in all; late that day (the VM slower)
# fast 10.2 min (341), slow 6.6 min (20), 17.0 min in all.
# On 2026-12-21, once every time-stepping loop compiles as one XLA:CPU kernel: fast 6.9 min
# (355 tests), slow 5.0 min (20), 12.0 min for the test command; later that day, on clean
# clones, 359 fast tests 9.3 and 5.5 min, slow 4.9 and 3.2 min: 14.4 and 8.8 min in all;
# that evening 362 fast 7.2 min, slow 4.1 min, 11.4 min for the test command; late that
# night 364 fast 7.1 min, slow 4.3 min, 11.6 min with the venv. On 2026-12-22 (512-bit
# vectors, a lane of member blocks per core in each worker): 370 fast 5.2 min, slow 3.4 min
# (20), 8.7 min for the test command on a clean clone. On 2026-12-25 (a slower hour: the
# demo 48 s against 38): 371 fast 7.1 min, slow 4.4 min (20), 11.7 min with the venv;
# later (d44a00e) 373 fast 6.8 min, slow 4.3 min, 11.3 min with the venv.
# The slow run's critical path is the quick reproduction report (about 3.5 min).
TEST_WORKERS ?= 2
test: $(STAMP)
	@set -e; if [ -z "$${REGIONREACH_COMPILE_CACHE+set}" ]; then \
	  REGIONREACH_COMPILE_CACHE="$$(mktemp -d)"; trap 'rm -rf "$$REGIONREACH_COMPILE_CACHE"' EXIT; \
	  export REGIONREACH_COMPILE_CACHE; fi; \
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m 'not slow'; \
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist load -m slow

# The quick development loop: everything but the tests marked slow.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m 'not slow'

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist load -m slow

# The fast tests in a separate venv with every dependency at exactly its floor in pyproject.toml.
MIN_VENV := .venv-min
$(MIN_VENV)/.installed: pyproject.toml
	test -x $(MIN_VENV)/bin/python || $(PYTHON) -m venv $(MIN_VENV)
	$(MIN_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(PYTHON) -c "import re, tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
	deps = p['dependencies'] + p['optional-dependencies']['test']; \
	print('\\n'.join(re.sub(r'>=', '==', d) for d in deps))" > $(MIN_VENV)/floors.txt
	$(MIN_VENV)/bin/python -m pip install --quiet -c $(MIN_VENV)/floors.txt -e '.[test]'
	touch $@

test-min: $(MIN_VENV)/.installed
	$(MIN_VENV)/bin/python -m pip list | grep -iE '^(jax|jaxlib|optax|numpy|scipy|matplotlib|tomli.w|tqdm) '
	$(MIN_VENV)/bin/python -m pytest -q -m 'not slow' -p no:cacheprovider

bench: $(STAMP)
	$(BIN)/python benchmarks/single_run.py

report: $(STAMP)
	$(BIN)/regionreach report reproduction --out docs/

lint: $(STAMP)
	$(BIN)/ruff check regionreach_jax tests benchmarks

clean:
	rm -rf $(VENV) $(MIN_VENV) out build *.egg-info
