"""The generated stubs' former import path, kept because docs/grpc_api.md named it.

The stubs live in :mod:`service.wire.pb` (committed, see :mod:`service.wire.proto_gen`); this
package only makes ``from service.pb.cfnet.v1 import stereo_depth_pb2, stereo_depth_pb2_grpc``
name the same module objects (one descriptor pool entry, not two). New code imports
``service.wire.stubs`` or ``service.wire.pb``.
"""

from __future__ import annotations

import sys

from service.wire.pb import cfnet
from service.wire.pb.cfnet import v1
from service.wire.pb.cfnet.v1 import stereo_depth_pb2, stereo_depth_pb2_grpc

for _name, _module in (
    ("cfnet", cfnet),
    ("cfnet.v1", v1),
    ("cfnet.v1.stereo_depth_pb2", stereo_depth_pb2),
    ("cfnet.v1.stereo_depth_pb2_grpc", stereo_depth_pb2_grpc),
):
    sys.modules[f"{__name__}.{_name}"] = _module
