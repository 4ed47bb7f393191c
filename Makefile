# Stereo-session photogrammetry pipeline. README: `make demo`, `make test`.
PY      := .venv/bin/python
SESSION ?=
DEMO    ?= bench
SESSIONS ?=
WORKERS ?= 2
SCENES  := bench_small bench hard

.PHONY: setup demo run test lint bench sample batch validate evaluate history clean

setup:
	@bash scripts/setup.sh

demo: setup
	@$(PY) -m simulator ensure $(DEMO) > .demo_session
	@echo "demo session: $$(cat .demo_session)"
	@$(PY) -m pipeline run "$$(cat .demo_session)"
	@$(PY) -m pipeline evaluate "$$(cat .demo_session)"
	@echo "report: $$(cat .demo_session)/out/report.html"

run: setup
	@test -n "$(SESSION)" || { echo "usage: make run SESSION=path/to/session"; exit 2; }
	$(PY) -m pipeline run "$(SESSION)"

validate: setup
	$(PY) -m pipeline validate "$(SESSION)"

evaluate: setup
	$(PY) -m pipeline evaluate "$(SESSION)"

# the suite on TEST_WORKERS processes (pytest-xdist), one test file per worker at a time, so a
# module's rendered sessions are made once; renders and working copies are locked (tests/conftest.py).
# --no-loadscope-reorder keeps tests/conftest.py's order (the longest files first) instead of
# xdist's (the files with the most tests first). The lint runs beside the tests (niced: it takes
# the core a worker leaves idle, mypy is one process), its output printed after theirs; either
# failing fails `make test`. The project's modules are byte-compiled first (__pycache__/, ignored by
# git; the installed packages are by scripts/setup.sh), so no process compiles them again.
TEST_WORKERS ?= 2
test: setup
	@mkdir -p .cache; nice -n 5 $(MAKE) --no-print-directory lint > .cache/lint.log 2>&1 & lint=$$!; \
	$(PY) -m compileall -q -j 0 pipeline stages simulator bench > /dev/null; \
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=10 tests; rc=$$?; \
	wait $$lint; lrc=$$?; echo "--- make lint (beside the tests)"; cat .cache/lint.log; \
	if [ $$lrc -ne 0 ]; then echo "make test: lint failed (exit $$lrc)"; fi; \
	[ $$rc -eq 0 ] && [ $$lrc -eq 0 ]

# the style, the types and the layer rules (pyproject.toml); part of `make test`
lint: setup
	$(PY) -m ruff check -q .
	.venv/bin/lint-imports --no-cache
	$(PY) -m mypy

bench: setup
	$(PY) bench/run_bench.py $(BENCH_ARGS)

sample: setup
	@for s in $(SCENES); do $(PY) -m simulator ensure $$s; done

batch: setup
	$(PY) -m pipeline batch $(SESSIONS) --workers $(WORKERS)

# `make history SESSIONS="a b c" [HISTORY_ARGS="--reference a --html page.html"]`
history: setup
	@test -n "$(SESSIONS)" || { echo 'usage: make history SESSIONS="session folders (run at least through register_arm)"'; exit 2; }
	$(PY) -m pipeline history $(SESSIONS) $(HISTORY_ARGS)

clean:
	rm -rf .cache .pytest_cache

# `make -j2 runs SESSIONS="a b c"`: one make job per session
RUN_TARGETS := $(addprefix run-,$(SESSIONS))
.PHONY: runs $(RUN_TARGETS)
runs: $(RUN_TARGETS)
$(RUN_TARGETS): run-%: setup
	$(PY) -m pipeline run "$*"
