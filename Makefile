# Each target sets up the virtual environment in .venv on first use, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test lint demo demo-inprocess bench clean-cache clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[sim,demo,test]'
	touch $(STAMP)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

test: lint
	$(PY) -m pytest -q

# The main job: sitl-shim + backstop run + a MAVSDK planner, as processes over loopback.
# DEMO_WORLD=cave-small: a short cave exploration by the frontier explorer process instead.
DEMO_WORLD ?= demo

demo: $(STAMP)
	$(PY) -m sitl_shim.harness.demo --out demo_out --world $(DEMO_WORLD)

# The same filter in one process on a simulated clock (no sockets), the prediction model as plant.
demo-inprocess: $(STAMP)
	$(VENV)/bin/backstop demo --out demo_out/inprocess

# Benchmarks print JSON (one object per line) and keep a copy in bench/out/; pinned to one core
# where taskset exists, since the targets are one-core figures.
PIN := $(shell command -v taskset >/dev/null 2>&1 && echo "taskset -c 0")

bench: $(STAMP)
	mkdir -p bench/out
	$(PIN) $(VENV)/bin/backstop bench filter --json | tee bench/out/filter.json
	$(PIN) $(VENV)/bin/sitl-shim bench --json | tee bench/out/shim.json
	$(PY) -m sitl_shim.harness.bench_latency --json --seconds 60 --rates 50,250 | tee bench/out/latency.json
	# the same with the daemon's default model preset (px4-v1.16: T = 6 s)
	$(PY) -m sitl_shim.harness.bench_latency --json --seconds 60 --rates 50,250 \
		--daemon-set 'filter.model_preset="px4-v1.16"' | tee bench/out/latency_default.json
	# a million fuzzed MAVLink frames at each endpoint of a running daemon, then a flight
	$(PY) -m sitl_shim.harness.fuzz_mavlink --json --frames 1000000 | tee bench/out/fuzz.json

# numba keys a cached kernel on its own source file only: after editing a kernel that others
# inline (e.g. _model_kernels.py, _index_kernels.py), drop the caches so callers recompile.
clean-cache:
	find companion sitl_shim -name '*.nbi' -delete -o -name '*.nbc' -delete

clean: clean-cache
	rm -rf $(VENV) bench/out demo_out
