# Front end: every target sets up first (idempotent, seconds when nothing changed).
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(BIN)/morphcomp demo

test: setup
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/python -m pytest -n auto --dist loadfile

lint: setup
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/ruff format --check src tests benchmarks scripts

clean:
	rm -rf $(VENV) .cache
