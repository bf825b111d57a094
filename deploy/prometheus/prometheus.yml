# Prometheus of the CFNet fleet stack: scrapes every service instance directly (never through
# nginx, which hides /metrics) and evaluates rules/*.rules.yml.
#
# In docker compose the `cfnet` job discovers the replicas of the `cfnet` service by DNS (one A
# record per replica), so scaling out needs no change here. On other hosts, and in the loopback
# test, deploy/render.py replaces that job's service discovery with static targets and keeps
# everything else.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s
  external_labels:
    stack: cfnet

rule_files:
  - rules/*.rules.yml

scrape_configs:
  - job_name: cfnet
    scrape_interval: 5s
    scrape_timeout: 4s
    metrics_path: /metrics
    scheme: http
    dns_sd_configs:
      - names: [cfnet]
        type: A
        port: 8080
        refresh_interval: 15s

  - job_name: prometheus
    static_configs:
      - targets: [localhost:9090]
