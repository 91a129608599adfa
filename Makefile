# The two commands of the README: `make demo` and `make test`. Both install .venv from the committed lock
# (uv.lock) first: a fresh machine gets exactly the versions the suite passed with, and a stale .venv (a lock
# that changed since, or packages changed by hand) is brought back to the lock before anything runs.
#
#   make lock          after editing dependencies in pyproject.toml: re-resolve, keep every other version
#   make lock-upgrade  move every package to the newest release the ranges allow (then run make test)
PYTHON ?= python3
UV_VERSION := 0.13.15
VENV := .venv
BIN := $(VENV)/bin
UV := $(BIN)/uv
DEMO_OUT ?= runs/demo-$(shell date +%Y%m%d-%H%M%S)
# Never download interpreters; install into this checkout's .venv only.
export UV_PYTHON_DOWNLOADS := never
export UV_PROJECT_ENVIRONMENT := $(VENV)
# The dev group holds uv itself, so the sync keeps the bootstrapped uv. --compile-bytecode writes every package's
# bytecode at install (in parallel): where Python may not write it itself (PYTHONDONTWRITEBYTECODE, as in many
# containers and CI images, or a read-only install) each fresh process otherwise compiles the sources of jax,
# numba, scipy and the rest again (import of peeropt, jax, numba and scipy.linalg: 5.3 s against 2.6-2.8 s).
SYNC := $(UV) sync --locked --extra test --quiet --compile-bytecode

.PHONY: demo test lint figures sync lock lock-upgrade clean-venv

# Bootstrap: a venv of the system Python with the pinned uv from the registry.
$(UV):
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)

sync: $(UV)
	$(SYNC)

demo: sync
	$(BIN)/peeropt demo --out $(DEMO_OUT)

test: sync
	$(BIN)/python -m ruff check peeropt tests experiments benchmarks
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

lint: sync
	$(BIN)/python -m ruff check peeropt tests experiments benchmarks

figures: sync
	$(BIN)/peeropt figures

lock: $(UV)
	$(UV) lock

lock-upgrade: $(UV)
	$(UV) lock --upgrade

clean-venv:
	rm -rf $(VENV)
