# The two commands of the README: `make main` (the thesis scenario, end to end) and
# `make test` (the test suite). Each creates .venv and installs the pinned project first.
PY ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup main test test-fast bench

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

main: $(STAMP)
	$(VENV)/bin/ncs reproduce ch2

test: $(STAMP)
	$(VENV)/bin/python -m pytest

test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -m 'not slow'

bench: $(STAMP)
	$(VENV)/bin/ncs bench
