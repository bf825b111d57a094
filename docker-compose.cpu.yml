# CPU-only host: the CPU build of torch on a Debian base, no GPU reservation.
#   docker compose -f docker-compose.yml -f docker-compose.cpu.yml up -d
# Each worker uses the cores the container may use (CFNET_WORKER_THREADS to pin a number);
# a CPU forward pass at full resolution takes seconds: tune CFNetLatencyHigh
# (deploy/prometheus/rules/cfnet.rules.yml) and the robots' deadlines to it.
services:
  cfnet:
    image: ${CFNET_IMAGE:-cfnet-service:cpu}
    build:
      args:
        BASE_IMAGE: ${CFNET_BASE_IMAGE:-debian:bookworm-slim}
        TORCH_INDEX_URL: ${CFNET_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
        DEVICES: cpu
    environment:
      CFNET_DEVICES: cpu
    deploy:
      resources:
        reservations:
          devices: !reset []
