# The two commands of the README. Both set up .venv first (scripts/setup.sh).
.PHONY: test test-all demo setup lint bench

VENV_BIN := .venv/bin

setup:
	@bash scripts/setup.sh

test:
	@bash scripts/setup.sh --browser
	$(VENV_BIN)/python -m pytest -m "not slow" -q

# Everything, slow tests included (the paper-preset forward pass, the longer learning checks).
test-all:
	@bash scripts/setup.sh --browser
	$(VENV_BIN)/python -m pytest -q

demo:
	@bash scripts/setup.sh
	$(VENV_BIN)/i2ploc demo

lint: setup
	$(VENV_BIN)/ruff check models orchestrator tests benchmarks

bench: setup
	$(VENV_BIN)/python benchmarks/bench_models.py
