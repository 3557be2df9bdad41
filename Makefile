# APE Tuner: `make demo` runs the main job, `make test` the whole suite. Both set up .venv first.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp-install
PYTHON ?= python3

.PHONY: demo test lint bench sysdeps sysdeps-browser clean

# Reinstall when pyproject.toml changes (a stale venv is rebuilt in place).
$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python >= 3.11"; exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "error: Python >= 3.11 is required"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# System libraries: open3d needs libusb; browser tests need Debian's chromium.
sysdeps:
	@bash .ci/sysdeps.sh libusb

sysdeps-browser:
	@bash .ci/sysdeps.sh chromium

demo: sysdeps $(STAMP)
	$(VENV)/bin/apetune demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: sysdeps sysdeps-browser $(STAMP) lint
	$(VENV)/bin/pytest -q

bench: sysdeps $(STAMP)
	$(PY) benchmarks/bench_study.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache test-artifacts out
