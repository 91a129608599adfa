# The two commands of the README: `make demo` and `make test`. Each sets up .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= runs/demo-$(shell date +%Y%m%d-%H%M%S)

.PHONY: demo test lint figures clean-venv

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/peeropt demo --out $(DEMO_OUT)

test: $(STAMP)
	$(BIN)/python -m ruff check peeropt tests experiments benchmarks
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

figures: $(STAMP)
	$(BIN)/peeropt figures

clean-venv:
	rm -rf $(VENV)
