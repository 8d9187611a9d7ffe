# `make run` and `make test` install whatever is missing first (scripts/setup.sh).
VENV ?= .venv
ARGS ?=

.PHONY: setup run test quick bench

setup:
	VENV=$(VENV) scripts/setup.sh

run: setup
	$(VENV)/bin/luigi --module workflow FullPipeline --local-scheduler $(ARGS)

test:
	VENV=$(VENV) WITH_BROWSER=1 scripts/setup.sh
	$(VENV)/bin/python -m pytest -q $(ARGS)

quick: setup
	$(VENV)/bin/python -m pytest -q -m "not slow" $(ARGS)

bench: setup
	$(VENV)/bin/python bench/bench_label_transfer.py
