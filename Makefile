# The few commands people need; each is one line in the README.
PY ?= .venv/bin/python
TORCH ?= torch==2.13.0

.PHONY: install serve test lint typecheck bench bench-service gpu-check proto architecture deploy-check image image-gpu lock stack-test clean

# A fresh virtual environment with the CPU build of torch (pinned for development and CI) and every
# extra. A GPU host installs its CUDA build of torch first and runs `make install TORCH=torch`.
.venv/.installed: pyproject.toml
	python3 -m venv .venv
	.venv/bin/pip install -q --upgrade pip
	.venv/bin/pip install -q "$(TORCH)" -e '.[dev]'
	touch $@

install: .venv/.installed  ## set up (idempotent)

serve: .venv/.installed  ## run the service on its default configuration (shipped weights, CPU, :8080 HTTP, :50051 gRPC)
	$(PY) -m service

test: .venv/.installed  ## the whole test suite, as CI runs it
	OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -q

lint: .venv/.installed  ## ruff, the committed gRPC stubs against proto/, the import contracts, the architecture picture
	$(PY) -m ruff check model service cfnet_geometry tests bench deploy tools
	$(PY) -m service.proto_gen --check
	$(dir $(PY))lint-imports
	$(PY) tools/import_graph.py --check

typecheck: .venv/.installed
	$(PY) -m mypy model service cfnet_geometry

proto: .venv/.installed  ## regenerate the committed gRPC stubs (service/wire/pb/) from proto/; commit them
	$(PY) -m service.proto_gen

architecture: .venv/.installed  ## redraw docs/ARCHITECTURE.md's import graph from the code
	$(PY) tools/import_graph.py

bench: .venv/.installed  ## forward-pass timing table of the README (CPU, 2 threads)
	$(PY) bench/bench_model.py

bench-service: .venv/.installed  ## service overhead and throughput table of the README
	$(PY) bench/bench_service.py

GPU_CHECK_DEVICE ?= cuda
gpu-check:  ## the GPU check into one results file (docs/gpu.md); GPU_CHECK_DEVICE=cpu dry-runs it
	bash bench/gpu_check.sh --device $(GPU_CHECK_DEVICE)

deploy-check: .venv/.installed  ## compose, hadolint, promtool, nginx -t, Grafana JSON
	bash deploy/ci_checks.sh

# Images (docs/deploy.md §2). Offline sites and machines without a registry (like CI's):
#   make image BASE_IMAGE=cfnet-base:bookworm WHEELS=/opt/wheels EXTRA_CA="/usr/local/share/ca-certificates/*.crt"
# after deploy/airgap/base-image.sh. PIP_INDEX_URL / PIP_NO_INDEX=1 reach pip as well.
IMAGE ?= cfnet-service
BASE_IMAGE ?= debian:bookworm-slim
IMAGE_ENV = BASE_IMAGE="$(BASE_IMAGE)" WHEELS="$(WHEELS)" EXTRA_CA="$(EXTRA_CA)" PIP_INDEX_URL="$(PIP_INDEX_URL)" \
	PIP_EXTRA_INDEX_URL="$(PIP_EXTRA_INDEX_URL)" PIP_NO_INDEX="$(PIP_NO_INDEX)" DOCKER_BUILD_ARGS="$(DOCKER_BUILD_ARGS)"

image:  ## the CPU image cfnet-service:cpu (torch 2.13.0+cpu from docker/requirements/cpu.lock)
	$(IMAGE_ENV) bash docker/build.sh cpu $(IMAGE):cpu

image-gpu:  ## the GPU image cfnet-service:gpu (PyPI's CUDA torch from docker/requirements/gpu.lock)
	$(IMAGE_ENV) bash docker/build.sh gpu $(IMAGE):gpu

lock: .venv/.installed  ## regenerate docker/requirements/*.lock from pyproject.toml (uv, with hashes)
	$(PY) -m pip install -q "uv==0.13.15"
	bash docker/requirements/lock.sh

stack-test: .venv/.installed  ## the compose stack end to end (needs a Docker engine and the CPU image)
	CFNET_STACK_TEST=1 OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -q -s -p no:cacheprovider tests/stack

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache *.egg-info
