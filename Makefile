# lightdome — one entry point for setting up, running, testing and benchmarking.
#   make up     set everything up and run the whole system on the simulated dome (dashboard included)
#   make test   set everything up and run the whole test suite (what CI runs)
#   make bench  run the benchmarks and print their figures

SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
PYTHON ?= python3
# Debian packages: libusb for Open3D, EGL/GL + Mesa for headless pyrender, chromium for browser tests,
# redis-server for the test suite and for `lightdome up --redis`, libllvm19 for Mitsuba's llvm_ad_rgb variant
# (the second truth renderer, lightdome.sim.mitsuba_truth).
SYSTEM_PACKAGES := libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgomp1 chromium redis-server libllvm19
export PYOPENGL_PLATFORM ?= egl

.PHONY: up test bench setup system-deps venv lint schemas check-schemas clean

system-deps:
	@missing=""; for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO=sudo; \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $$missing; \
	fi

# deploy/constraints.txt pins every package to the versions installed when the latest figures in docs/ were
# measured (unpinned, two machines gave the same commands' paper-72 can 32.7 and 31.9 dB object PSNR);
# after an upgrade regenerate it with `$(PIP) freeze --exclude-editable > deploy/constraints.txt` and measure
# again
$(VENV)/.installed: pyproject.toml deploy/constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[test]' -c deploy/constraints.txt
	@touch $@

venv: $(VENV)/.installed

setup: system-deps venv

up: setup
	$(VENV)/bin/lightdome up

lint: venv
	$(VENV)/bin/ruff check services tests bench
	$(VENV)/bin/lint-imports
	$(VENV)/bin/lightdome schemas --check

schemas: venv
	$(VENV)/bin/lightdome schemas

# one OpenBLAS thread, as `lightdome worker` runs: on two cores OpenBLAS's threads made a 20×588 SVD
# 5× slower, and the in-process pipeline and render tests are made of such small products
test: setup lint
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/pytest

bench: setup
	@for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache test-artifacts
