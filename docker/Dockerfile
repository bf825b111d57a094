# syntax=docker/dockerfile:1
# The CFNet depth service image: GPU by default, CPU with build arguments (docker-compose.cpu.yml):
#
#   docker build -f docker/Dockerfile -t cfnet-service:gpu .
#   docker build -f docker/Dockerfile -t cfnet-service:cpu \
#       --build-arg BASE_IMAGE=debian:bookworm-slim \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu \
#       --build-arg DEVICES=cpu .
#
# BASE_IMAGE is any image with apt and a python3 >= 3.10 package (a site registry's mirror of
# either default works). The torch wheel brings its own CUDA libraries; the CUDA runtime base
# supplies the driver-facing environment (NVIDIA_* variables for the Container Toolkit).
# Configuration at run time is CFNET_ environment variables only; weights are mounted
# read-only at /weights (CFNET_CHECKPOINT=/weights/cfnet.ckpt by default).

ARG BASE_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04

# ---------------------------------------------------------------- base: python, nothing else
FROM ${BASE_IMAGE} AS base
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/*

# ---------------------------------------------------------------- build: venv, stubs
FROM base AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128
ARG TORCH_VERSION=2.13.0
ARG GRPCIO_TOOLS_VERSION=1.86.0
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model/ model/
COPY service/ service/
COPY proto/ proto/
# The service's dependencies (the project itself runs from /app, not from site-packages), then
# the gRPC stubs generated from proto/ by the service's own generator, with its stamp, so the
# image never regenerates them (and needs no grpcio-tools at run time). The dependencies'
# ranges are pyproject.toml's (the project has no lock file), hence DL3013.
# hadolint ignore=DL3013
RUN pip install ".[service]" \
    && pip uninstall -y cfnet-service \
    && pip install "grpcio-tools==${GRPCIO_TOOLS_VERSION}" \
    && find service/pb -name '*_pb2*.py*' -delete \
    && python -m service.proto_gen --force \
    && python -m service.proto_gen --check \
    && pip uninstall -y grpcio-tools \
    && python -m compileall -q /opt/venv /src/model /src/service

# ---------------------------------------------------------------- runtime
FROM base AS runtime
ARG DEVICES=cuda:0
RUN groupadd --system --gid 10001 cfnet \
    && useradd --system --uid 10001 --gid cfnet --home-dir /app --no-create-home --shell /usr/sbin/nologin cfnet \
    && mkdir -p /weights \
    && chown cfnet:cfnet /weights
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --from=build /src/model /app/model
COPY --from=build /src/service /app/service
COPY --from=build /src/proto /app/proto
COPY docker/healthcheck.py /usr/local/bin/cfnet-healthcheck
ENV PATH=/opt/venv/bin:$PATH \
    HOME=/tmp \
    OMP_WAIT_POLICY=PASSIVE \
    CFNET_HOST=0.0.0.0 \
    CFNET_HTTP_PORT=8080 \
    CFNET_GRPC_PORT=50051 \
    CFNET_CHECKPOINT=/weights/cfnet.ckpt \
    CFNET_DEVICES=${DEVICES} \
    CFNET_LOG_FORMAT=json
USER 10001:10001
EXPOSE 8080 50051
# /readyz: a worker is warm and the service is not draining. Loading and warming up a worker
# takes up to a minute on a GPU (longer on CPU): the start period covers it.
HEALTHCHECK --interval=10s --timeout=3s --start-period=300s --retries=3 \
    CMD ["python", "/usr/local/bin/cfnet-healthcheck"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["python", "-m", "service"]
