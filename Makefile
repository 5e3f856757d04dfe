# The two commands of the README: `make demo` and `make test`. Both set everything up first.
VENV ?= .venv
PYTEST_ARGS ?=
# One pytest-xdist worker per core, at most 4; worksteal moves queued tests to an idle worker, so
# the few long end-to-end tests do not leave one core waiting. PYTEST_WORKERS= runs in one process.
PYTEST_WORKERS ?= -n auto --maxprocesses 4 --dist worksteal

.PHONY: setup setup-test demo test test-slow lint bench clean

setup:
	./scripts/setup.sh

setup-test:
	./scripts/setup.sh --test

demo: setup
	$(VENV)/bin/ubp2 demo

# UBP2_REQUIRE_POSTGRES / _CHROMIUM / _RAY: fail, not skip, when the server, the browser or Ray
# is missing, so CI proves the PostgreSQL URL, the pages and the Ray executor.
test: setup-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	UBP2_REQUIRE_POSTGRES=1 UBP2_REQUIRE_CHROMIUM=1 UBP2_REQUIRE_RAY=1 $(VENV)/bin/python -m pytest \
		$(PYTEST_WORKERS) $(PYTEST_ARGS)

test-slow: setup-test
	$(VENV)/bin/python -m pytest -m slow $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

bench: setup
	$(VENV)/bin/python benchmarks/bench_env_render.py --write-docs

clean:
	rm -rf data/samples .pytest_cache
