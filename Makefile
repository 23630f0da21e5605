# `make demo` and `make test` each set themselves up from nothing (see scripts/setup.sh).
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.rephoto-installed

.PHONY: setup test lint demo bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $@

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

demo: $(STAMP)
	$(BIN)/rephoto demo --out reports/demo

bench: $(STAMP)
	$(BIN)/rephoto bench render --out reports/bench

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
