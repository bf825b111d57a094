"""What a worker process is started with: its :class:`WorkerSpec` and thread environment (both sides)."""

from __future__ import annotations

from dataclasses import dataclass

from service.settings import Activation, Backend, LogFormat, LogLevel, OmpWaitPolicy, Precision, Settings

#: The module the worker builds its predictor from (a test names a numpy fake instead).
DEFAULT_PREDICTOR = "model.predictor"
#: Exit code of a worker that cannot build its predictor (bad checkpoint, no CUDA): not restarted.
EXIT_FATAL = 3


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker process needs (picklable; sent through ``spawn``)."""

    index: int
    device: str
    checkpoint: str | None
    allow_random_weights: bool
    seed: int
    max_disparity: int | None
    activation: Activation | None
    precision: Precision
    num_threads: int
    omp_wait_policy: OmpWaitPolicy
    warmup_shape: tuple[int, int]
    log_level: LogLevel
    log_format: LogFormat
    #: Module with the predictor: ``model.predictor``, or a test module exposing
    #: ``build_predictor(spec) -> BatchPredictor`` (used by the engine's own tests).
    predictor_module: str = DEFAULT_PREDICTOR
    #: ``torch`` (the checkpoint through model.predictor) or ``onnxruntime`` / ``openvino``
    #: (``model_file`` through model.backends, which never imports torch).
    backend: Backend = "torch"
    model_file: str | None = None
    #: run bf16 on a CPU without AMX / AVX-512-BF16 anyway (model.predictor falls back to fp32 otherwise)
    force_precision: bool = False
    #: capture and replay CUDA graphs per padded shape and batch size (CUDA workers only)
    cuda_graphs: bool = False

    @classmethod
    def of(cls, settings: Settings, index: int, device: str, predictor_module: str = DEFAULT_PREDICTOR) -> WorkerSpec:
        """The spec of worker ``index`` on ``device`` under the service's ``settings``."""
        s = settings
        return cls(
            index=index,
            device=device,
            checkpoint=None if s.checkpoint is None else str(s.checkpoint),
            allow_random_weights=s.allow_random_weights,
            seed=s.seed,
            max_disparity=s.max_disparity,
            activation=s.activation,
            precision=s.precision,
            num_threads=s.threads_per_worker(),
            omp_wait_policy=s.omp_wait_policy,
            warmup_shape=(s.warmup_height, s.warmup_width),
            log_level=s.log_level,
            log_format=s.log_format,
            predictor_module=predictor_module,
            backend=s.backend,
            model_file=None if s.model_file is None else str(s.model_file),
            force_precision=s.force_precision,
            cuda_graphs=s.cuda_graphs,
        )


def thread_environment(spec: WorkerSpec) -> dict[str, str]:
    """Environment that pins the worker's OpenMP/MKL pools (read when torch loads)."""
    n = str(spec.num_threads)
    return {
        "OMP_NUM_THREADS": n,
        "MKL_NUM_THREADS": n,
        "OPENBLAS_NUM_THREADS": n,
        "OMP_WAIT_POLICY": spec.omp_wait_policy,
    }
