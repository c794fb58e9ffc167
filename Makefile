PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SUMO_STAMP := $(VENV)/.sumo

.PHONY: train test bench reproduce lint format clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,tensorboard]'
	touch $(STAMP)

train: $(STAMP)
	$(PY) -m jaxplatoon train $(ARGS)

reproduce: $(STAMP)
	$(PY) -m jaxplatoon reproduce $(ARGS)

# The tests and the benchmark of jaxplatoon.sumo run SUMO itself: the sumo extra (about 1 GB)
$(SUMO_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[sumo]'
	touch $(SUMO_STAMP)

test: $(STAMP) $(SUMO_STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup -q --durations=15 --doctest-modules jaxplatoon tests

bench: $(STAMP) $(SUMO_STAMP)
	$(PY) benchmarks/env_throughput.py
	@for b in qp_throughput train_throughput memory compile_profile compile_phases sumo_bridge platoon_scale cooperation; do \
	  if [ -f benchmarks/$$b.py ]; then $(PY) benchmarks/$$b.py || exit 1; fi; done
	$(PY) benchmarks/report.py

lint: $(STAMP)
	$(PY) -m ruff check jaxplatoon tests benchmarks
	$(PY) -m ruff format --check jaxplatoon tests benchmarks

format: $(STAMP)
	$(PY) -m ruff format jaxplatoon tests benchmarks
	$(PY) -m ruff check --fix jaxplatoon tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
