# `make demo` and `make test` each set themselves up from nothing (see scripts/setup.sh).
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.rephoto-installed

.PHONY: setup test lint demo bench clean serve serve-fleet

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $@

# Two at a time (pytest-xdist); then the tests that fly or time on the wall clock and mostly wait, two at a time;
# then the wall-clock tests that keep a core busy, one at a time (tests/conftest.py). The three share one cache
# (generated textures, KADFP's ONNX exports) of this run's own, removed at the end.
PYTEST := $(BIN)/pytest -q -p no:cacheprovider
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	cache=$$(mktemp -d -t rephoto-test-cache-XXXXXX) && trap 'rm -rf "$$cache"' EXIT && \
	export REPHOTO_CACHE_DIR=$$cache && \
	$(PYTEST) -n 2 --dist worksteal --durations=15 -m "not realtime" && \
	$(PYTEST) -n 2 --dist worksteal --durations=10 -m "realtime and not alone" && \
	$(PYTEST) --durations=15 -m alone

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

demo: $(STAMP)
	$(BIN)/rephoto demo --out reports/demo

# A local Prefect server (SQLite under data/prefect), the deployments of prefect.yaml and a process worker.
# Ctrl-C, SIGTERM or SIGHUP (to make's process group) stops the worker and the server (flows/serve.py).
PREFECT_PORT ?= 4200
PREFECT_HOME_DIR ?= $(CURDIR)/data/prefect
serve: $(STAMP)
	PREFECT_HOME=$(PREFECT_HOME_DIR) PREFECT_API_URL=http://127.0.0.1:$(PREFECT_PORT)/api \
	PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1 REPHOTO_REPO=$(CURDIR) \
	exec $(BIN)/python -m flows.serve

# A fleet (missions/fleet.yaml): PostgreSQL (Debian's, data under data/postgres), a Prefect server on it, a
# process work pool per dock with one worker (--limit 1), the recovery automations (flows/fleet.py).
FLEET ?= missions/fleet.yaml
FLEET_PORT ?= 4210
serve-fleet: $(STAMP)
	PREFECT_HOME=$(CURDIR)/data/prefect-fleet PREFECT_API_URL=http://127.0.0.1:$(FLEET_PORT)/api \
	PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1 REPHOTO_REPO=$(CURDIR) \
	exec $(BIN)/python -m flows.fleet $(FLEET)

bench: $(STAMP)
	$(BIN)/rephoto bench render --out reports/bench

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
