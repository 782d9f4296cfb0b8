# The two set-up-and-go commands of impep: `make demo` and `make test`.
# Each creates the virtual environment on first use (the stamp records that it is done and is
# refreshed when pyproject.toml changes), then runs.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.impep-installed
DEMO_OUT ?= demo-output

.PHONY: demo test lint bench clean-venv

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/impep demo --out $(DEMO_OUT)

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/impep bench --quick

clean-venv:
	rm -rf $(VENV)
