# Recording and alerting rules of the CFNet depth service (metrics: service/metrics.py).
# Unit tests: deploy/prometheus/tests/cfnet.rules.test.yml (promtool test rules).
#
# "Inference calls" are POST /disparity (HTTP) and Predict, PredictSequence, StreamPredict
# (gRPC); probes, metrics scrapes and GetModelInfo are left out. Server-side failures are
# HTTP 5xx and the gRPC codes INTERNAL, UNKNOWN, UNAVAILABLE, DEADLINE_EXCEEDED, DATA_LOSS;
# client errors (4xx, INVALID_ARGUMENT) and overload rejections (counted on their own) are not.
# The thresholds suit a GPU fleet at full resolution: tune CFNetLatencyHigh's 2.5 s for CPU hosts.
groups:
  - name: cfnet.recording
    interval: 30s
    rules:
      - record: instance:cfnet_inference_requests:rate5m
        expr: |
          sum by (job, instance, transport, method, status) (
            rate(cfnet_requests_total{method=~"POST /disparity|Predict|PredictSequence|StreamPredict"}[5m])
          )
      - record: job:cfnet_inference_requests:rate5m
        expr: sum by (job) (instance:cfnet_inference_requests:rate5m)
      - record: job:cfnet_inference_errors:rate5m
        expr: |
          sum by (job) (
            instance:cfnet_inference_requests:rate5m{status=~"5..|INTERNAL|UNKNOWN|UNAVAILABLE|DEADLINE_EXCEEDED|DATA_LOSS"}
          )
      - record: job:cfnet_inference_errors:ratio_rate5m
        expr: job:cfnet_inference_errors:rate5m / job:cfnet_inference_requests:rate5m
      - record: job:cfnet_overload_rejections:ratio_rate5m
        expr: |
          sum by (job) (rate(cfnet_overload_rejections_total[5m]))
            / (sum by (job) (rate(cfnet_overload_rejections_total[5m])) + job:cfnet_inference_requests:rate5m)
      # Latency of successful inference calls, across the fleet and per transport.
      - record: job:cfnet_request_duration_seconds:p50_5m
        expr: |
          histogram_quantile(0.50, sum by (job, transport, le) (
            rate(cfnet_request_duration_seconds_bucket{method=~"POST /disparity|Predict", status=~"200|OK"}[5m])))
      - record: job:cfnet_request_duration_seconds:p95_5m
        expr: |
          histogram_quantile(0.95, sum by (job, transport, le) (
            rate(cfnet_request_duration_seconds_bucket{method=~"POST /disparity|Predict", status=~"200|OK"}[5m])))
      - record: job:cfnet_request_duration_seconds:p99_5m
        expr: |
          histogram_quantile(0.99, sum by (job, transport, le) (
            rate(cfnet_request_duration_seconds_bucket{method=~"POST /disparity|Predict", status=~"200|OK"}[5m])))
      - record: job:cfnet_queue_wait_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, le) (rate(cfnet_queue_wait_seconds_bucket[5m])))
      - record: job:cfnet_batch_size:mean_5m
        expr: sum by (job) (rate(cfnet_batch_size_sum[5m])) / sum by (job) (rate(cfnet_batch_size_count[5m]))
      - record: job:cfnet_skipped_frames:rate5m
        expr: sum by (job, reason) (rate(cfnet_skipped_frames_total[5m]))
      - record: job:cfnet_workers_ready:sum
        expr: sum by (job) (cfnet_workers_ready)

  - name: cfnet.alerts
    rules:
      - alert: CFNetLatencyHigh
        expr: job:cfnet_request_duration_seconds:p99_5m > 2.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "p99 latency of {{ $labels.transport }} inference is {{ $value | humanizeDuration }} (objective 2.5 s)"
          description: >-
            For 5 minutes the slowest 1% of successful single-pair calls took longer than the
            objective. Look at queue wait (saturation: add capacity) against inference time
            (a slower model or device: precision, resolution, a throttled GPU).

      - alert: CFNetErrorRatioHigh
        expr: job:cfnet_inference_errors:ratio_rate5m > 0.05 and job:cfnet_inference_requests:rate5m > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $value | humanizePercentage }} of inference calls fail on the server side"
          description: >-
            More than 5% of inference calls ended in 5xx or a gRPC server-side code for 5 minutes.
            503/UNAVAILABLE: no worker ready or draining (see CFNetWorkerRestarts, CFNetNoReadyWorker);
            504/DEADLINE_EXCEEDED: requests waited past their deadline (saturation); 500/INTERNAL: a bug,
            read the service logs by request id.

      - alert: CFNetQueueSaturated
        # 48 = 75% of CFNET_QUEUE_SIZE's default 64; change both together.
        expr: max by (job, instance) (max_over_time(cfnet_queue_depth[2m])) >= 48
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "queue of {{ $labels.instance }} stays at {{ $value }} requests"
          description: >-
            The instance's queue has been above 75% of its capacity for 5 minutes: requests wait
            long before a worker takes them and 429s are near. Add replicas or GPUs, or lower the
            robots' frame rate.

      - alert: CFNetOverloadRejections
        expr: job:cfnet_overload_rejections:ratio_rate5m > 0.01
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of inference calls are refused for overload"
          description: >-
            Queues are full and the service answers 429 / RESOURCE_EXHAUSTED (robots retry after
            Retry-After). Sustained, it means the fleet sends more than the GPUs can run: scale out.

      - alert: CFNetWorkerRestarts
        expr: sum by (job, instance, device) (increase(cfnet_worker_restarts_total[15m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "worker on {{ $labels.instance }} {{ $labels.device }} restarted {{ $value | humanize }} time(s) in 15 min"
          description: >-
            A worker process died (out of memory, a CUDA error, killed) and was restarted; its
            in-flight requests failed with 503/UNAVAILABLE. Read the service log around the restart.

      - alert: CFNetWorkerCrashLooping
        expr: sum by (job, instance, device) (increase(cfnet_worker_restarts_total[15m])) >= 3
        labels:
          severity: critical
        annotations:
          summary: "worker on {{ $labels.instance }} {{ $labels.device }} is crash-looping"
          description: >-
            Three or more restarts in 15 minutes: the device is failing or out of memory at this
            batch size or resolution (lower CFNET_MAX_BATCH_SIZE or CFNET_MAX_IMAGE_PIXELS).

      - alert: CFNetNoReadyWorker
        expr: max by (job, instance) (cfnet_workers_ready) == 0
        for: 3m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }} has had no ready worker for 3 minutes"
          description: >-
            The instance answers /readyz 503 and nginx routes around it. A worker is loading for
            longer than usual, failing its warm-up, or the instance is draining and stuck.

      - alert: CFNetFleetDown
        expr: sum by (job) (cfnet_workers_ready) == 0 or absent(up{job="cfnet"} == 1)
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "no CFNet worker is ready anywhere: the fleet gets 503s"
          description: >-
            No instance has a ready worker (or none can be scraped). Every robot call fails with
            503/UNAVAILABLE at nginx. Check `docker compose ps` and the service logs.

      - alert: CFNetGpuMemoryHigh
        # The GPU gauges come from NVML on CUDA hosts only (service/gpu_metrics.py); CPU hosts have
        # none, so this never fires there. Memory used counts every process on the GPU.
        expr: max by (job, instance, device) (cfnet_gpu_memory_used_bytes / cfnet_gpu_memory_total_bytes) > 0.9
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "GPU {{ $labels.device }} of {{ $labels.instance }} is {{ $value | humanizePercentage }} full"
          description: >-
            The GPU's memory has stayed above 90% for 10 minutes. The next larger batch, a new image
            size or a new CUDA graph (CFNET_CUDA_GRAPHS) can fail with out-of-memory and restart the
            worker. Compare cfnet_gpu_worker_peak_allocated_bytes (the worker's own tensors) with the
            GPU's use (another process on the GPU?); lower CFNET_MAX_BATCH_SIZE or CFNET_MAX_IMAGE_PIXELS.

      - alert: CFNetInstanceDown
        expr: up{job="cfnet"} == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Prometheus cannot scrape {{ $labels.instance }}"
          description: >-
            The instance's process or container is gone or hung. nginx's passive health checks
            route around it; the restart policy should bring it back.
