"""gRPC clients of ``cfnet.v1.StereoDepthService``: :class:`AsyncStereoClient` (grpc.aio) and
:class:`StereoClient` (blocking), with TLS/mTLS, per-call balancing over replicas, retries of
UNAVAILABLE, and the message limits and keepalive robots need.

A target is ``host:port``, ``dns:///name:port`` (every address the name resolves to, e.g. the
pods behind a headless Kubernetes Service) or ``ipv4:10.0.0.1:50051,10.0.0.2:50051``; with the
``round_robin`` policy each call goes to the next ready address.
"""

from __future__ import annotations

import json
import os
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator, Sequence
from typing import Any

import grpc

from service.client.messages import message_dict, result_from_message, serialize, stream_request
from service.client.tls import TlsConfig, client_certificate_error, handshake_error
from service.client.types import Frame, StereoClientError, StereoResult
from service.wire.messages import request_bytes
from service.wire.stubs import SERVICE_NAME, pb

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
#: Attempts of a unary call on UNAVAILABLE (gRPC caps a retry policy at 5).
DEFAULT_MAX_ATTEMPTS = 3
LOAD_BALANCING_POLICIES = ("round_robin", "pick_first")


def service_config(max_attempts: int = DEFAULT_MAX_ATTEMPTS, load_balancing: str = "round_robin") -> dict[str, Any]:
    """The channel's service config: the load-balancing policy and (``max_attempts`` > 1) a retry
    policy for UNAVAILABLE and CANCELLED on the unary methods, with exponential back-off and
    jitter (gRPC waits a random time up to 0.5 s, 1 s, 2 s, ... before attempt 2, 3, 4, ...).
    Predict is a pure function of its request, so a retry on another replica is safe; a stream is
    never retried once it started. CANCELLED is what a replica's gRPC server gives a call that
    reached it in the instant its stop began (after the drain, grpc cancels what it has not
    matched yet); the client itself never cancels a unary call (its deadline is
    DEADLINE_EXCEEDED, which is not retried), so a CANCELLED status came from the server."""
    if load_balancing not in LOAD_BALANCING_POLICIES:
        raise ValueError(f"load_balancing must be one of {', '.join(LOAD_BALANCING_POLICIES)}, got {load_balancing!r}")
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    config: dict[str, Any] = {"loadBalancingConfig": [{load_balancing: {}}]}
    if max_attempts > 1:
        config["methodConfig"] = [
            {
                "name": [{"service": SERVICE_NAME, "method": m} for m in ("Predict", "GetModelInfo")],
                "retryPolicy": {
                    "maxAttempts": min(max_attempts, 5),
                    "initialBackoff": "0.5s",
                    "maxBackoff": "10s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE", "CANCELLED"],
                },
            }
        ]
    return config


def channel_options(
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    keepalive_time_s: float = 20.0,
    keepalive_timeout_s: float = 10.0,
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
    load_balancing: str = "round_robin",
) -> list[tuple[str, Any]]:
    """Channel arguments: message limits, keepalive pings that detect a dead Wi-Fi link within
    ``keepalive_time_s + keepalive_timeout_s``, and the :func:`service_config` (balancing,
    retries of UNAVAILABLE and server-side CANCELLED for the unary methods)."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", int(keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.enable_retries", 1),
        # A retried call replays its request from this buffer (default 256 KiB, less than one
        # stereo pair): with a smaller one a big request would silently not be retried.
        ("grpc.per_rpc_retry_buffer_size", max_message_bytes),
        ("grpc.service_config", json.dumps(service_config(max_attempts, load_balancing))),
    ]


def target_host(target: str) -> str:
    """The host a gRPC target names (the first address of a list), for messages."""
    rest = target
    if rest.startswith("dns://"):
        rest = rest[len("dns://") :].split("/", 1)[-1]
    for prefix in ("dns:", "ipv4:", "ipv6:"):
        if rest.startswith(prefix):
            rest = rest[len(prefix) :]
    rest = rest.split(",")[0]
    if rest.startswith("["):
        return rest[1 : rest.find("]")]
    host, sep, port = rest.rpartition(":")
    return host if sep and port.isdigit() else rest


def _channel_setup(
    target: str,
    *,
    plaintext: bool,
    ca_file: str | os.PathLike[str] | None,
    cert_file: str | os.PathLike[str] | None,
    key_file: str | os.PathLike[str] | None,
    server_name: str | None,
    max_attempts: int,
    load_balancing: str,
    options: dict[str, Any],
) -> tuple[TlsConfig | None, list[tuple[str, Any]]]:
    tls = TlsConfig.resolve(
        plaintext=plaintext, ca_file=ca_file, cert_file=cert_file, key_file=key_file, server_name=server_name
    )
    args = channel_options(max_attempts=max_attempts, load_balancing=load_balancing, **options)
    return tls, args + (tls.grpc_options() if tls is not None else [])


def client_error(error: grpc.RpcError, tls: TlsConfig | None = None, target: str = "") -> StereoClientError:
    """:class:`StereoClientError` of a failed call (status, ``cfnet-error``, ``retry-after-s``);
    a :class:`~service.client.types.StereoTlsError` naming the cause when the TLS handshake
    failed or the edge refused the client certificate."""
    code = error.code() if hasattr(error, "code") else None
    trailers = dict(error.trailing_metadata() or ()) if hasattr(error, "trailing_metadata") else {}
    details = str(error.details() if hasattr(error, "details") else error)
    retry = trailers.get("retry-after-s")
    if "cfnet-error" not in trailers:  # not an answer of the service itself: maybe TLS
        if code == grpc.StatusCode.UNAUTHENTICATED and "certificate" in details.lower():
            return client_certificate_error(code.name, details, tls)
        if code == grpc.StatusCode.UNAVAILABLE and tls is not None:
            tls_error = handshake_error(code.name, details, tls, target_host(target))
            if tls_error is not None:
                return tls_error
    return StereoClientError(
        code=code.name if code is not None else "UNKNOWN",
        reason=str(trailers.get("cfnet-error", "")),
        message=details,
        retry_after_s=float(retry) if retry else 0.0,
    )


def _call_metadata(request_id: str | None) -> Sequence[tuple[str, str]] | None:
    return None if not request_id else (("x-request-id", request_id),)


def _method(name: str) -> str:
    return f"/{SERVICE_NAME}/{name}"


def _bind(c: Any) -> tuple[Any, Any, Any, Any]:
    """The four RPCs of ``cfnet.v1.StereoDepthService`` on a sync or asyncio channel (same API)."""
    return (
        c.unary_unary(
            _method("Predict"), request_serializer=serialize,
            response_deserializer=pb.PredictResponse.FromString,
        ),
        c.stream_unary(
            _method("PredictSequence"), request_serializer=serialize,
            response_deserializer=pb.PredictSequenceResponse.FromString,
        ),
        c.stream_stream(
            _method("StreamPredict"), request_serializer=serialize,
            response_deserializer=pb.StreamPredictResponse.FromString,
        ),
        c.unary_unary(
            _method("GetModelInfo"), request_serializer=pb.GetModelInfoRequest.SerializeToString,
            response_deserializer=pb.GetModelInfoResponse.FromString,
        ),
    )  # fmt: skip


class _ChannelClient:
    """The channel of a client: target, TLS or plaintext, balancing, retries, the bound RPCs.

    ``target``: ``host:port``, ``dns:///name:port`` or ``ipv4:a:p,b:p`` (see the module). TLS
    unless ``plaintext=True``; ``ca_file``, ``cert_file`` + ``key_file`` (mutual TLS) and
    ``server_name`` default to ``CFNET_CLIENT_CA``, ``CFNET_CLIENT_CERT``, ``CFNET_CLIENT_KEY``
    and ``CFNET_CLIENT_SERVER_NAME`` (:mod:`service.client.tls`; a bad setting raises
    :class:`~service.client.types.TlsConfigError` here). ``max_attempts``: attempts of a unary
    call on UNAVAILABLE (1: no retries). ``load_balancing``: ``round_robin`` (per call over
    every address of the target) or ``pick_first``. ``options``: :func:`channel_options`
    (``max_message_bytes``, ``keepalive_time_s``, ``keepalive_timeout_s``).
    """

    #: ``grpc`` (blocking) or ``grpc.aio``: where the channel constructors come from
    _grpc: Any = grpc

    def __init__(
        self,
        target: str,
        *,
        plaintext: bool = False,
        ca_file: str | os.PathLike[str] | None = None,
        cert_file: str | os.PathLike[str] | None = None,
        key_file: str | os.PathLike[str] | None = None,
        server_name: str | None = None,
        max_attempts: int = DEFAULT_MAX_ATTEMPTS,
        load_balancing: str = "round_robin",
        **options: Any,
    ) -> None:
        self.target = target
        self.tls, args = _channel_setup(
            target, plaintext=plaintext, ca_file=ca_file, cert_file=cert_file, key_file=key_file,
            server_name=server_name, max_attempts=max_attempts, load_balancing=load_balancing, options=options,
        )  # fmt: skip
        if self.tls is None:
            self.channel = self._grpc.insecure_channel(target, options=args)
        else:
            self.channel = self._grpc.secure_channel(target, self.tls.grpc_credentials(), options=args)
        self._predict, self._sequence, self._stream, self._model = _bind(self.channel)

    def _error(self, exc: grpc.RpcError) -> StereoClientError:
        return client_error(exc, self.tls, self.target)


class AsyncStereoClient(_ChannelClient):
    """asyncio client over one long-lived channel; use ``async with`` or :meth:`close`.

    Arguments: see :class:`_ChannelClient` (the same as :class:`StereoClient`).
    """

    _grpc = grpc.aio

    async def __aenter__(self) -> AsyncStereoClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self.channel.close()

    async def predict(
        self, frame: Frame, *, timeout: float | None = None, request_id: str | None = None
    ) -> StereoResult:
        """One pair; raises :class:`StereoClientError` with the call's status on failure."""
        try:
            response = await self._predict(
                request_bytes(pb.PredictRequest(), frame), timeout=timeout, metadata=_call_metadata(request_id)
            )
        except grpc.RpcError as exc:
            raise self._error(exc) from exc
        return result_from_message(response.result)

    async def predict_sequence(
        self, frames: Iterable[Frame] | AsyncIterable[Frame], *, timeout: float | None = None
    ) -> list[StereoResult]:
        """Upload every frame; one result per frame, in order (failed frames as error results)."""

        async def requests() -> AsyncIterator[Any]:
            async for frame in _aiter(frames):
                yield request_bytes(pb.PredictSequenceRequest(), frame)

        try:
            response = await self._sequence(requests(), timeout=timeout)
        except grpc.RpcError as exc:
            raise await self._stream_error(exc, answered=False) from exc
        return [result_from_message(r) for r in response.results]

    async def stream_predict(
        self, frames: Iterable[Frame] | AsyncIterable[Frame], *, timeout: float | None = None
    ) -> AsyncIterator[StereoResult]:
        """Stream frames and yield one result per frame, in order, as they come."""

        async def requests() -> AsyncIterator[Any]:
            async for frame in _aiter(frames):
                yield stream_request(frame)

        call = self._stream(requests(), timeout=timeout)
        answered = False
        try:
            async for response in call:
                answered = True
                yield result_from_message(response.result)
        except grpc.RpcError as exc:
            raise await self._stream_error(exc, answered) from exc
        finally:
            call.cancel()

    async def _stream_error(self, exc: grpc.RpcError, answered: bool) -> StereoClientError:
        """The error of a failed streaming call, with the status grpc.aio can lose.

        When the server (or the edge: a missing client certificate, a draining replica) ends a
        stream before its first answer while a request is being written, grpc.aio reports
        ``INTERNAL: Internal error from Core`` instead of the server's status (grpc/grpc#36066:
        the failed write overwrites it; the blocking API keeps it). Then a unary GetModelInfo on the
        same channel tells why: its own error (UNAUTHENTICATED with the certificate's cause,
        UNAVAILABLE, ...) is raised; if it succeeds the server is up and refused the stream itself,
        reported as a retryable UNAVAILABLE ``stream_refused``.
        """
        error = self._error(exc)
        lost = error.code == "INTERNAL" and not error.reason and "Internal error from Core" in error.message
        if answered or not lost:
            return error
        try:
            await self._model(pb.GetModelInfoRequest(), timeout=10.0)
        except grpc.RpcError as probe:
            return self._error(probe)
        return StereoClientError(
            code="UNAVAILABLE",
            reason="stream_refused",
            message=f"{self.target} ended the stream before its first answer (its status was lost: grpc/grpc#36066)",
        )

    async def model_info(self, *, timeout: float | None = 10.0) -> dict[str, Any]:
        """The GetModelInfo document as a dict (the fields of GET /v1/model)."""
        try:
            response = await self._model(pb.GetModelInfoRequest(), timeout=timeout)
        except grpc.RpcError as exc:
            raise self._error(exc) from exc
        return message_dict(response)


class StereoClient(_ChannelClient):
    """Blocking client over one long-lived channel; use ``with`` or :meth:`close`.

    Arguments: see :class:`_ChannelClient` (the same as :class:`AsyncStereoClient`).
    """

    def __enter__(self) -> StereoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def predict(self, frame: Frame, *, timeout: float | None = None, request_id: str | None = None) -> StereoResult:
        try:
            response = self._predict(
                request_bytes(pb.PredictRequest(), frame), timeout=timeout, metadata=_call_metadata(request_id)
            )
        except grpc.RpcError as exc:
            raise self._error(exc) from exc
        return result_from_message(response.result)

    def predict_sequence(self, frames: Iterable[Frame], *, timeout: float | None = None) -> list[StereoResult]:
        requests = (request_bytes(pb.PredictSequenceRequest(), f) for f in frames)
        try:
            response = self._sequence(requests, timeout=timeout)
        except grpc.RpcError as exc:
            raise self._error(exc) from exc
        return [result_from_message(r) for r in response.results]

    def stream_predict(self, frames: Iterable[Frame], *, timeout: float | None = None) -> Iterator[StereoResult]:
        requests = (stream_request(f) for f in frames)
        call = self._stream(requests, timeout=timeout)
        try:
            for response in call:
                yield result_from_message(response.result)
        except grpc.RpcError as exc:
            raise self._error(exc) from exc
        finally:
            call.cancel()

    def model_info(self, *, timeout: float | None = 10.0) -> dict[str, Any]:
        try:
            response = self._model(pb.GetModelInfoRequest(), timeout=timeout)
        except grpc.RpcError as exc:
            raise self._error(exc) from exc
        return message_dict(response)


async def _aiter(frames: Iterable[Frame] | AsyncIterable[Frame]) -> AsyncIterator[Frame]:
    if isinstance(frames, AsyncIterable):
        async for frame in frames:
            yield frame
    else:
        for frame in frames:
            yield frame
