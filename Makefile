# Fresh machine: `make demo` runs the main job, `make test` runs the test suite. Each sets up .venv itself.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test setup clean

# The demo needs the runtime only (numpy, onnxruntime, pyserial, tqdm) and matplotlib for its GIF; the tests
# also need the training side (torch, onnx) and the test tools.
$(BIN)/.installed-runtime: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[viz]'
	touch $@

$(BIN)/.installed: pyproject.toml $(BIN)/.installed-runtime
	$(BIN)/pip install -q -e '.[dev,train]'
	touch $@

setup: $(BIN)/.installed

demo: $(BIN)/.installed-runtime
	$(BIN)/udp-edge demo --out demo_out

test: setup
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) demo_out .pytest_cache
