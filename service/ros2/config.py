"""The node's configuration: typed, frozen, built from its ROS parameters when the node is
configured, and again (validated first) whenever a parameter is set.

Every parameter, its type, default, range and when a change takes effect (``docs/ros2.md`` has
the table; :data:`PARAMETERS` is the one list, which the node's descriptors, its parameter
callback and the shipped ``cfnet_stereo.yaml`` follow):

* **live**: from the next frame (thresholds, masks, timeouts, in-flight, pairing, diagnostics);
  a change of the pairing options drops the pairs waiting for their camera_info;
* **reconnect**: the service link reconnects with it (the target, TLS): checked first, a
  setting that cannot work (a missing CA file) is refused with the reason;
* **resubscribe**: the inputs are subscribed again (the image transport);
* **start**: read-only, set at start (``--ros-args -p`` or a params file).

``queue_size`` is live for the pairing; the inputs' QoS depth takes it when they are first
subscribed (``qos_overrides.<topic>.subscription.depth`` overrides it, read-only).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

from cfnet_recordings.pairing import SyncConfig

TRANSPORTS = ("raw", "compressed")


class Apply(str, Enum):
    """When a changed parameter takes effect (the module's list)."""

    LIVE = "live"
    RECONNECT = "reconnect"
    RESUBSCRIBE = "resubscribe"
    START = "start"


@dataclass(frozen=True)
class Parameter:
    """One ROS parameter: its default (whose type is the parameter's), what it is for (with
    its unit), when a change applies, and its inclusive range or its choices, if any."""

    name: str
    default: bool | int | float | str
    description: str
    apply: Apply
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()


PARAMETERS: tuple[Parameter, ...] = (
    Parameter("target", "127.0.0.1:50051", "gRPC target of the service: host:port, dns:///name:port or "
              "ipv4:a:p,b:p", Apply.RECONNECT),
    Parameter("plaintext", False, "no TLS (a local or in-cluster service)", Apply.RECONNECT),
    Parameter("ca_file", "", "CA bundle of the service's certificate ('': CFNET_CLIENT_CA, else the system's)",
              Apply.RECONNECT),
    Parameter("cert_file", "", "client certificate for mutual TLS ('': CFNET_CLIENT_CERT)", Apply.RECONNECT),
    Parameter("key_file", "", "client key for mutual TLS ('': CFNET_CLIENT_KEY)", Apply.RECONNECT),
    Parameter("server_name", "", "name to check in the server certificate ('': the target's host)", Apply.RECONNECT),
    Parameter("timeout", 0.0, "per-frame deadline at the service, s (0: none)", Apply.LIVE, 0.0, 3600.0),
    Parameter("max_in_flight", 2, "frames sent to the service and not yet answered", Apply.LIVE, 1, 16),
    Parameter("reconnect_max_backoff", 10.0, "longest wait between reconnection attempts, s", Apply.LIVE, 0.1, 600.0),
    Parameter("max_uncertainty", 0.0, "px: depth and points NaN where the uncertainty is above it (0: no limit)",
              Apply.LIVE, 0.0, 1000.0),
    Parameter("mask_disparity", False, "also mark pixels above max_uncertainty invalid in DisparityImage",
              Apply.LIVE),
    Parameter("max_age", 0.0, "s: an answer whose image stamp is older than this (node clock) when it comes back "
              "is dropped, not published late (0: no limit)", Apply.LIVE, 0.0, 60.0),
    Parameter("approximate_sync", False, "pair left and right by the nearest stamp within slop (else equal stamps)",
              Apply.LIVE),
    Parameter("slop", 0.01, "s: the largest stamp difference of a pair, and of an image and its camera_info, "
              "with approximate_sync", Apply.LIVE, 0.0, 1.0),
    Parameter("queue_size", 5, "unmatched images kept per side; the inputs' QoS depth when first subscribed",
              Apply.LIVE, 1, 100),
    Parameter("camera_info_wait", 0.1, "s (node clock) a pair waits for camera_info sent after its images",
              Apply.LIVE, 0.0, 10.0),
    Parameter("image_transport", "raw", "raw (sensor_msgs/Image) or compressed (<image>/compressed)",
              Apply.RESUBSCRIBE, choices=TRANSPORTS),
    Parameter("diagnostics_period", 1.0, "s (node clock) between /diagnostics messages", Apply.LIVE, 0.05, 60.0),
    Parameter("unavailable_after", 1.0, "s (wall time) a frame may wait for its answer before depth_status says "
              "depth is unavailable", Apply.LIVE, 0.1, 60.0),
    Parameter("autostart", True, "configure and activate at start; false: wait for a lifecycle manager",
              Apply.START),
)  # fmt: skip
#: ROS parameter name -> default (its type is the default's type).
DEFAULTS: dict[str, Any] = {p.name: p.default for p in PARAMETERS}
BY_NAME: dict[str, Parameter] = {p.name: p for p in PARAMETERS}


@dataclass(frozen=True)
class ServiceConfig:
    """How the node reaches the service (the arguments of :class:`service.client.AsyncStereoClient`).

    Empty TLS settings (None) fall back to the client's ``CFNET_CLIENT_*`` environment variables.
    ``timeout_s``: the frame's ``timeout_s`` at the service (None: none). ``max_in_flight``:
    frames sent on the stream and not yet answered; newer pairs wait in a one-slot mailbox
    that keeps only the newest. Reconnection waits ``reconnect_initial_s``, doubling up to
    ``reconnect_max_s``.
    """

    target: str = "127.0.0.1:50051"
    plaintext: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    server_name: str | None = None
    timeout_s: float | None = None
    max_in_flight: int = 2
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0
    connect_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if not self.target:
            raise ValueError("target must name the service (host:port, dns:///name:port or ipv4:a:p,b:p)")
        if self.max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {self.max_in_flight}")
        if not 0 < self.reconnect_initial_s <= self.reconnect_max_s:
            raise ValueError("reconnect backoff: 0 < initial <= reconnect_max_backoff")

    def client_arguments(self) -> dict[str, Any]:
        """Keyword arguments of ``AsyncStereoClient(target, **...)``."""
        return {
            "plaintext": self.plaintext,
            "ca_file": self.ca_file,
            "cert_file": self.cert_file,
            "key_file": self.key_file,
            "server_name": self.server_name,
        }

    def connection(self) -> tuple[Any, ...]:
        """What a connection is made of (target and TLS): a change of it reconnects."""
        return (self.target, self.plaintext, self.ca_file, self.cert_file, self.key_file, self.server_name)


@dataclass(frozen=True)
class OutputConfig:
    """What the outputs mark invalid and drop: ``max_uncertainty`` px (None: no limit) for depth
    and points, and with ``mask_disparity`` for the DisparityImage too (below ``min_disparity``);
    ``max_age_s``: answers whose image stamp is older than this when they come back are dropped
    (None: no limit)."""

    max_uncertainty: float | None = None
    mask_disparity: bool = False
    max_age_s: float | None = None

    def __post_init__(self) -> None:
        if self.max_uncertainty is not None and self.max_uncertainty <= 0:
            raise ValueError(f"max_uncertainty must be > 0 px (or unset), got {self.max_uncertainty}")
        if self.max_age_s is not None and self.max_age_s <= 0:
            raise ValueError(f"max_age must be > 0 s (or unset), got {self.max_age_s}")


@dataclass(frozen=True)
class NodeConfig:
    """The whole node: service, pairing, outputs, input transport, diagnostics period (s), how
    long an answer may take before depth counts as unavailable (s), and whether it starts active."""

    service: ServiceConfig = field(default_factory=ServiceConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    image_transport: str = "raw"
    diagnostics_period_s: float = 1.0
    unavailable_after_s: float = 1.0
    autostart: bool = True

    def __post_init__(self) -> None:
        if self.image_transport not in TRANSPORTS:
            raise ValueError(f"image_transport must be one of {', '.join(TRANSPORTS)}, got {self.image_transport!r}")
        if self.diagnostics_period_s <= 0:
            raise ValueError(f"diagnostics_period must be > 0 s, got {self.diagnostics_period_s}")
        if self.unavailable_after_s <= 0:
            raise ValueError(f"unavailable_after must be > 0 s, got {self.unavailable_after_s}")


def _optional_str(value: Any) -> str | None:
    return str(value) if value else None


def _positive_or_none(value: Any) -> float | None:
    return float(value) if float(value) > 0 else None


def _check(parameter: Parameter, value: Any) -> None:
    """ValueError naming the parameter when ``value`` is of another type or out of its range."""
    default = parameter.default
    expected: tuple[type, ...] = (int, float) if isinstance(default, float) else (type(default),)
    if not isinstance(value, expected) or (isinstance(value, bool) and not isinstance(default, bool)):
        raise ValueError(f"parameter {parameter.name} must be a {type(default).__name__}, got {value!r}")
    low, high = parameter.low, parameter.high
    if low is not None and high is not None and isinstance(value, int | float) and not low <= value <= high:
        raise ValueError(f"parameter {parameter.name} must be in [{low:g}, {high:g}], got {value!r}")
    if parameter.choices and value not in parameter.choices:
        raise ValueError(f"{parameter.name} must be one of {', '.join(parameter.choices)}, got {value!r}")


def config_from_parameters(values: Mapping[str, Any]) -> NodeConfig:
    """The :class:`NodeConfig` of parameter values (missing ones take :data:`PARAMETERS`' defaults).

    Raises ValueError naming the parameter when a value is out of range or of the wrong type."""
    unknown = set(values) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
    v = {**DEFAULTS, **values}
    for parameter in PARAMETERS:
        _check(parameter, v[parameter.name])
    initial = min(0.5, float(v["reconnect_max_backoff"]))
    return NodeConfig(
        service=ServiceConfig(
            target=str(v["target"]),
            plaintext=bool(v["plaintext"]),
            ca_file=_optional_str(v["ca_file"]),
            cert_file=_optional_str(v["cert_file"]),
            key_file=_optional_str(v["key_file"]),
            server_name=_optional_str(v["server_name"]),
            timeout_s=_positive_or_none(v["timeout"]),
            max_in_flight=int(v["max_in_flight"]),
            reconnect_initial_s=initial,
            reconnect_max_s=float(v["reconnect_max_backoff"]),
        ),
        sync=SyncConfig(
            approximate=bool(v["approximate_sync"]),
            slop_s=float(v["slop"]),
            queue_size=int(v["queue_size"]),
            camera_info_wait_s=float(v["camera_info_wait"]),
        ),
        output=OutputConfig(
            max_uncertainty=_positive_or_none(v["max_uncertainty"]),
            mask_disparity=bool(v["mask_disparity"]),
            max_age_s=_positive_or_none(v["max_age"]),
        ),
        image_transport=str(v["image_transport"]),
        diagnostics_period_s=float(v["diagnostics_period"]),
        unavailable_after_s=float(v["unavailable_after"]),
        autostart=bool(v["autostart"]),
    )


def describe(config: NodeConfig) -> str:
    """One line with the configuration, for the log (TLS files named, never read)."""
    parts = []
    for section in (config.service, config.sync, config.output):
        parts += [f"{f.name}={getattr(section, f.name)!r}" for f in fields(section)]
    parts += [f"image_transport={config.image_transport!r}", f"unavailable_after_s={config.unavailable_after_s!r}"]
    return ", ".join(parts)
