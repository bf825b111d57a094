"""The wire contract shared by the server and the robot's client (``cfnet.v1``, ``proto/``).

* :mod:`service.wire.pb` - the generated stubs, committed (:mod:`service.wire.proto_gen` makes
  them; ``make lint`` checks they match ``proto/``), so importing them never runs protoc;
* :mod:`service.wire.stubs` - ``pb`` (the messages) and ``SERVICE_NAME``;
* :mod:`service.wire.messages` - numpy arrays to and from ``Map``, ``Mask`` and ``Image`` messages;
* :mod:`service.wire.encoders` - the files both sides write: KITTI png16, npz, JSON arrays, preview.

It imports the standard library, numpy, Pillow and protobuf, and nothing else of ours (an
import-linter contract in ``make lint``): the client and the server meet only here.
"""
