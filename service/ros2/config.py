"""The node's configuration: typed, frozen, built once from its ROS parameters in ``main``.

Every parameter, its type and default (``docs/ros2.md`` has the table):

==========================  ========  ==================  ==============================================
parameter                   type      default             what
==========================  ========  ==================  ==============================================
``target``                  string    ``127.0.0.1:50051`` gRPC target: ``host:port``, ``dns:///name:port``,
                                                          ``ipv4:a:p,b:p``
``plaintext``               bool      false               no TLS (a local or in-cluster service)
``ca_file``                 string    ""                  CA bundle ("": ``CFNET_CLIENT_CA``, else system)
``cert_file``, ``key_file`` string    ""                  mutual TLS ("": ``CFNET_CLIENT_CERT``/``_KEY``)
``server_name``             string    ""                  name to check in the server certificate
``timeout``                 double    0.0                 per-frame deadline at the service, s (0: none)
``max_in_flight``           int       2                   frames sent and not yet answered
``reconnect_max_backoff``   double    10.0                longest wait between reconnection attempts, s
``max_uncertainty``         double    0.0                 px; depth and points NaN above it (0: no limit)
``mask_disparity``          bool      false               also mark such pixels invalid in DisparityImage
``approximate_sync``        bool      false               pair by nearest stamp within ``slop``
``slop``                    double    0.01                s, for ``approximate_sync``
``queue_size``              int       5                   unmatched images kept per side; input QoS depth
``camera_info_wait``        double    0.1                 s a pair waits for its camera_info
``image_transport``         string    ``raw``             ``raw`` (Image) or ``compressed`` (CompressedImage)
``diagnostics_period``      double    1.0                 s between ``/diagnostics`` messages
==========================  ========  ==================  ==============================================
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from cfnet_recordings.pairing import SyncConfig

TRANSPORTS = ("raw", "compressed")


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


@dataclass(frozen=True)
class OutputConfig:
    """What the outputs mark invalid: ``max_uncertainty`` px (None: no limit) for depth and
    points, and with ``mask_disparity`` for the DisparityImage too (below ``min_disparity``)."""

    max_uncertainty: float | None = None
    mask_disparity: bool = False

    def __post_init__(self) -> None:
        if self.max_uncertainty is not None and self.max_uncertainty <= 0:
            raise ValueError(f"max_uncertainty must be > 0 px (or unset), got {self.max_uncertainty}")


@dataclass(frozen=True)
class NodeConfig:
    """The whole node: service, pairing, outputs, input transport, diagnostics period (s)."""

    service: ServiceConfig = field(default_factory=ServiceConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    image_transport: str = "raw"
    diagnostics_period_s: float = 1.0

    def __post_init__(self) -> None:
        if self.image_transport not in TRANSPORTS:
            raise ValueError(f"image_transport must be one of {', '.join(TRANSPORTS)}, got {self.image_transport!r}")
        if self.diagnostics_period_s <= 0:
            raise ValueError(f"diagnostics_period must be > 0 s, got {self.diagnostics_period_s}")


#: ROS parameter name -> default (its type is the default's type).
PARAMETERS: dict[str, Any] = {
    "target": "127.0.0.1:50051",
    "plaintext": False,
    "ca_file": "",
    "cert_file": "",
    "key_file": "",
    "server_name": "",
    "timeout": 0.0,
    "max_in_flight": 2,
    "reconnect_max_backoff": 10.0,
    "max_uncertainty": 0.0,
    "mask_disparity": False,
    "approximate_sync": False,
    "slop": 0.01,
    "queue_size": 5,
    "camera_info_wait": 0.1,
    "image_transport": "raw",
    "diagnostics_period": 1.0,
}


def _optional_str(value: Any) -> str | None:
    return str(value) if value else None


def _positive_or_none(value: Any) -> float | None:
    return float(value) if float(value) > 0 else None


def config_from_parameters(values: Mapping[str, Any]) -> NodeConfig:
    """The :class:`NodeConfig` of parameter values (missing ones take :data:`PARAMETERS`' defaults).

    Raises ValueError naming the parameter when a value is out of range or of the wrong type."""
    unknown = set(values) - set(PARAMETERS)
    if unknown:
        raise ValueError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
    v = {**PARAMETERS, **values}
    for name, default in PARAMETERS.items():
        expected: tuple[type, ...] = (int, float) if isinstance(default, float) else (type(default),)
        if not isinstance(v[name], expected) or (isinstance(v[name], bool) and not isinstance(default, bool)):
            raise ValueError(f"parameter {name} must be a {type(default).__name__}, got {v[name]!r}")
    initial = min(0.5, float(v["reconnect_max_backoff"]))  # <= 0 is refused by ServiceConfig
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
            max_uncertainty=_positive_or_none(v["max_uncertainty"]), mask_disparity=bool(v["mask_disparity"])
        ),
        image_transport=str(v["image_transport"]),
        diagnostics_period_s=float(v["diagnostics_period"]),
    )


def declare_parameters(declare: Callable[[str, Any], Any]) -> dict[str, Any]:
    """Declare every parameter with ``declare(name, default)`` (``Node.declare_parameter``) and
    return their values (an override given with ``--ros-args -p name:=value`` wins)."""
    return {name: declare(name, default).value for name, default in PARAMETERS.items()}


def describe(config: NodeConfig) -> str:
    """One line with the configuration, for the start-up log (TLS files named, never read)."""
    parts = []
    for section in (config.service, config.sync, config.output):
        parts += [f"{f.name}={getattr(section, f.name)!r}" for f in fields(section)]
    parts += [f"image_transport={config.image_transport!r}"]
    return ", ".join(parts)
