"""``python -m tests.service.fakes.server``: the real front-end (HTTP and gRPC, settings from the
``CFNET_*`` environment and flags) over worker processes running the numpy fake predictor.

The gRPC behaviour tests use it: a worker process, shared memory, batching, supervision and
both transports are the real ones, but a "forward pass" takes ``CFNET_FAKE_DELAY_S`` and its
maps identify the pair exactly (see :mod:`tests.service.fakes.predictor`).
"""

from __future__ import annotations

import asyncio
import sys

from service.logs import configure_logging
from service.server import serve
from service.settings import load_settings

FAKE_PREDICTOR = "tests.service.fakes.predictor"


def main() -> int:
    settings = load_settings(sys.argv[1:])
    configure_logging(settings.log_level, settings.log_format)
    return asyncio.run(serve(settings, predictor_module=FAKE_PREDICTOR))


if __name__ == "__main__":
    sys.exit(main())
