# tagslam: `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo test lint format wheel-check bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	$(PY) -m pip install --quiet --no-deps 'apriltags2-ethz==0.9.5'  # see pyproject.toml
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tagslam demo

test: $(STAMP)
	$(PY) -m pytest -q

# the style gate: lint, formatting and types, at zero findings
lint: $(STAMP)
	$(VENV)/bin/ruff check tagslam tests benchmarks
	$(VENV)/bin/ruff format --check tagslam tests benchmarks
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff check --fix tagslam tests benchmarks
	$(VENV)/bin/ruff format tagslam tests benchmarks

# the wheel, installed into a fresh venv, used from a folder outside the checkout
wheel-check: $(STAMP)
	PYTHON=$(PY) .ci/wheel-check

bench: $(STAMP)
	$(PY) benchmarks/run.py --suite standard

clean:
	rm -rf $(VENV) runs build *.egg-info
