# promtool test rules deploy/prometheus/tests/cfnet.rules.test.yml
# Each group feeds a synthetic history (one sample a minute) and checks which alerts fire.
rule_files:
  - ../rules/cfnet.rules.yml
evaluation_interval: 30s

tests:
  # ---- slow inference: every request lands in the 2.5-5 s bucket -> CFNetLatencyHigh after 5 min
  - interval: 1m
    input_series:
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200",le="1.0"}'
        values: '0+0x20'
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200",le="2.5"}'
        values: '0+0x20'
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200",le="5.0"}'
        values: '0+60x20'
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200",le="+Inf"}'
        values: '0+60x20'
      # probes are slow too, but they are not inference and must not count
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="http",method="GET /readyz",status="200",le="+Inf"}'
        values: '0+60x20'
    promql_expr_test:
      - expr: job:cfnet_request_duration_seconds:p99_5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:cfnet_request_duration_seconds:p99_5m{job="cfnet",transport="http"}'
            value: 4.975
    alert_rule_test:
      - alertname: CFNetLatencyHigh
        eval_time: 3m
        exp_alerts: []
      - alertname: CFNetLatencyHigh
        eval_time: 12m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
              transport: http
            exp_annotations:
              summary: "p99 latency of http inference is 4.975s (objective 2.5 s)"
              description: >-
                For 5 minutes the slowest 1% of successful single-pair calls took longer than the
                objective. Look at queue wait (saturation: add capacity) against inference time
                (a slower model or device: precision, resolution, a throttled GPU).

  # ---- fast inference: p99 under the objective -> no alert
  - interval: 1m
    input_series:
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="grpc",method="Predict",status="OK",le="0.25"}'
        values: '0+60x20'
      - series: 'cfnet_request_duration_seconds_bucket{job="cfnet",instance="a:8080",transport="grpc",method="Predict",status="OK",le="+Inf"}'
        values: '0+60x20'
    alert_rule_test:
      - alertname: CFNetLatencyHigh
        eval_time: 15m
        exp_alerts: []

  # ---- 4 of 200 inference calls fail with 503 / UNAVAILABLE (2%, under 5%); 400s count as calls, not errors; probes not at all
  - interval: 1m
    input_series:
      - series: 'cfnet_requests_total{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200"}'
        values: '0+96x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="503"}'
        values: '0+2x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="b:8080",transport="grpc",method="StreamPredict",status="UNAVAILABLE"}'
        values: '0+2x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="b:8080",transport="http",method="POST /disparity",status="400"}'
        values: '0+100x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="b:8080",transport="http",method="GET /readyz",status="503"}'
        values: '0+1000x20'
    promql_expr_test:
      - expr: round(job:cfnet_inference_errors:ratio_rate5m, 0.001)
        eval_time: 10m
        exp_samples:
          - labels: '{job="cfnet"}'
            value: 0.02
    alert_rule_test:
      - alertname: CFNetErrorRatioHigh
        eval_time: 12m
        exp_alerts: []

  - interval: 1m
    input_series:
      - series: 'cfnet_requests_total{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200"}'
        values: '0+80x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="504"}'
        values: '0+10x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="b:8080",transport="grpc",method="Predict",status="INTERNAL"}'
        values: '0+10x20'
    alert_rule_test:
      - alertname: CFNetErrorRatioHigh
        eval_time: 4m
        exp_alerts: []
      - alertname: CFNetErrorRatioHigh
        eval_time: 12m
        exp_alerts:
          - exp_labels:
              severity: critical
              job: cfnet
            exp_annotations:
              summary: "20% of inference calls fail on the server side"
              description: >-
                More than 5% of inference calls ended in 5xx or a gRPC server-side code for 5 minutes.
                503/UNAVAILABLE: no worker ready or draining (see CFNetWorkerRestarts, CFNetNoReadyWorker);
                504/DEADLINE_EXCEEDED: requests waited past their deadline (saturation); 500/INTERNAL: a bug,
                read the service logs by request id.

  # ---- queue at 50 of 64 and overload rejections at 5% -> saturation and overload alerts
  - interval: 1m
    input_series:
      - series: 'cfnet_queue_depth{job="cfnet",instance="a:8080"}'
        values: '50x20'
      - series: 'cfnet_queue_depth{job="cfnet",instance="b:8080"}'
        values: '10x20'
      - series: 'cfnet_overload_rejections_total{job="cfnet",instance="a:8080"}'
        values: '0+5x20'
      - series: 'cfnet_requests_total{job="cfnet",instance="a:8080",transport="http",method="POST /disparity",status="200"}'
        values: '0+95x20'
    alert_rule_test:
      - alertname: CFNetQueueSaturated
        eval_time: 3m
        exp_alerts: []
      - alertname: CFNetQueueSaturated
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
              instance: a:8080
            exp_annotations:
              summary: "queue of a:8080 stays at 50 requests"
              description: >-
                The instance's queue has been above 75% of its capacity for 5 minutes: requests wait
                long before a worker takes them and 429s are near. Add replicas or GPUs, or lower the
                robots' frame rate.
      - alertname: CFNetOverloadRejections
        eval_time: 12m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
            exp_annotations:
              summary: "5% of inference calls are refused for overload"
              description: >-
                Queues are full and the service answers 429 / RESOURCE_EXHAUSTED (robots retry after
                Retry-After). Sustained, it means the fleet sends more than the GPUs can run: scale out.

  # ---- a worker restarts once, then keeps crashing; the other instance has no ready worker
  - interval: 1m
    input_series:
      - series: 'cfnet_worker_restarts_total{job="cfnet",instance="a:8080",device="cuda:0"}'
        values: '0 0 0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 2 3 4 5'
      - series: 'cfnet_workers_ready{job="cfnet",instance="a:8080"}'
        values: '1x46'
      - series: 'cfnet_workers_ready{job="cfnet",instance="b:8080"}'
        values: '1 1 0x44'
      - series: 'up{job="cfnet",instance="a:8080"}'
        values: '1x46'
      - series: 'up{job="cfnet",instance="b:8080"}'
        values: '1x46'
    alert_rule_test:
      - alertname: CFNetWorkerRestarts
        eval_time: 3m
        exp_alerts: []
      - alertname: CFNetWorkerRestarts
        eval_time: 8m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
              instance: a:8080
              device: cuda:0
            exp_annotations:
              summary: "worker on a:8080 cuda:0 restarted 1 time(s) in 15 min"
              description: >-
                A worker process died (out of memory, a CUDA error, killed) and was restarted; its
                in-flight requests failed with 503/UNAVAILABLE. Read the service log around the restart.
      - alertname: CFNetWorkerCrashLooping
        eval_time: 30m
        exp_alerts: []
      - alertname: CFNetWorkerCrashLooping
        eval_time: 46m
        exp_alerts:
          - exp_labels:
              severity: critical
              job: cfnet
              instance: a:8080
              device: cuda:0
            exp_annotations:
              summary: "worker on a:8080 cuda:0 is crash-looping"
              description: >-
                Three or more restarts in 15 minutes: the device is failing or out of memory at this
                batch size or resolution (lower CFNET_MAX_BATCH_SIZE or CFNET_MAX_IMAGE_PIXELS).
      - alertname: CFNetNoReadyWorker
        eval_time: 3m
        exp_alerts: []
      - alertname: CFNetNoReadyWorker
        eval_time: 6m
        exp_alerts:
          - exp_labels:
              severity: critical
              job: cfnet
              instance: b:8080
            exp_annotations:
              summary: "b:8080 has had no ready worker for 3 minutes"
              description: >-
                The instance answers /readyz 503 and nginx routes around it. A worker is loading for
                longer than usual, failing its warm-up, or the instance is draining and stuck.
      - alertname: CFNetFleetDown
        eval_time: 20m
        exp_alerts: []

  # ---- every worker gone, then the instances themselves -> CFNetFleetDown and CFNetInstanceDown
  - interval: 1m
    input_series:
      - series: 'cfnet_workers_ready{job="cfnet",instance="a:8080"}'
        values: '1 1 0 0 0 0 0 0 0 0'
      - series: 'up{job="cfnet",instance="a:8080"}'
        values: '1 1 1 1 1 0 0 0 0 0'
    alert_rule_test:
      - alertname: CFNetFleetDown
        eval_time: 1m
        exp_alerts: []
      - alertname: CFNetFleetDown
        eval_time: 4m
        exp_alerts:
          - exp_labels:
              severity: critical
              job: cfnet
            exp_annotations:
              summary: "no CFNet worker is ready anywhere: the fleet gets 503s"
              description: >-
                No instance has a ready worker (or none can be scraped). Every robot call fails with
                503/UNAVAILABLE at nginx. Check `docker compose ps` and the service logs.
      - alertname: CFNetInstanceDown
        eval_time: 6m
        exp_alerts: []
      - alertname: CFNetInstanceDown
        eval_time: 8m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
              instance: a:8080
            exp_annotations:
              summary: "Prometheus cannot scrape a:8080"
              description: >-
                The instance's process or container is gone or hung. nginx's passive health checks
                route around it; the restart policy should bring it back.

  # ---- GPU memory: cuda:0 stays at 75 of 80 GB (93.75%) -> CFNetGpuMemoryHigh after 10 min; cuda:1 at
  # 50% never; on instance b a 9-minute peak at 95% (shorter than the 10 minutes the rule asks for)
  # and then a plateau at exactly 90% never fire either
  - interval: 1m
    input_series:
      - series: 'cfnet_gpu_memory_used_bytes{job="cfnet",instance="a:8080",device="cuda:0"}'
        values: '75000000000+0x30'
      - series: 'cfnet_gpu_memory_total_bytes{job="cfnet",instance="a:8080",device="cuda:0"}'
        values: '80000000000+0x30'
      - series: 'cfnet_gpu_memory_used_bytes{job="cfnet",instance="a:8080",device="cuda:1"}'
        values: '40000000000+0x30'
      - series: 'cfnet_gpu_memory_total_bytes{job="cfnet",instance="a:8080",device="cuda:1"}'
        values: '80000000000+0x30'
      - series: 'cfnet_gpu_memory_used_bytes{job="cfnet",instance="b:8080",device="cuda:0"}'
        values: '76000000000+0x8 40000000000+0x10 72000000000+0x11'
      - series: 'cfnet_gpu_memory_total_bytes{job="cfnet",instance="b:8080",device="cuda:0"}'
        values: '80000000000+0x30'
    alert_rule_test:
      - alertname: CFNetGpuMemoryHigh
        eval_time: 9m
        exp_alerts: []
      - alertname: CFNetGpuMemoryHigh
        eval_time: 11m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
              instance: a:8080
              device: cuda:0
            exp_annotations:
              summary: "GPU cuda:0 of a:8080 is 93.75% full"
              description: >-
                The GPU's memory has stayed above 90% for 10 minutes. The next larger batch, a new image
                size or a new CUDA graph (CFNET_CUDA_GRAPHS) can fail with out-of-memory and restart the
                worker. Compare cfnet_gpu_worker_peak_allocated_bytes (the worker's own tensors) with the
                GPU's use (another process on the GPU?); lower CFNET_MAX_BATCH_SIZE or CFNET_MAX_IMAGE_PIXELS.
      - alertname: CFNetGpuMemoryHigh
        eval_time: 25m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: cfnet
              instance: a:8080
              device: cuda:0
            exp_annotations:
              summary: "GPU cuda:0 of a:8080 is 93.75% full"
              description: >-
                The GPU's memory has stayed above 90% for 10 minutes. The next larger batch, a new image
                size or a new CUDA graph (CFNET_CUDA_GRAPHS) can fail with out-of-memory and restart the
                worker. Compare cfnet_gpu_worker_peak_allocated_bytes (the worker's own tensors) with the
                GPU's use (another process on the GPU?); lower CFNET_MAX_BATCH_SIZE or CFNET_MAX_IMAGE_PIXELS.

  # ---- a CPU host exports no GPU series: no GPU alert
  - interval: 1m
    input_series:
      - series: 'cfnet_workers_ready{job="cfnet",instance="c:8080"}'
        values: '1+0x30'
    alert_rule_test:
      - alertname: CFNetGpuMemoryHigh
        eval_time: 25m
        exp_alerts: []
