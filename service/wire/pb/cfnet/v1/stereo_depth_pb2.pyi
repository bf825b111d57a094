from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FrameStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_STATUS_UNSPECIFIED: _ClassVar[FrameStatus]
    FRAME_STATUS_OK: _ClassVar[FrameStatus]
    FRAME_STATUS_ERROR: _ClassVar[FrameStatus]
    FRAME_STATUS_SKIPPED: _ClassVar[FrameStatus]

class SkipPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SKIP_POLICY_UNSPECIFIED: _ClassVar[SkipPolicy]
    SKIP_POLICY_NEVER: _ClassVar[SkipPolicy]
    SKIP_POLICY_SKIP_STALE: _ClassVar[SkipPolicy]
FRAME_STATUS_UNSPECIFIED: FrameStatus
FRAME_STATUS_OK: FrameStatus
FRAME_STATUS_ERROR: FrameStatus
FRAME_STATUS_SKIPPED: FrameStatus
SKIP_POLICY_UNSPECIFIED: SkipPolicy
SKIP_POLICY_NEVER: SkipPolicy
SKIP_POLICY_SKIP_STALE: SkipPolicy

class RawImage(_message.Message):
    __slots__ = ("height", "width", "channels", "data")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    channels: int
    data: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., channels: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class StereoFrame(_message.Message):
    __slots__ = ("frame_id", "left", "right", "focal_px", "baseline_m", "max_uncertainty", "timeout_s")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    LEFT_FIELD_NUMBER: _ClassVar[int]
    RIGHT_FIELD_NUMBER: _ClassVar[int]
    FOCAL_PX_FIELD_NUMBER: _ClassVar[int]
    BASELINE_M_FIELD_NUMBER: _ClassVar[int]
    MAX_UNCERTAINTY_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    frame_id: str
    left: Image
    right: Image
    focal_px: float
    baseline_m: float
    max_uncertainty: float
    timeout_s: float
    def __init__(self, frame_id: _Optional[str] = ..., left: _Optional[_Union[Image, _Mapping]] = ..., right: _Optional[_Union[Image, _Mapping]] = ..., focal_px: _Optional[float] = ..., baseline_m: _Optional[float] = ..., max_uncertainty: _Optional[float] = ..., timeout_s: _Optional[float] = ...) -> None: ...

class Map(_message.Message):
    __slots__ = ("height", "width", "data")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    data: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Mask(_message.Message):
    __slots__ = ("height", "width", "data")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    data: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("queue_wait_s", "inference_s", "ipc_s", "total_s")
    QUEUE_WAIT_S_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_S_FIELD_NUMBER: _ClassVar[int]
    IPC_S_FIELD_NUMBER: _ClassVar[int]
    TOTAL_S_FIELD_NUMBER: _ClassVar[int]
    queue_wait_s: float
    inference_s: float
    ipc_s: float
    total_s: float
    def __init__(self, queue_wait_s: _Optional[float] = ..., inference_s: _Optional[float] = ..., ipc_s: _Optional[float] = ..., total_s: _Optional[float] = ...) -> None: ...

class ResultMetadata(_message.Message):
    __slots__ = ("request_id", "height", "width", "weights_id", "random_weights", "device", "batch_size", "batch_id", "timings", "warning")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_ID_FIELD_NUMBER: _ClassVar[int]
    RANDOM_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    WARNING_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    height: int
    width: int
    weights_id: str
    random_weights: bool
    device: str
    batch_size: int
    batch_id: int
    timings: Timings
    warning: str
    def __init__(self, request_id: _Optional[str] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., weights_id: _Optional[str] = ..., random_weights: _Optional[bool] = ..., device: _Optional[str] = ..., batch_size: _Optional[int] = ..., batch_id: _Optional[int] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., warning: _Optional[str] = ...) -> None: ...

class FrameError(_message.Message):
    __slots__ = ("code", "reason", "message", "retry_after_s")
    CODE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_S_FIELD_NUMBER: _ClassVar[int]
    code: int
    reason: str
    message: str
    retry_after_s: float
    def __init__(self, code: _Optional[int] = ..., reason: _Optional[str] = ..., message: _Optional[str] = ..., retry_after_s: _Optional[float] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("frame_id", "index", "status", "disparity", "uncertainty", "depth", "valid", "metadata", "error", "skip_reason")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    DISPARITY_FIELD_NUMBER: _ClassVar[int]
    UNCERTAINTY_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    SKIP_REASON_FIELD_NUMBER: _ClassVar[int]
    frame_id: str
    index: int
    status: FrameStatus
    disparity: Map
    uncertainty: Map
    depth: Map
    valid: Mask
    metadata: ResultMetadata
    error: FrameError
    skip_reason: str
    def __init__(self, frame_id: _Optional[str] = ..., index: _Optional[int] = ..., status: _Optional[_Union[FrameStatus, str]] = ..., disparity: _Optional[_Union[Map, _Mapping]] = ..., uncertainty: _Optional[_Union[Map, _Mapping]] = ..., depth: _Optional[_Union[Map, _Mapping]] = ..., valid: _Optional[_Union[Mask, _Mapping]] = ..., metadata: _Optional[_Union[ResultMetadata, _Mapping]] = ..., error: _Optional[_Union[FrameError, _Mapping]] = ..., skip_reason: _Optional[str] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("frame",)
    FRAME_FIELD_NUMBER: _ClassVar[int]
    frame: StereoFrame
    def __init__(self, frame: _Optional[_Union[StereoFrame, _Mapping]] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("result",)
    RESULT_FIELD_NUMBER: _ClassVar[int]
    result: FrameResult
    def __init__(self, result: _Optional[_Union[FrameResult, _Mapping]] = ...) -> None: ...

class PredictSequenceRequest(_message.Message):
    __slots__ = ("frame",)
    FRAME_FIELD_NUMBER: _ClassVar[int]
    frame: StereoFrame
    def __init__(self, frame: _Optional[_Union[StereoFrame, _Mapping]] = ...) -> None: ...

class PredictSequenceResponse(_message.Message):
    __slots__ = ("results",)
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[FrameResult]
    def __init__(self, results: _Optional[_Iterable[_Union[FrameResult, _Mapping]]] = ...) -> None: ...

class StreamPredictRequest(_message.Message):
    __slots__ = ("frame", "skip_policy")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    SKIP_POLICY_FIELD_NUMBER: _ClassVar[int]
    frame: StereoFrame
    skip_policy: SkipPolicy
    def __init__(self, frame: _Optional[_Union[StereoFrame, _Mapping]] = ..., skip_policy: _Optional[_Union[SkipPolicy, str]] = ...) -> None: ...

class StreamPredictResponse(_message.Message):
    __slots__ = ("result",)
    RESULT_FIELD_NUMBER: _ClassVar[int]
    result: FrameResult
    def __init__(self, result: _Optional[_Union[FrameResult, _Mapping]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class WorkerInfo(_message.Message):
    __slots__ = ("index", "device", "state", "pid", "restarts", "threads", "batches_in_flight", "error")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    PID_FIELD_NUMBER: _ClassVar[int]
    RESTARTS_FIELD_NUMBER: _ClassVar[int]
    THREADS_FIELD_NUMBER: _ClassVar[int]
    BATCHES_IN_FLIGHT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    index: int
    device: str
    state: str
    pid: int
    restarts: int
    threads: int
    batches_in_flight: int
    error: str
    def __init__(self, index: _Optional[int] = ..., device: _Optional[str] = ..., state: _Optional[str] = ..., pid: _Optional[int] = ..., restarts: _Optional[int] = ..., threads: _Optional[int] = ..., batches_in_flight: _Optional[int] = ..., error: _Optional[str] = ...) -> None: ...

class BatchingInfo(_message.Message):
    __slots__ = ("max_batch_size", "max_wait_ms", "queue_size", "batches_per_worker", "bucketing")
    MAX_BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SIZE_FIELD_NUMBER: _ClassVar[int]
    BATCHES_PER_WORKER_FIELD_NUMBER: _ClassVar[int]
    BUCKETING_FIELD_NUMBER: _ClassVar[int]
    max_batch_size: int
    max_wait_ms: float
    queue_size: int
    batches_per_worker: int
    bucketing: str
    def __init__(self, max_batch_size: _Optional[int] = ..., max_wait_ms: _Optional[float] = ..., queue_size: _Optional[int] = ..., batches_per_worker: _Optional[int] = ..., bucketing: _Optional[str] = ...) -> None: ...

class LimitsInfo(_message.Message):
    __slots__ = ("min_side_px", "max_image_pixels", "max_upload_bytes", "default_timeout_s", "max_timeout_s", "max_message_bytes", "stream_window")
    MIN_SIDE_PX_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_UPLOAD_BYTES_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    MAX_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    STREAM_WINDOW_FIELD_NUMBER: _ClassVar[int]
    min_side_px: int
    max_image_pixels: int
    max_upload_bytes: int
    default_timeout_s: float
    max_timeout_s: float
    max_message_bytes: int
    stream_window: int
    def __init__(self, min_side_px: _Optional[int] = ..., max_image_pixels: _Optional[int] = ..., max_upload_bytes: _Optional[int] = ..., default_timeout_s: _Optional[float] = ..., max_timeout_s: _Optional[float] = ..., max_message_bytes: _Optional[int] = ..., stream_window: _Optional[int] = ...) -> None: ...

class HeldoutScore(_message.Message):
    __slots__ = ("photometric", "lr_inconsistent", "sgbm_disagree", "sgbm_pixels", "pairs")
    PHOTOMETRIC_FIELD_NUMBER: _ClassVar[int]
    LR_INCONSISTENT_FIELD_NUMBER: _ClassVar[int]
    SGBM_DISAGREE_FIELD_NUMBER: _ClassVar[int]
    SGBM_PIXELS_FIELD_NUMBER: _ClassVar[int]
    PAIRS_FIELD_NUMBER: _ClassVar[int]
    photometric: float
    lr_inconsistent: float
    sgbm_disagree: float
    sgbm_pixels: int
    pairs: int
    def __init__(self, photometric: _Optional[float] = ..., lr_inconsistent: _Optional[float] = ..., sgbm_disagree: _Optional[float] = ..., sgbm_pixels: _Optional[int] = ..., pairs: _Optional[int] = ...) -> None: ...

class AdaptationLoss(_message.Message):
    __slots__ = ("name", "weight", "first", "last")
    NAME_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    FIRST_FIELD_NUMBER: _ClassVar[int]
    LAST_FIELD_NUMBER: _ClassVar[int]
    name: str
    weight: float
    first: float
    last: float
    def __init__(self, name: _Optional[str] = ..., weight: _Optional[float] = ..., first: _Optional[float] = ..., last: _Optional[float] = ...) -> None: ...

class WeightsLineage(_message.Message):
    __slots__ = ("parent_weights_id", "recordings_sha256", "recordings", "pairs", "heldout_pairs", "steps", "losses", "heldout_before", "heldout_after", "settings_json")
    PARENT_WEIGHTS_ID_FIELD_NUMBER: _ClassVar[int]
    RECORDINGS_SHA256_FIELD_NUMBER: _ClassVar[int]
    RECORDINGS_FIELD_NUMBER: _ClassVar[int]
    PAIRS_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_PAIRS_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    LOSSES_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_BEFORE_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_AFTER_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_JSON_FIELD_NUMBER: _ClassVar[int]
    parent_weights_id: str
    recordings_sha256: str
    recordings: str
    pairs: int
    heldout_pairs: int
    steps: int
    losses: _containers.RepeatedCompositeFieldContainer[AdaptationLoss]
    heldout_before: HeldoutScore
    heldout_after: HeldoutScore
    settings_json: str
    def __init__(self, parent_weights_id: _Optional[str] = ..., recordings_sha256: _Optional[str] = ..., recordings: _Optional[str] = ..., pairs: _Optional[int] = ..., heldout_pairs: _Optional[int] = ..., steps: _Optional[int] = ..., losses: _Optional[_Iterable[_Union[AdaptationLoss, _Mapping]]] = ..., heldout_before: _Optional[_Union[HeldoutScore, _Mapping]] = ..., heldout_after: _Optional[_Union[HeldoutScore, _Mapping]] = ..., settings_json: _Optional[str] = ...) -> None: ...

class GetModelInfoResponse(_message.Message):
    __slots__ = ("architecture", "max_disparity", "activation", "precision", "weights_id", "random_weights", "checkpoint", "devices", "ready", "draining", "workers", "batching", "limits", "warning", "precision_requested", "precision_note", "backend", "model_file", "cuda_graphs", "lineage")
    ARCHITECTURE_FIELD_NUMBER: _ClassVar[int]
    MAX_DISPARITY_FIELD_NUMBER: _ClassVar[int]
    ACTIVATION_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_ID_FIELD_NUMBER: _ClassVar[int]
    RANDOM_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    DEVICES_FIELD_NUMBER: _ClassVar[int]
    READY_FIELD_NUMBER: _ClassVar[int]
    DRAINING_FIELD_NUMBER: _ClassVar[int]
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    BATCHING_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    WARNING_FIELD_NUMBER: _ClassVar[int]
    PRECISION_REQUESTED_FIELD_NUMBER: _ClassVar[int]
    PRECISION_NOTE_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    MODEL_FILE_FIELD_NUMBER: _ClassVar[int]
    CUDA_GRAPHS_FIELD_NUMBER: _ClassVar[int]
    LINEAGE_FIELD_NUMBER: _ClassVar[int]
    architecture: str
    max_disparity: int
    activation: str
    precision: str
    weights_id: str
    random_weights: bool
    checkpoint: str
    devices: _containers.RepeatedScalarFieldContainer[str]
    ready: bool
    draining: bool
    workers: _containers.RepeatedCompositeFieldContainer[WorkerInfo]
    batching: BatchingInfo
    limits: LimitsInfo
    warning: str
    precision_requested: str
    precision_note: str
    backend: str
    model_file: str
    cuda_graphs: bool
    lineage: WeightsLineage
    def __init__(self, architecture: _Optional[str] = ..., max_disparity: _Optional[int] = ..., activation: _Optional[str] = ..., precision: _Optional[str] = ..., weights_id: _Optional[str] = ..., random_weights: _Optional[bool] = ..., checkpoint: _Optional[str] = ..., devices: _Optional[_Iterable[str]] = ..., ready: _Optional[bool] = ..., draining: _Optional[bool] = ..., workers: _Optional[_Iterable[_Union[WorkerInfo, _Mapping]]] = ..., batching: _Optional[_Union[BatchingInfo, _Mapping]] = ..., limits: _Optional[_Union[LimitsInfo, _Mapping]] = ..., warning: _Optional[str] = ..., precision_requested: _Optional[str] = ..., precision_note: _Optional[str] = ..., backend: _Optional[str] = ..., model_file: _Optional[str] = ..., cuda_graphs: _Optional[bool] = ..., lineage: _Optional[_Union[WeightsLineage, _Mapping]] = ...) -> None: ...
