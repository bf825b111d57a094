"""Run the front-end: the engine and the HTTP app in one asyncio loop, with a draining SIGTERM."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import Callable, Generator
from types import FrameType

import uvicorn

from service.engine import Engine
from service.http_app import create_app
from service.metrics import Metrics
from service.settings import Settings

logger = logging.getLogger(__name__)

EXIT_WORKER_FAILED = 1


class DrainingServer(uvicorn.Server):
    """uvicorn's server whose SIGTERM/SIGINT first turn the engine's readiness off.

    uvicorn then stops listening and waits for the accepted requests to finish. Unlike
    uvicorn's default, the signal is not re-raised afterwards, so a drained shutdown exits 0.
    """

    def __init__(self, config: uvicorn.Config, on_signal: Callable[[int], None]) -> None:
        super().__init__(config)
        self._on_signal = on_signal

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        loop = asyncio.get_running_loop()
        signals = (signal.SIGINT, signal.SIGTERM)
        for sig in signals:
            loop.add_signal_handler(sig, self.handle_exit, sig, None)
        try:
            yield
        finally:
            for sig in signals:
                loop.remove_signal_handler(sig)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        logger.info("received %s: draining", signal.Signals(sig).name)
        self._on_signal(sig)
        super().handle_exit(sig, frame)


async def serve(settings: Settings) -> int:
    """Start the workers and the HTTP server; return the process exit code when stopped."""
    metrics = Metrics()
    exit_code = 0
    server: DrainingServer | None = None

    def on_fatal(message: str) -> None:
        nonlocal exit_code
        logger.critical("stopping: %s", message)
        exit_code = EXIT_WORKER_FAILED
        if server is not None:
            server.should_exit = True

    engine = Engine(settings, metrics, on_fatal=on_fatal)
    app = create_app(engine, metrics, settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.http_port,
        log_config=None,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=int(settings.shutdown_grace_s),
        server_header=False,
    )
    server = DrainingServer(config, on_signal=lambda sig: engine.begin_drain())
    await engine.start()
    try:
        await server.serve()
    finally:
        await engine.shutdown()
    return exit_code
