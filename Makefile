# One entry point for set-up, demo, tests and benchmarks.
# `make demo` and `make test` work on a fresh machine (Python, pip, gcc, make).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
EXTRAS ?= test,oak,train

.PHONY: venv demo test test-fast bench clean c

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

venv: $(BIN)/python
	$(BIN)/pip install -q -e ".[$(EXTRAS)]"

c:
	@if [ -f firmware_bridge/c/Makefile ]; then $(MAKE) -C firmware_bridge/c; fi

demo: EXTRAS = oak
demo: venv c
	$(BIN)/python -m edge.demo

test: venv c
	DEPTHAI_PROTOCOL=usb DEPTHAI_TELEMETRY=0 $(BIN)/python -m pytest -q tests

test-fast: venv c
	DEPTHAI_PROTOCOL=usb DEPTHAI_TELEMETRY=0 $(BIN)/python -m pytest -q -m "not slow" tests

bench: venv
	$(BIN)/rcvpose-edge bench voting

clean:
	rm -rf $(VENV) build *.egg-info
