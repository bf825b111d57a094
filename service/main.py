"""Entry point of ``python -m service``."""

from __future__ import annotations

import asyncio
import logging
import sys
from collections.abc import Sequence

from pydantic import ValidationError

from service.logs import configure_logging
from service.server import serve
from service.settings import load_settings

logger = logging.getLogger("service")

EXIT_BAD_SETTINGS = 2


def main(argv: Sequence[str] | None = None) -> int:
    """Parse the settings (flags over ``CFNET_*`` environment), then serve until stopped."""
    try:
        settings = load_settings(sys.argv[1:] if argv is None else argv)
    except ValidationError as exc:
        configure_logging("info", "text")
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            logger.error("bad setting%s: %s", f" {loc}" if loc else "", err["msg"])
        return EXIT_BAD_SETTINGS
    configure_logging(settings.log_level, settings.log_format)
    logger.info(
        "starting: http %s:%d, devices %s, checkpoint %s, max_disparity %s, batch <= %d, wait <= %.1f ms, queue %d",
        settings.host,
        settings.http_port,
        ",".join(settings.devices),
        settings.checkpoint or "none (random weights)",
        settings.max_disparity or "from the checkpoint",
        settings.max_batch_size,
        settings.max_wait_ms,
        settings.queue_size,
    )
    return asyncio.run(serve(settings))
