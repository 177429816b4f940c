# Every target creates what it needs: a fresh clone needs only python3 (and node/npm for the
# 32-bit MicroPython tests).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TOOLS  := .tools
WASM_MP := $(TOOLS)/node_modules/@micropython/micropython-webassembly-pyscript/micropython.mjs
# One folder per port: the rp2 and esp32 stubs define the same modules (tools/typecheck.py).
STUBS  := $(TOOLS)/stubs-rp2/.installed $(TOOLS)/stubs-esp32/.installed
PLANT  ?= bench

.PHONY: setup test lint bench demo clean chromium

setup: $(STAMP) $(WASM_MP) $(STUBS) chromium

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -qq --upgrade pip
	$(BIN)/pip install -qq -e '.[dev]'
	touch $@

# The 32-bit MicroPython (WebAssembly port) runs under the machine's Node.js.
# Without node/npm the 32-bit tests skip with a message (they fail instead when CI=true).
$(WASM_MP):
	@if command -v npm >/dev/null 2>&1; then \
	  mkdir -p $(TOOLS) && npm install --silent --no-audit --no-fund --prefix $(TOOLS) \
	    @micropython/micropython-webassembly-pyscript@1.27.0; \
	else echo "npm not found: the 32-bit MicroPython tests will be skipped"; fi

# The dashboard's browser test (tests/board/test_dashboard.py) drives the system's Chromium through
# Playwright (the dev extra). Installed from Debian's packages when missing and running as root;
# otherwise that test skips with a message.
chromium:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null; \
	else echo "chromium not found (and not root): the dashboard's browser test will be skipped"; fi

$(TOOLS)/stubs-%/.installed: | $(STAMP)
	rm -rf $(TOOLS)/stubs-$*
	$(BIN)/pip install -qq --target $(TOOLS)/stubs-$* 'micropython-$*-stubs>=1.24'
	touch $@

# ruff and the type check both run; non-zero if either failed.
lint: $(STAMP) $(STUBS)
	@status=0; \
	$(BIN)/ruff check firmware host hil_sim tests bench tools || status=1; \
	$(BIN)/python -m tools.typecheck || status=1; \
	exit $$status

# Lint and pytest both run, so one pass reports every problem; non-zero if either failed.
# pytest in TEST_WORKERS processes (pytest-xdist; auto: one per CPU, 0: this process only).
# loadfile keeps each file in one worker: a module's emulator session or browser starts once,
# each firmware module runs once per MicroPython. docs/testing.md has why and the timings.
TEST_WORKERS ?= auto
XDIST := -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15
test: setup
	@status=0; \
	$(MAKE) --no-print-directory lint || status=1; \
	$(BIN)/python -m pytest -q $(XDIST) || status=1; \
	exit $$status

bench: setup
	$(BIN)/python -m bench

demo: setup
	@if [ ! -f host/demo.py ]; then \
	  echo "make demo: not built yet: host/demo.py (capture, identify, tune and push against"; \
	  echo "the emulator) has not landed. \`make test\` runs everything that exists."; \
	  exit 1; fi
	$(BIN)/python -m host.demo --plant $(PLANT)

clean:
	rm -rf $(VENV) $(TOOLS) out .pytest_cache .mypy_cache .ruff_cache
