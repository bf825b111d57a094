"""Prometheus metrics of one service instance (its own registry, so tests can build many)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.gpu_metrics import NvmlCollector

#: Latency buckets, 5 ms to 30 s, with boundaries at the usual objectives.
LATENCY_BUCKETS = (
    0.005,
    0.01,
    0.025,
    0.05,
    0.075,
    0.1,
    0.25,
    0.5,
    0.75,
    1.0,
    2.5,
    5.0,
    7.5,
    10.0,
    15.0,
    20.0,
    30.0,
)
#: IPC is expected far below the forward time, so its buckets start at 0.1 ms (up to 30 s).
IPC_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, *LATENCY_BUCKETS)
BATCH_SIZE_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128, 256)

METRICS_CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    """All metrics of the service, registered in ``registry`` (a fresh one by default)."""

    def __init__(self, registry: CollectorRegistry | None = None, nvml: object | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.request_duration = Histogram(
            "cfnet_request_duration_seconds",
            "Time from receiving a request to having its response, by transport, method and status.",
            ["transport", "method", "status"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.requests = Counter(
            "cfnet_requests",
            "Requests answered, by transport, method and status.",
            ["transport", "method", "status"],
            registry=r,
        )
        self.queue_wait = Histogram(
            "cfnet_queue_wait_seconds",
            "Time a request waited in the queue before its batch went to a worker.",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "cfnet_batch_size", "Pairs per batch run by a worker.", buckets=BATCH_SIZE_BUCKETS, registry=r
        )
        self.inference = Histogram(
            "cfnet_batch_inference_seconds",
            "Forward time of one batch inside the worker.",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.ipc = Histogram(
            "cfnet_batch_ipc_seconds",
            "Inter-process cost of one batch: shared-memory copies in and out plus the pipe round trip.",
            buckets=IPC_BUCKETS,
            registry=r,
        )
        self.queue_depth = Gauge("cfnet_queue_depth", "Requests waiting for a worker.", registry=r)
        self.in_flight = Gauge("cfnet_requests_in_flight", "Requests accepted and not yet answered.", registry=r)
        self.workers_ready = Gauge("cfnet_workers_ready", "Workers loaded, warmed up and serving.", registry=r)
        self.model_info = Gauge(
            "cfnet_model_info",
            "Model served by each worker (value 1).",
            ["weights_id", "max_disparity", "device", "random_weights"],
            registry=r,
        )
        self.overload_rejections = Counter(
            "cfnet_overload_rejections", "Requests refused because the queue was full.", registry=r
        )
        self.deadline_expired = Counter(
            "cfnet_deadline_expired", "Requests whose deadline passed before their result.", registry=r
        )
        self.worker_restarts = Counter(
            "cfnet_worker_restarts", "Worker processes restarted after they died.", ["device"], registry=r
        )
        self.stream_frames = Counter(
            "cfnet_stream_frames",
            "Frames answered inside streaming calls, by transport, method and frame status (ok, error code, skipped).",
            ["transport", "method", "status"],
            registry=r,
        )
        self.skipped_frames = Counter(
            "cfnet_skipped_frames",
            "Stream frames answered as skipped (stale: a newer frame arrived while they waited), by transport, "
            "method and reason.",
            ["transport", "method", "reason"],
            registry=r,
        )
        # GPU: the worker's own peak (reported by the worker after its warm-up and every batch), and
        # the device as NVML sees it (read at each scrape, service/gpu_metrics.py). No samples
        # without a CUDA worker.
        self.gpu_worker_peak_allocated = Gauge(
            "cfnet_gpu_worker_peak_allocated_bytes",
            "Peak bytes of GPU memory the worker's tensors held since it started "
            "(torch.cuda.max_memory_allocated), by device and worker.",
            ["device", "worker"],
            registry=r,
        )
        self.gpu = NvmlCollector(nvml)
        r.register(self.gpu)

    def render(self) -> bytes:
        """The text exposition format of every metric."""
        return generate_latest(self.registry)
