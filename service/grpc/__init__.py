"""The gRPC front-end (``cfnet.v1.StereoDepthService``), split at its seams.

* :mod:`~service.grpc.server` - :class:`GrpcFrontEnd`: lifecycle and health, the methods;
* :mod:`~service.grpc.admission` - the interceptor that admits an inference call on arrival;
* :mod:`~service.grpc.edge` - the per-call scope: request id, status mapping, metrics, access log;
* :mod:`~service.grpc.frames` - one frame: parse, decode, infer, answer;
* :mod:`~service.grpc.stream` - the window of a streaming call;
* :mod:`~service.grpc.builders` - the protobuf answers; :mod:`~service.grpc.images` - the server's
  checks of a frame's images.
"""

from service.grpc.server import GrpcFrontEnd, server_options

__all__ = ["GrpcFrontEnd", "server_options"]
