"""The service's one settings object.

Every field is an environment variable with the ``CFNET_`` prefix (``CFNET_HTTP_PORT``) and
a command-line flag (``--http-port``); flags win over the environment, which wins over the
defaults. Build it in ``main`` with :func:`load_settings` and pass it down; nothing reads
it at import time.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

#: The settings' choices, named once: the worker's spec (service/workers/spec.py) carries them as they are.
Activation = Literal["mish", "relu"]
Precision = Literal["fp32", "bf16", "fp16", "auto"]
Backend = Literal["torch", "onnxruntime", "openvino"]
LogLevel = Literal["debug", "info", "warning", "error"]
LogFormat = Literal["text", "json"]
OmpWaitPolicy = Literal["PASSIVE", "ACTIVE"]

#: The weights the repository ships (trained by ``python -m model.train``; see docs/training.md).
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "weights" / "cfnet_synthetic.fp16.pt"


def shipped_checkpoint() -> Path | None:
    """The shipped weights when the file is there (a source checkout or the Docker image), else None."""
    return SHIPPED_CHECKPOINT if SHIPPED_CHECKPOINT.is_file() else None


def available_cores() -> int:
    """Number of CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class Settings(BaseSettings):
    """Configuration of ``python -m service``."""

    model_config = SettingsConfigDict(
        env_prefix="CFNET_",
        cli_kebab_case=True,
        cli_implicit_flags=True,
        extra="ignore",
        frozen=True,
    )

    host: str = Field("127.0.0.1", description="address the HTTP (and gRPC) servers bind to")
    http_port: int = Field(8080, ge=0, le=65535, description="HTTP port (0: pick a free one)")
    grpc_port: int = Field(
        50051, ge=0, le=65535, description="gRPC port, used by the gRPC front-end (0: pick a free one)"
    )
    port_file: Path | None = Field(
        None,
        description="once HTTP and gRPC listen, write the ports they bound here as JSON "
        '{"pid", "host", "http_port", "grpc_port"} (atomically; removed at exit): how a launcher '
        "that passes port 0 learns them",
    )
    checkpoint: Path | None = Field(
        default_factory=lambda: shipped_checkpoint(),
        description="CFNet checkpoint to load (the authors' .ckpt or one saved by model/); default: the "
        "shipped weights/cfnet_synthetic.fp16.pt when present. An empty value means none",
    )
    allow_random_weights: bool = Field(
        False,
        description="serve random weights unless --checkpoint is given explicitly (tests, benchmarks); "
        "outputs are meaningless",
    )
    seed: int = Field(0, ge=0, description="seed of the random weights")
    devices: Annotated[list[str], NoDecode] = Field(
        ["cpu"], description="comma-separated devices, one worker process each: cpu, cuda:0,cuda:1"
    )
    max_disparity: int | None = Field(
        None,
        ge=32,
        description="maximum disparity of the network, a multiple of 32 (null: the checkpoint's own, "
        "recorded by model.train export, else 256)",
    )
    activation: Activation | None = Field(
        None, description="activation the weights were trained with (null: the checkpoint's own, else mish)"
    )
    precision: Precision = Field(
        "fp32",
        description="inference precision: fp32 (conformance; IEEE fp32 on CUDA, no TF32), bf16 (the mixed-precision "
        "fast path, on CUDA and on CPUs, used on a CPU only with AMX or AVX-512-BF16 unless --force-precision), fp16 "
        "(CUDA autocast only), auto (bf16 where the device runs it natively, else fp32)",
    )
    force_precision: bool = Field(
        False, description="run bf16 on a CPU without native bf16 support anyway (emulated: slower than fp32)"
    )
    cuda_graphs: bool = Field(
        False,
        description="on CUDA workers, capture a CUDA graph of the forward per padded shape and batch size on its "
        "first batch and replay it afterwards (same bits as eager; each capture costs about three forwards and "
        "keeps its own activation memory); no effect on CPU workers",
    )
    backend: Backend = Field(
        "torch",
        description="what runs the network: torch (the checkpoint), or onnxruntime / openvino (the exported "
        "--model-file of python -m model.export onnx; extras [onnx], [openvino]; openvino also takes "
        "--precision bf16 on CPUs with AMX/AVX-512-BF16)",
    )
    model_file: Path | None = Field(
        None,
        description="the ONNX file the onnxruntime and openvino backends load; its metadata gives the weights "
        "id, max disparity and activation (--checkpoint does not apply; --max-disparity, if set, must agree)",
    )
    max_batch_size: int = Field(4, ge=1, le=256, description="most pairs of one padded shape in a batch")
    max_wait_ms: float = Field(
        10.0, ge=0, le=10_000, description="longest wait after a batch's first request for more to join"
    )
    queue_size: int = Field(64, ge=1, description="most requests waiting for a worker; beyond it: 429")
    default_timeout_s: float = Field(30.0, gt=0, description="deadline of a request that gives no timeout_s")
    max_timeout_s: float = Field(120.0, gt=0, description="largest timeout_s a request may ask for")
    max_image_pixels: int = Field(4_194_304, ge=64 * 64, description="most pixels per image (checked before decoding)")
    max_upload_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="most bytes of one request body (both images and fields)"
    )
    log_level: LogLevel = Field("info", description="log level")
    log_format: LogFormat = Field("text", description="log lines as text or JSON")
    worker_threads: int | None = Field(
        None,
        ge=1,
        description="intra-op threads of each worker (null: the cores this process may use, "
        "split between the CPU workers)",
    )
    omp_wait_policy: OmpWaitPolicy = Field(
        "PASSIVE", description="OMP_WAIT_POLICY of the workers; ACTIVE spins idle OpenMP threads"
    )
    decode_threads: int = Field(2, ge=1, le=64, description="threads that decode and encode images in the front-end")
    warmup_height: int = Field(256, ge=64, description="height of the warm-up pair a new worker runs")
    warmup_width: int = Field(512, ge=64, description="width of the warm-up pair a new worker runs")
    worker_start_timeout_s: float = Field(
        600.0, gt=0, description="longest a worker may take to load and warm up before it is restarted"
    )
    batches_per_worker: int = Field(
        1,
        ge=1,
        le=8,
        description="batches handed to one worker at a time (>1 overlaps IPC with compute, and "
        "on CUDA the next batch's upload with the current forward)",
    )
    shutdown_delay_s: float = Field(
        3.0,
        ge=0,
        le=300,
        description="after SIGTERM, readiness is off but requests are still served for this long, so load balancers "
        "stop sending before anything is refused (the edge checks every second); then the drain begins",
    )
    shutdown_grace_s: float = Field(130.0, ge=0, description="longest SIGTERM waits for accepted requests to finish")
    grpc_max_message_bytes: int = Field(
        64 * 1024 * 1024,
        ge=1024,
        description="largest gRPC message either way (a 1080p float32 map is 8 MB); beyond it: RESOURCE_EXHAUSTED",
    )
    grpc_keepalive_time_s: float = Field(
        20.0, gt=0, description="gRPC keepalive ping interval on idle connections (robots on flaky Wi-Fi)"
    )
    grpc_keepalive_timeout_s: float = Field(
        10.0, gt=0, description="a gRPC connection whose keepalive ping is not answered within this is closed"
    )
    grpc_max_connection_age_s: float = Field(
        300.0,
        ge=0,
        description="a gRPC connection older than this is asked to go away (GOAWAY) after its calls end, so that "
        "clients balancing over dns:/// re-resolve and find new replicas; open streams are not cut (0: never)",
    )
    grpc_stream_window: int = Field(
        8, ge=1, le=1024, description="frames of one gRPC stream in flight at a time (decoding, queued or running)"
    )

    @field_validator("devices", mode="before")
    @classmethod
    def _split_devices(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("devices")
    @classmethod
    def _check_devices(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("at least one device is needed")
        for device in value:
            if device != "cpu" and device != "cuda" and not (device.startswith("cuda:") and device[5:].isdigit()):
                raise ValueError(f"device {device!r} is not cpu, cuda or cuda:N")
        return value

    @model_validator(mode="before")
    @classmethod
    def _random_unless_explicit(cls, data: object) -> object:
        # --allow-random-weights overrides the shipped default checkpoint, not an explicit one.
        if isinstance(data, dict) and "checkpoint" not in data:
            flag = data.get("allow_random_weights")
            if flag is True or (isinstance(flag, str) and flag.lower() in ("1", "true", "yes", "on")):
                return {**data, "checkpoint": None}
        return data

    @field_validator("checkpoint", "port_file", "model_file", mode="before")
    @classmethod
    def _empty_checkpoint(cls, value: object) -> object:
        return None if value == "" else value

    @field_validator("max_disparity")
    @classmethod
    def _check_max_disparity(cls, value: int | None) -> int | None:
        if value is not None and value % 32:
            raise ValueError(f"max_disparity {value} is not a multiple of 32")
        return value

    @model_validator(mode="after")
    def _check_consistency(self) -> Settings:
        if self.default_timeout_s > self.max_timeout_s:
            raise ValueError(f"default_timeout_s {self.default_timeout_s} exceeds max_timeout_s {self.max_timeout_s}")
        if self.backend != "torch":
            # The weights, max disparity and activation come from the exported file, not a checkpoint.
            if self.model_file is None or not self.model_file.is_file():
                raise ValueError(f"backend {self.backend} needs --model-file, an ONNX file: got {self.model_file}")
            if self.precision == "fp16" or (self.precision == "bf16" and self.backend != "openvino"):
                raise ValueError(f"precision {self.precision} is not offered by the {self.backend} backend")
            return self
        if self.precision == "fp16" and any(d == "cpu" for d in self.devices):
            raise ValueError(f"precision fp16 needs CUDA devices (on a CPU use bf16), got {','.join(self.devices)}")
        if self.checkpoint is None and not self.allow_random_weights:
            raise ValueError(
                "no checkpoint: pass --checkpoint PATH, or --allow-random-weights to serve random "
                "weights (meaningless outputs, for tests and benchmarks)"
            )
        if self.checkpoint is not None and not self.checkpoint.is_file():
            raise ValueError(f"checkpoint {str(self.checkpoint)!r} is not a file")
        return self

    def threads_per_worker(self) -> int:
        """Intra-op threads of each worker: the setting, or the cores split between CPU workers."""
        if self.worker_threads is not None:
            return self.worker_threads
        cpu_workers = sum(1 for d in self.devices if d == "cpu")
        return max(1, available_cores() // max(1, cpu_workers))


def load_settings(argv: Sequence[str] | None = None) -> Settings:
    """Settings from the defaults, the ``CFNET_`` environment and the command line ``argv``."""
    args = list(argv) if argv is not None else []
    return Settings(_cli_parse_args=args, _cli_prog_name="python -m service")  # type: ignore[call-arg]
