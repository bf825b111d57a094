"""Run the front-end: the engine, the HTTP app and the gRPC server in one asyncio loop, as one lifecycle.

:class:`Lifecycle` holds the states the process goes through, in this order only:
``starting`` (workers loading; HTTP listens for health, readiness and metrics) -> ``serving``
(a worker got ready once: gRPC listens too) -> ``leaving`` (a signal came: readiness off, still
serving for ``shutdown_delay_s``) -> ``draining`` (new requests refused, admitted ones finish within
``shutdown_grace_s``) -> ``stopped``. A signal while starting skips ``serving``; a worker that
cannot start stops the process from any state (exit code 1).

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
import enum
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
from service.grpc import GrpcFrontEnd
from service.http import create_app
from service.metrics import Metrics
from service.settings import Settings
from service.workers.spec import DEFAULT_PREDICTOR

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


class State(enum.Enum):
    """The process's lifecycle (see the module docstring); it only moves forward."""

    STARTING = "starting"
    SERVING = "serving"
    LEAVING = "leaving"
    DRAINING = "draining"
    STOPPED = "stopped"


class Lifecycle:
    """The engine, the HTTP and the gRPC servers of one process, from start to exit code.

    Build it inside the running event loop, then ``await lifecycle.run()``.
    ``predictor_module`` names the workers' predictor (tests run a numpy fake).
    """

    def __init__(self, settings: Settings, *, predictor_module: str = DEFAULT_PREDICTOR) -> None:
        self.settings = settings
        self.state = State.STARTING
        self.exit_code = 0
        self.metrics = Metrics()
        self._loop = asyncio.get_running_loop()
        self.engine = Engine(settings, self.metrics, on_fatal=self._on_fatal, predictor_module=predictor_module)
        self.grpc = GrpcFrontEnd(self.engine, self.metrics, settings)
        config = uvicorn.Config(
            create_app(self.engine, self.metrics, settings),
            host=settings.host,
            port=settings.http_port,
            log_config=None,
            access_log=False,
            lifespan="on",
            timeout_graceful_shutdown=int(settings.shutdown_grace_s),
            server_header=False,
        )
        self.http = DrainingServer(config, on_signal=self._on_signal, on_listening=self._on_http_listening)
        self._http_port: int | None = None
        self._grpc_starting: asyncio.Task[None] | None = None
        self._grpc_started = False
        self._delayed_drain: asyncio.TimerHandle | None = None
        self._wrote_port_file = False

    def _move(self, state: State) -> None:
        logger.info("lifecycle: %s -> %s", self.state.value, state.value)
        self.state = state

    # ------------------------------------------------------------------ run

    async def run(self) -> int:
        """Serve until a signal's drain (or a fatal error) ends it; returns the process's exit code."""
        self.engine.add_listener(self._on_engine_change)
        await self.engine.start()
        try:
            await self.http.serve()
        finally:
            try:
                if self._grpc_starting is not None:
                    await self._grpc_starting
                if self.state is not State.DRAINING:  # a fatal error: the drain of the shutdown below
                    self._move(State.DRAINING)
                if self._grpc_started:
                    await self.grpc.stop()
                await self.engine.shutdown()
            finally:
                # Last: while it drains, the process still listens on what the file says.
                if self._wrote_port_file and self.settings.port_file is not None:
                    _remove_port_file(self.settings.port_file)
                self._move(State.STOPPED)
        return self.exit_code

    def _stop_with(self, code: int, message: str) -> None:
        logger.critical("stopping: %s", message)
        self.exit_code = code
        self.http.should_exit = True

    def _on_fatal(self, message: str) -> None:
        self._stop_with(EXIT_WORKER_FAILED, message)

    # ------------------------------------------------------------------ starting -> serving

    def _on_engine_change(self) -> None:
        if self._grpc_starting is None and self.engine.ready:
            self._grpc_starting = self._loop.create_task(self._start_grpc(), name="cfnet-grpc-start")

    async def _start_grpc(self) -> None:
        try:
            self.grpc.bind()
            await self.grpc.start()
        except Exception as exc:
            self._stop_with(EXIT_GRPC_FAILED, f"the gRPC server cannot start: {exc}")
            return
        self._grpc_started = True
        if self.state is State.STARTING:
            self._move(State.SERVING)
        self._report_ports()

    def _on_http_listening(self, http_sockets: Sequence[socket.socket]) -> None:
        # With a host of several addresses (and port 0) each may get its own port: report the first.
        self._http_port = int(http_sockets[0].getsockname()[1]) if http_sockets else self.settings.http_port
        logger.info("HTTP listening on %s:%d; gRPC listens once a worker is ready", self.settings.host, self._http_port)
        self._report_ports()

    def _report_ports(self) -> None:
        """Once both listen: the log line and the port file."""
        s = self.settings
        if self._http_port is None or not self._grpc_started:
            return
        logger.info("listening: HTTP %s:%d, gRPC %s:%d", s.host, self._http_port, s.host, self.grpc.port)
        if s.port_file is None:
            return
        ports = {"pid": os.getpid(), "host": s.host, "http_port": self._http_port, "grpc_port": self.grpc.port}
        try:
            write_port_file(s.port_file, ports)
            self._wrote_port_file = True
        except OSError as exc:
            self._stop_with(EXIT_PORT_FILE_FAILED, f"cannot write the port file {s.port_file}: {exc}")

    # ------------------------------------------------------------------ leaving -> draining

    def _on_signal(self, sig: int) -> None:
        if self._delayed_drain is None and self.settings.shutdown_delay_s > 0:
            self._move(State.LEAVING)
            self.engine.begin_leave()
            logger.info("readiness off; draining in %.1f s", self.settings.shutdown_delay_s)
            self._delayed_drain = self._loop.call_later(self.settings.shutdown_delay_s, self._drain)
            return
        if self._delayed_drain is not None:
            self._delayed_drain.cancel()
        # The drain (readiness off, admission refused) runs one loop iteration after the signal's
        # handler: a request whose headers uvicorn parsed before the signal (a task created, its
        # first step queued) or a gRPC call that arrived before it then takes its admission first,
        # so every request the server had begun to receive finishes.
        self._loop.call_soon(self._drain)

    def _drain(self) -> None:
        if self.state is State.DRAINING:
            return
        self._move(State.DRAINING)
        self.engine.begin_drain()
        if self._grpc_started:
            self.grpc.begin_shutdown()
        self.http.stop_serving()


async def serve(settings: Settings, *, predictor_module: str = DEFAULT_PREDICTOR) -> int:
    """Start the workers, the HTTP and the gRPC servers; return the process exit code when stopped.

    ``predictor_module`` names the workers' predictor (tests run a numpy fake).
    """
    return await Lifecycle(settings, predictor_module=predictor_module).run()
