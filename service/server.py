"""Run the front-end: the engine and the HTTP app in one asyncio loop, with a draining SIGTERM.

Ports: with ``http_port``/``grpc_port`` 0 each server binds a free port itself (no port is
picked, released and bound again, which another process could take in between). HTTP listens at
once (health, readiness, metrics during the warm-up); gRPC binds and listens only once a worker
is first ready, so that a starting or restarted replica refuses gRPC connections, which proxies
and clients retry elsewhere, instead of answering calls UNAVAILABLE inside a response no proxy
can resend. Once both listen, the log says ``listening: HTTP <host>:<port>, gRPC <host>:<port>``
and, with ``port_file``, the same goes into that file as JSON, written atomically (see
:func:`write_port_file`).

Shutdown: SIGTERM (or SIGINT) turns readiness and gRPC health off at once and keeps serving for
``shutdown_delay_s``, so that load balancers, which notice readiness only at their next check,
stop sending before anything is refused. Then the drain refuses new requests; every request the
transports had begun to receive by then is admitted (see :class:`service.engine.Admission`) and
finishes within ``shutdown_grace_s``. A second signal during the delay drains at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import uvicorn

from service.engine import Engine
from service.http_app import create_app
from service.metrics import Metrics
from service.settings import Settings
from service.worker import DEFAULT_PREDICTOR

logger = logging.getLogger(__name__)

EXIT_WORKER_FAILED = 1
EXIT_PORT_FILE_FAILED = 1
EXIT_GRPC_FAILED = 1


def write_port_file(path: Path, ports: dict[str, Any]) -> None:
    """Write ``ports`` as JSON to ``path`` atomically: a reader sees no file or the whole of it.

    The JSON goes to a temporary file beside ``path`` (same file system), is flushed to disk,
    then renamed over ``path``.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(ports, f)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _remove_port_file(path: Path) -> None:
    """Remove our port file at exit, unless another process has written it since."""
    try:
        if json.loads(path.read_text(encoding="utf-8")).get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


class DrainingServer(uvicorn.Server):
    """uvicorn's server whose SIGTERM/SIGINT first turn the engine's readiness off.

    uvicorn then stops listening and waits for the accepted requests to finish. Unlike
    uvicorn's default, the signal is not re-raised afterwards, so a drained shutdown exits 0.
    ``on_listening`` gets uvicorn's listening sockets once it accepts connections.
    """

    def __init__(
        self,
        config: uvicorn.Config,
        on_signal: Callable[[int], None],
        on_listening: Callable[[Sequence[socket.socket]], None],
    ) -> None:
        super().__init__(config)
        self._on_signal = on_signal
        self._on_listening = on_listening

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets=sockets)
        if self.started and not self.should_exit:
            self._on_listening([s for server in self.servers for s in (server.sockets or ())])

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
        logger.info("received %s", signal.Signals(sig).name)
        self._on_signal(sig)

    def stop_serving(self) -> None:
        """uvicorn's own shutdown: stop accepting connections, finish the open ones."""
        super().handle_exit(signal.SIGTERM, None)


async def serve(settings: Settings, *, predictor_module: str = DEFAULT_PREDICTOR) -> int:
    """Start the workers, the HTTP and the gRPC servers; return the process exit code when stopped.

    ``predictor_module`` names the workers' predictor (tests run a numpy fake).
    """
    # Imported here, not at module level: it generates the gRPC stubs from proto/ when they are
    # missing or stale (a fresh clone), which belongs to the start of the server.
    from service.grpc_server import GrpcFrontEnd

    metrics = Metrics()
    exit_code = 0
    server: DrainingServer | None = None

    def stop_with(code: int, message: str) -> None:
        nonlocal exit_code
        logger.critical("stopping: %s", message)
        exit_code = code
        if server is not None:
            server.should_exit = True

    def on_fatal(message: str) -> None:
        stop_with(EXIT_WORKER_FAILED, message)

    engine = Engine(settings, metrics, on_fatal=on_fatal, predictor_module=predictor_module)
    app = create_app(engine, metrics, settings)
    grpc_front = GrpcFrontEnd(engine, metrics, settings)
    grpc_started = False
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
    loop = asyncio.get_running_loop()

    delayed_drain: asyncio.TimerHandle | None = None

    def drain() -> None:
        logger.info("draining")
        engine.begin_drain()
        if grpc_started:
            grpc_front.begin_shutdown()
        assert server is not None
        server.stop_serving()

    def on_signal(sig: int) -> None:
        nonlocal delayed_drain
        if delayed_drain is None and settings.shutdown_delay_s > 0:
            engine.begin_leave()
            logger.info("readiness off; draining in %.1f s", settings.shutdown_delay_s)
            delayed_drain = loop.call_later(settings.shutdown_delay_s, drain)
            return
        if delayed_drain is not None:
            delayed_drain.cancel()
        # The drain (readiness off, admission refused) runs one loop iteration after the signal's
        # handler: a request whose headers uvicorn parsed before the signal (a task created, its
        # first step queued) or a gRPC call that arrived before it then takes its admission first,
        # so every request the server had begun to receive finishes.
        loop.call_soon(drain)

    wrote_port_file = False
    http_port: int | None = None

    def report_ports() -> None:
        """Once both listen: the log line and the port file."""
        nonlocal wrote_port_file
        if http_port is None or not grpc_started:
            return
        logger.info("listening: HTTP %s:%d, gRPC %s:%d", settings.host, http_port, settings.host, grpc_front.port)
        if settings.port_file is None:
            return
        ports = {"pid": os.getpid(), "host": settings.host, "http_port": http_port, "grpc_port": grpc_front.port}
        try:
            write_port_file(settings.port_file, ports)
            wrote_port_file = True
        except OSError as exc:
            stop_with(EXIT_PORT_FILE_FAILED, f"cannot write the port file {settings.port_file}: {exc}")

    def on_listening(http_sockets: Sequence[socket.socket]) -> None:
        nonlocal http_port
        # With a host of several addresses (and port 0) each may get its own port: report the first.
        http_port = int(http_sockets[0].getsockname()[1]) if http_sockets else settings.http_port
        logger.info("HTTP listening on %s:%d; gRPC listens once a worker is ready", settings.host, http_port)
        report_ports()

    grpc_starting: asyncio.Task[None] | None = None

    async def start_grpc() -> None:
        nonlocal grpc_started
        try:
            grpc_front.bind()
            await grpc_front.start()
        except Exception as exc:
            stop_with(EXIT_GRPC_FAILED, f"the gRPC server cannot start: {exc}")
            return
        grpc_started = True
        report_ports()

    def on_engine_change() -> None:
        nonlocal grpc_starting
        if grpc_starting is None and engine.ready:
            grpc_starting = loop.create_task(start_grpc(), name="cfnet-grpc-start")

    server = DrainingServer(config, on_signal=on_signal, on_listening=on_listening)
    engine.add_listener(on_engine_change)
    await engine.start()
    try:
        await server.serve()
    finally:
        try:
            if grpc_starting is not None:
                await grpc_starting
            if grpc_started:
                await grpc_front.stop()
            await engine.shutdown()
        finally:
            # Last: while it drains, the process still listens on what the file says.
            if wrote_port_file and settings.port_file is not None:
                _remove_port_file(settings.port_file)
    return exit_code
