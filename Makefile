# Fresh machine: `make demo` runs the main job, `make test` runs the test suite. Each sets up .venv itself.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test setup clean

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,train]'
	touch $@

setup: $(BIN)/.installed

demo: setup
	$(BIN)/udp-edge demo --out demo_out

test: setup
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) demo_out .pytest_cache
