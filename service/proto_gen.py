"""``python -m service.proto_gen``: the command the docs and the image build name for the stubs'
generator, which lives in the wire package (:mod:`service.wire.proto_gen`)."""

from __future__ import annotations

import sys

from service.wire.proto_gen import main

if __name__ == "__main__":
    sys.exit(main())
