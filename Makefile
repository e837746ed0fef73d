# The two commands of the README. Each builds .venv from nothing when it is missing or stale.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test lint clean-venv

$(VENV)/.stamp-base: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.stamp-full: pyproject.toml $(VENV)/.stamp-base
	$(PY) -m pip install -q -e '.[train,dev,ros2,view,slam]'
	touch $@

demo: $(VENV)/.stamp-base
	$(PY) -m pipeline.demo

lint: $(VENV)/.stamp-full
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

test: lint
	$(VENV)/bin/pytest -q

clean-venv:
	rm -rf $(VENV)
