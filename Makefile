# The few commands people need; each is one line in the README.
PY ?= .venv/bin/python
TORCH ?= torch==2.13.0

.PHONY: install test lint typecheck bench serve proto clean

install:  ## fresh virtual environment with the CPU build of torch and every extra
	python3 -m venv .venv && .venv/bin/pip install -q --upgrade pip && .venv/bin/pip install -q "$(TORCH)" -e '.[dev]'

test:  ## the whole test suite, as CI runs it
	OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -q

lint:
	$(PY) -m ruff check model service tests bench

typecheck:
	$(PY) -m mypy model service

bench:  ## forward-pass timing table of the README (CPU, 2 threads)
	$(PY) bench/bench_model.py

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache *.egg-info
