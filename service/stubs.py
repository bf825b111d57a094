"""Import point of the generated gRPC stubs: generates them first when missing or stale.

``from service.stubs import pb`` works in a fresh clone (with grpcio-tools installed) and after
an edit of ``proto/``; see :mod:`service.proto_gen`. The generated ``*_pb2_grpc`` module is not
used (the server registers byte-level handlers, the client builds its multicallables), so the
untyped generated code stays out of the type check.
"""

from __future__ import annotations

from service.proto_gen import ensure_stubs

ensure_stubs()

from service.pb.cfnet.v1 import stereo_depth_pb2 as pb  # noqa: E402

#: Full name of the gRPC service.
SERVICE_NAME: str = pb.DESCRIPTOR.services_by_name["StereoDepthService"].full_name

__all__ = ["SERVICE_NAME", "pb"]
