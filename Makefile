# `make demo` and `make test` each set themselves up from nothing (see scripts/setup.sh).
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.rephoto-installed

.PHONY: setup test lint demo bench clean serve

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $@

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

demo: $(STAMP)
	$(BIN)/rephoto demo --out reports/demo

# A local Prefect server (SQLite under data/prefect), the deployments of prefect.yaml and a process worker.
PREFECT_PORT ?= 4200
serve: $(STAMP)
	PREFECT_HOME=$(CURDIR)/data/prefect PREFECT_API_URL=http://127.0.0.1:$(PREFECT_PORT)/api \
	PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1 REPHOTO_REPO=$(CURDIR) \
	$(BIN)/python -m flows.serve

bench: $(STAMP)
	$(BIN)/rephoto bench render --out reports/bench

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
