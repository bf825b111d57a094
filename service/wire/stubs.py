"""Import point of the generated messages: ``pb`` (``cfnet.v1``) and the service's full name.

The generated ``*_pb2_grpc`` module is not imported here: the server registers byte-level
handlers and the client builds its multicallables, so the untyped generated code stays out of
both (it is there for users of the raw stubs).
"""

from __future__ import annotations

from service.wire.pb.cfnet.v1 import stereo_depth_pb2 as pb

#: Full name of the gRPC service.
SERVICE_NAME: str = pb.DESCRIPTOR.services_by_name["StereoDepthService"].full_name

__all__ = ["SERVICE_NAME", "pb"]
