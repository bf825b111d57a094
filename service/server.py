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
from service.worker import DEFAULT_PREDICTOR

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


async def serve(settings: Settings, *, predictor_module: str = DEFAULT_PREDICTOR) -> int:
    """Start the workers, the HTTP and the gRPC servers; return the process exit code when stopped.

    ``predictor_module`` names the workers' predictor (tests run a numpy fake).
    """
    # Imported here, not at module level: it generates the gRPC stubs from proto/ when they are
    # missing or stale (a fresh clone), which belongs to the start of the server.
    from service.grpc_server import create_grpc_server

    metrics = Metrics()
    exit_code = 0
    server: DrainingServer | None = None

    def on_fatal(message: str) -> None:
        nonlocal exit_code
        logger.critical("stopping: %s", message)
        exit_code = EXIT_WORKER_FAILED
        if server is not None:
            server.should_exit = True

    engine = Engine(settings, metrics, on_fatal=on_fatal, predictor_module=predictor_module)
    app = create_app(engine, metrics, settings)
    grpc_front, _ = await create_grpc_server(engine, metrics, settings)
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
    def on_signal(sig: int) -> None:
        engine.begin_drain()
        grpc_front.begin_shutdown()

    server = DrainingServer(config, on_signal=on_signal)
    await engine.start()
    await grpc_front.start()
    try:
        await server.serve()
    finally:
        await grpc_front.stop()
        await engine.shutdown()
    return exit_code
