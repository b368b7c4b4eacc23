# Quick start: `make demo` (set up + fly the default configuration), `make test` (set up, with
# Debian's Chromium for the browser test, + all tests).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

BROWSER_STAMP := $(VENV)/.browser
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test lint setup browser clean

setup: $(STAMP)

# Debian's Chromium, for `mars view --png` and the test that renders a recording in it
browser: $(BROWSER_STAMP)

$(BROWSER_STAMP): $(STAMP)
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium (headless view of recordings)"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  $(SUDO) apt-get install -y -q chromium >/dev/null 2>&1 || { \
	    $(SUDO) apt-get update -q >/dev/null && $(SUDO) apt-get install -y -q chromium >/dev/null; }; }
	@touch $@

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is required (set PYTHON=...)")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	@# pip compiles what it installs one file at a time; compileall does it on every core
	$(BIN)/python -m pip install --quiet --no-compile -e '.[dev]'
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib >/dev/null
	@touch $(STAMP)

# The project's modules compiled to bytecode (a no-op when up to date): where the environment
# sets PYTHONDONTWRITEBYTECODE, every process of a flight would otherwise compile them again at
# start (the leader about 0.5 s of CPU)
PACKAGES := flightstack leader follower sim_bridge mocap tests
BYTECODE = $(BIN)/python -m compileall -q $(PACKAGES) >/dev/null

demo: $(STAMP)
	@$(BYTECODE)
	$(BIN)/mars fly

lint: $(STAMP)
	$(BIN)/ruff check .

# The tests that judge nothing on the wall clock two at a time (one file per worker, so that a
# module's shared flight is flown once), then the real-time ones alone; both halves always run.
test: $(STAMP) $(BROWSER_STAMP)
	$(BIN)/ruff check .
	@$(BYTECODE)
	@status=0; \
	$(BIN)/python -m pytest -q -m concurrent -n 2 --dist loadfile || status=1; \
	$(BIN)/python -m pytest -q -m "not concurrent" || status=1; \
	exit $$status

clean:
	rm -rf $(VENV) build *.egg-info
