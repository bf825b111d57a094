"""Python clients of the CFNet stereo depth service (gRPC and HTTP, blocking and asyncio).

    from service.client import Frame, StereoClient
    with StereoClient("127.0.0.1:50051") as client:
        result = client.predict(Frame(open("l.png", "rb").read(), open("r.png", "rb").read()))
        result.disparity  # float32 (H, W)

The command line is ``python -m service.client`` (:mod:`service.client.cli`).
"""

from service.client.grpc_client import AsyncStereoClient, StereoClient
from service.client.http_client import AsyncHttpStereoClient, HttpStereoClient
from service.client.types import Frame, StereoClientError, StereoResult

__all__ = [
    "AsyncHttpStereoClient",
    "AsyncStereoClient",
    "Frame",
    "HttpStereoClient",
    "StereoClient",
    "StereoClientError",
    "StereoResult",
]
