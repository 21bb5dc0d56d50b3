# Fresh machine: `make demo` runs the main job, `make test` runs the test suite. Each sets up .venv itself.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test setup clean browser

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

# The live web view is tested in headless Chromium (Debian's package), installed here when missing and apt-get
# can (root); otherwise those tests fail saying what to install.
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) || \
	    echo "make test: no chromium (Debian: apt-get install chromium): the web view tests will fail"; }

test: setup browser
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) demo_out .pytest_cache
