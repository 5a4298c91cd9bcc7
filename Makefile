# The two commands of the quick start: `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test lint bench install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

## Install, then start the whole system with its demo (Ctrl-C stops it).
run: $(STAMP)
	$(VENV)/bin/dacm up --demo

## Install, then lint and run the whole test suite.
test: $(STAMP)
	bash tests/ensure_postgres.sh
	bash tests/ensure_browser.sh
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -n 3 --dist loadfile

bench: $(STAMP)
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) var .pytest_cache
