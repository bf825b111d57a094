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
        LOCK: docker/requirements/cpu.lock
        DEVICES: cpu
    environment:
      CFNET_DEVICES: cpu
    deploy:
      resources:
        reservations:
          devices: !reset []
