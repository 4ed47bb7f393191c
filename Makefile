# Stereo-session photogrammetry pipeline. README: `make demo`, `make test`.
PY      := .venv/bin/python
SESSION ?=
DEMO    ?= bench
SESSIONS ?=
WORKERS ?= 2
SCENES  := bench_small bench hard

.PHONY: setup demo run test bench sample batch validate evaluate history clean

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

test: setup
	$(PY) -m pytest -q tests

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
