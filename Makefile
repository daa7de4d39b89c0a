# The two quick-start commands: `make demo` (the main job, on simulated hardware) and `make test`.
# Both create ./.venv on first use and reinstall when pyproject.toml changes.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip==26.3
	$(BIN)/python -m pip install --quiet torch==2.13.0  # first and explicitly: the CPU wheel, not a CUDA build
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/polyumi daemon run --sim --data-dir data/demo --demo --port 0

lint: $(VENV)/.installed
	$(BIN)/ruff check .
	rm -rf build/typecheck && mkdir -p build/typecheck/polyumi
	ln -s $(CURDIR)/polyumi/*.py build/typecheck/polyumi/
	for d in firmware daemon host learning hardware; do ln -s $(CURDIR)/$$d build/typecheck/polyumi/$$d; done
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) build data/demo .pytest_cache .mypy_cache .ruff_cache .hypothesis
