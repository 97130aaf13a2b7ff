# coopmav quick start: `make demo` flies the main job on the bundled mock autopilot,
# `make test` runs the test suite. Both create .venv on first use and compile the
# planner's numba kernels ahead of time (again whenever the kernels' source changes),
# saying so as they go, so that no planning run waits silently for the compiler: into
# numba's cache and into an extension module (numba.pycc, gcc) that planning loads
# without importing numba (planner/aot.py).
PYTHON  ?= python3
VENV    := .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
KERNELS := $(VENV)/.kernels

.PHONY: demo test bench lint clean

$(STAMP): pyproject.toml
	@echo "setting up $(VENV): virtual environment, then coopmav and its dependencies (pip)"
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install -e '.[test,zenoh]'
	touch $(STAMP)

$(KERNELS): $(STAMP) planner/_search_kernels.py planner/kernels.py planner/aot.py
	@echo "compiling the planner kernels ahead of time (numba JIT cache and numba.pycc extension; first run only)..."
	$(PY) -m planner.jit
	touch $(KERNELS)

demo: $(KERNELS)
	$(PY) -m groundstation demo --out out/demo

# The suite in two runs: everything but the real-PX4 flights on $(TEST_WORKERS) workers
# (pytest-xdist; most tests wait on flights paced in real time), then the PX4 SITL flights
# alone, so that PX4's real-time simulator gets the CPU it needs. Whole files go to the
# workers in the order tests/conftest.py collects them (the longest first).
TEST_WORKERS ?= 2
test: $(KERNELS)
	$(PY) -m pytest -q -m "not px4" -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder
	$(PY) -m pytest -q -m px4

bench: $(KERNELS)
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
