# N replicas of the service behind the same nginx (and scraped by the same Prometheus):
#   CFNET_REPLICAS=3 docker compose -f docker-compose.yml -f docker-compose.scale.yml up -d
# combine with docker-compose.cpu.yml on CPU hosts (-f docker-compose.cpu.yml before this file).
# nginx resolves the `cfnet` name to every replica when it starts or reloads: after changing
# the count, `docker compose exec nginx nginx -s reload`. Prometheus finds replicas by DNS itself.
# On a multi-GPU host prefer one replica with CFNET_DEVICES=cuda:0,cuda:1,... (one worker per
# GPU); replicas suit CPU hosts and rolling restarts (docs/deploy.md, "Upgrading").
services:
  cfnet:
    deploy:
      replicas: ${CFNET_REPLICAS:-2}
