# ctbot: two commands on a fresh Debian 12 machine (as root, or with sudo rights):
#   make demo   set everything up, then run the demo on embedded defaults
#   make test   set everything up, then run the whole test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
APT_PACKAGES := python3-venv python3-dev dcmtk dicom3tools chromium chromium-driver g++ libopenigtlink-dev openssl
STAMP := $(VENV)/.ctbot-setup

.PHONY: setup demo test bench clean apt

setup: $(STAMP)

apt:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory apt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@echo "compiling ctbot's inner loops (numba, once: they are cached beside the source)"
	$(BIN)/python -c "from ctbot import _compiled; _compiled.warm_up()"
	touch $(STAMP)

demo: setup
	$(BIN)/ctbot demo --headless
	@if [ -t 0 ] && [ -z "$$CI" ]; then \
	  echo "Now serving a fresh simulated case for the GUI (Ctrl+C to stop):"; $(BIN)/ctbot demo; fi

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info .pytest_cache
