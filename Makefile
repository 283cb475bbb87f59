# hiball-graph: two commands do everything on a fresh machine (as root):
#   make demo   set up, then calibrate and validate the dataset shipped in datasets/
#   make test   set up, then run the default (fast) test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
APT_PACKAGES := libusb-1.0-0 libudev1 libegl1 libgl1 libx11-6 libidn2-0 libgomp1
DEMO_OUT ?= out/demo

.PHONY: setup demo live test test-slow bench lint format clean

$(VENV)/.installed: pyproject.toml constraints.txt
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	bash tools/demo.sh $(DEMO_OUT)

# live, in one command: calibrate datasets/demo (or reuse make demo's map), then track a simulated
# rig under that same world on that map for LIVE_SECONDS; a status line a second, every pose as
# OSC on 127.0.0.1:9000 (watch it with: .venv/bin/python tools/pose_listener.py);
# LIVE_ARGS=--spawn adds the rerun viewer
LIVE_SECONDS ?= 20
LIVE_ARGS ?=
live: setup
	bash tools/live.sh $(LIVE_SECONDS) $(LIVE_ARGS)

test: setup
	$(PY) -m pytest -m "not slow" -q

test-slow: setup
	$(PY) -m pytest -m slow -q

bench: setup
	$(PY) tools/bench_simulate.py

lint: setup
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

format: setup
	$(VENV)/bin/ruff format . && $(VENV)/bin/ruff check --fix .

clean:
	rm -rf out build *.egg-info
