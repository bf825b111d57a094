"""Python clients of the CFNet stereo depth service (gRPC and HTTP, blocking and asyncio).

    from service.client import Frame, StereoClient
    with StereoClient("edge.example:443", ca_file="fleet-ca.crt", cert_file="robot.crt", key_file="robot.key") as c:
        result = c.predict(Frame(open("l.png", "rb").read(), open("r.png", "rb").read()))
        result.disparity  # float32 (H, W)

TLS (:mod:`service.client.tls`, with ``CFNET_CLIENT_*`` defaults) unless asked for plaintext:
``StereoClient("127.0.0.1:50051", plaintext=True)``, ``HttpStereoClient("http://...")``.
The command line is ``python -m service.client`` (:mod:`service.client.cli`). The package
imports neither torch nor the server (its install is ``pip install 'cfnet-service[client]'``).
"""

from service.client.grpc_client import AsyncStereoClient, StereoClient
from service.client.http_client import AsyncHttpStereoClient, HttpStereoClient
from service.client.tls import TlsConfig
from service.client.types import (
    Frame,
    ResultMetadata,
    StereoClientError,
    StereoResult,
    StereoTlsError,
    Timings,
    TlsConfigError,
)

__all__ = [
    "AsyncHttpStereoClient",
    "AsyncStereoClient",
    "Frame",
    "HttpStereoClient",
    "ResultMetadata",
    "StereoClient",
    "StereoClientError",
    "StereoResult",
    "StereoTlsError",
    "Timings",
    "TlsConfig",
    "TlsConfigError",
]
