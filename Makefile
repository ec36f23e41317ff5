# The two commands a newcomer needs: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
OUT ?= results

.PHONY: demo test check lint install clean

# The runtime: what `make demo` needs, nothing more.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e .
	touch $(STAMP)

# The test tools on top (the `test` extra), and SUMO (the `sumo` extra): `make test` runs
# a small co-simulation.
$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,sumo]'
	touch $(TEST_STAMP)

install: $(TEST_STAMP)

demo: $(STAMP)
	$(VENV)/bin/ccc demo --out $(OUT) --overwrite

lint: $(TEST_STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

test: lint
	$(PY) -m pytest -q

# The fast lane: lint and the tests not marked slow, on every core, a verdict in about a
# minute (`make test` runs everything, one test at a time, as CI does).
check: lint
	$(PY) -m pytest -q -m "not slow" -x -n auto

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache
