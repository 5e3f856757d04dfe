# The two commands of the README: `make demo` and `make test`. Both set everything up first.
VENV ?= .venv
PYTEST_ARGS ?=

.PHONY: setup demo test test-slow lint bench clean

setup:
	./scripts/setup.sh

demo: setup
	$(VENV)/bin/ubp2 demo

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

test-slow: setup
	$(VENV)/bin/python -m pytest -m slow $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

bench: setup
	$(VENV)/bin/python benchmarks/bench_env_render.py --write-docs

clean:
	rm -rf data/samples .pytest_cache
