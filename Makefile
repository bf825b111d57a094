# The few commands people need; each is one line in the README.
PY ?= .venv/bin/python
TORCH ?= torch==2.13.0

.PHONY: install serve test lint typecheck bench bench-service proto deploy-check clean

# A fresh virtual environment with the CPU build of torch (pinned for development and CI) and every
# extra. A GPU host installs its CUDA build of torch first and runs `make install TORCH=torch`.
.venv/.installed: pyproject.toml
	python3 -m venv .venv
	.venv/bin/pip install -q --upgrade pip
	.venv/bin/pip install -q "$(TORCH)" -e '.[dev]'
	$(PY) -m service.proto_gen
	touch $@

install: .venv/.installed  ## set up (idempotent)

serve: .venv/.installed  ## run the service on its default configuration (shipped weights, CPU, :8080 HTTP, :50051 gRPC)
	$(PY) -m service

test: .venv/.installed  ## the whole test suite, as CI runs it
	OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -q

lint: .venv/.installed
	$(PY) -m ruff check model service tests bench deploy

typecheck: .venv/.installed
	$(PY) -m mypy model service

proto: .venv/.installed  ## regenerate the gRPC stubs from proto/
	$(PY) -m service.proto_gen

bench: .venv/.installed  ## forward-pass timing table of the README (CPU, 2 threads)
	$(PY) bench/bench_model.py

bench-service: .venv/.installed  ## service overhead and throughput table of the README
	$(PY) bench/bench_service.py

deploy-check: .venv/.installed  ## compose, hadolint, promtool, nginx -t, Grafana JSON
	bash deploy/ci_checks.sh

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache *.egg-info
