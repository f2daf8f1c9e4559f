# Set-up and the two documented entry points: `make demo` and `make test`.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin

.PHONY: setup demo test test-slow bench llvm browser clean

setup: llvm $(VENV)/.installed

# Dr.Jit's LLVM backend needs libLLVM >= 17 (Debian 12 ships 15, which aborts).
llvm:
	@if ldconfig -p | grep -Eq 'libLLVM(-1[7-9]|-[2-9][0-9]|\.so\.(1[7-9]|[2-9][0-9]))'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing libllvm19 for Dr.Jit's LLVM backend"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null; \
	else echo "Dr.Jit needs libLLVM >= 17: run 'sudo apt-get install libllvm19' (or your system's equivalent)"; exit 1; fi

# The report's browser tests use headless Chromium (Debian's chromium package); without it they skip.
browser:
	@if command -v chromium >/dev/null || command -v chromium-browser >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing chromium for the report's browser tests"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	else echo "note: no chromium found; the report's browser tests will skip (apt-get install chromium)"; fi

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $@

demo: setup
	$(BIN)/sdfrender doctor
	$(BIN)/sdfrender demo --out out/demo

# two test processes, each module's tests in one of them (its module fixtures built once): 1.31x one process
# on 2 cores (README)
test: setup browser
	$(BIN)/python -m pytest -n 2 --dist loadfile

test-slow: setup
	$(BIN)/python -m pytest -m slow

bench: setup
	$(BIN)/python bench/prepare.py
	$(BIN)/python bench/train.py

clean:
	rm -rf $(VENV) out
