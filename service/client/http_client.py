"""HTTP clients of ``POST /disparity`` returning the same :class:`StereoResult` as the gRPC ones.

The URL's scheme decides: ``https://`` speaks TLS (the settings of :mod:`service.client.tls`,
with their ``CFNET_CLIENT_*`` defaults), ``http://`` plaintext.
"""

from __future__ import annotations

import io
import os
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

from service.client.tls import TlsConfig, client_certificate_error, ssl_exception_error
from service.client.types import Frame, ResultMetadata, StereoClientError, StereoResult, Timings
from service.wire.messages import ImageInput


def _file(image: ImageInput, name: str) -> tuple[str, bytes, str]:
    if isinstance(image, bytes | bytearray | memoryview):
        return (name, bytes(image), "application/octet-stream")
    array = np.asarray(image, dtype=np.uint8)
    return (f"{name}.png", _png(array), "image/png")


def _png(array: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(array.squeeze() if array.ndim == 3 and array.shape[2] == 1 else array).save(buffer, format="PNG")
    return buffer.getvalue()


def _form(frame: Frame) -> tuple[dict[str, tuple[str, bytes, str]], dict[str, str]]:
    files = {"left": _file(frame.left, "left"), "right": _file(frame.right, "right")}
    data = {"format": "npz"}
    for name in ("focal_px", "baseline_m", "max_uncertainty", "timeout_s"):
        value = getattr(frame, name)
        if value is not None:
            data[name] = repr(float(value))
    return files, data


def _error_body(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        body = None
    return body if isinstance(body, dict) else {"error": "", "detail": response.text[:200]}


def _status_error(response: httpx.Response, tls: TlsConfig | None) -> StereoClientError:
    """The error of a non-2xx answer: the service's (or the edge's) ``{error, detail}``."""
    body = _error_body(response)
    code = f"HTTP {response.status_code}"
    reason, detail = str(body.get("error", "")), str(body.get("detail", ""))
    # The repository's edge answers 403 {"error": "client_certificate_required"}; a stock nginx
    # answers 400 "No required SSL certificate was sent" / "The SSL certificate error".
    refused = reason.startswith("client_certificate") or (
        response.status_code == 400 and "ssl certificate" in response.text.lower()
    )
    if response.status_code in (400, 403) and refused:
        return client_certificate_error(code, f"{reason}: {detail}" if reason else detail, tls)
    retry = response.headers.get("retry-after")
    return StereoClientError(code=code, reason=reason, message=detail, retry_after_s=float(retry) if retry else 0.0)


def _result(frame: Frame, response: httpx.Response, tls: TlsConfig | None) -> StereoResult:
    if response.status_code != 200:
        raise _status_error(response, tls)
    with np.load(io.BytesIO(response.content)) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return StereoResult(
        frame_id=frame.frame_id,
        index=0,
        status="ok",
        disparity=arrays["disparity"],
        uncertainty=arrays["uncertainty"],
        depth=arrays.get("depth"),
        valid=arrays.get("valid"),
        metadata=_metadata(response.headers),
    )


def _metadata(h: httpx.Headers) -> ResultMetadata:
    """:class:`ResultMetadata` of an answer's ``X-CFNet-*`` headers (and its ``X-Request-ID``)."""
    width, _, height = h.get("x-cfnet-image-size", "0x0").partition("x")
    return ResultMetadata(
        request_id=h.get("x-request-id", ""),
        height=int(height or 0),
        width=int(width or 0),
        weights_id=h.get("x-cfnet-weights-id", ""),
        random_weights=h.get("x-cfnet-random-weights") == "true",
        device=h.get("x-cfnet-device", ""),
        batch_size=int(h.get("x-cfnet-batch-size", "0")),
        batch_id=int(h.get("x-cfnet-batch-id", "0")),
        timings=Timings(
            queue_wait_s=float(h.get("x-cfnet-queue-wait-s", "0")),
            inference_s=float(h.get("x-cfnet-inference-s", "0")),
            ipc_s=float(h.get("x-cfnet-ipc-s", "0")),
            total_s=float(h.get("x-cfnet-total-s", "0")),
        ),
        warning=h.get("x-cfnet-warning", ""),
    )


class _Base:
    """What both HTTP clients share: the URL, TLS, the httpx client, how a transport failure is reported.

    ``url`` like ``https://edge.example:8443`` or ``http://127.0.0.1:8080``. ``ca_file``,
    ``cert_file`` + ``key_file`` (mutual TLS) and ``server_name`` are the TLS settings of an
    https:// URL, defaulting to ``CFNET_CLIENT_*`` (:mod:`service.client.tls`). Failures raise
    :class:`StereoClientError` (a :class:`~service.client.types.StereoTlsError` for TLS);
    ``timeout_s`` bounds each request.
    """

    #: ``httpx.Client`` or ``httpx.AsyncClient``
    _httpx: Any = httpx.Client

    def __init__(
        self,
        url: str,
        *,
        ca_file: str | os.PathLike[str] | None = None,
        cert_file: str | os.PathLike[str] | None = None,
        key_file: str | os.PathLike[str] | None = None,
        server_name: str | None = None,
        timeout_s: float = 120.0,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"the URL must be http://HOST[:PORT] or https://HOST[:PORT], got {url!r}")
        self.url = url
        self.host = parts.hostname
        self.tls = TlsConfig.resolve(
            plaintext=parts.scheme == "http",
            ca_file=ca_file,
            cert_file=cert_file,
            key_file=key_file,
            server_name=server_name,
        )
        self.verify: Any = self.tls.ssl_context() if self.tls is not None else True
        #: httpcore's SNI and certificate name override, per request.
        self.extensions = {"sni_hostname": self.tls.server_name} if self.tls and self.tls.server_name else None
        self.client = self._httpx(base_url=url, timeout=timeout_s, verify=self.verify)

    def _transport_error(self, exc: httpx.TransportError) -> StereoClientError:
        tls_error = ssl_exception_error(exc, self.tls, self.host) if self.tls is not None else None
        if tls_error is not None:
            return tls_error
        code = "TIMEOUT" if isinstance(exc, httpx.TimeoutException) else "UNAVAILABLE"
        return StereoClientError(code, type(exc).__name__, f"{self.url}: {exc}")

    def _info(self, response: httpx.Response) -> dict[str, Any]:
        if response.status_code != 200:
            raise _status_error(response, self.tls)
        return dict(response.json())


class HttpStereoClient(_Base):
    """Blocking HTTP client (httpx); arguments: see :class:`_Base`."""

    client: httpx.Client

    def __enter__(self) -> HttpStereoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.client.close()

    def predict(self, frame: Frame) -> StereoResult:
        files, data = _form(frame)
        try:
            response = self.client.post("/disparity", files=files, data=data, extensions=self.extensions)
        except httpx.TransportError as exc:
            raise self._transport_error(exc) from exc
        return _result(frame, response, self.tls)

    def model_info(self) -> dict[str, Any]:
        try:
            response = self.client.get("/v1/model", extensions=self.extensions)
        except httpx.TransportError as exc:
            raise self._transport_error(exc) from exc
        return self._info(response)


class AsyncHttpStereoClient(_Base):
    """asyncio HTTP client (httpx); arguments: see :class:`_Base` (as :class:`HttpStereoClient`)."""

    _httpx = httpx.AsyncClient
    client: httpx.AsyncClient

    async def __aenter__(self) -> AsyncHttpStereoClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self.client.aclose()

    async def predict(self, frame: Frame) -> StereoResult:
        files, data = _form(frame)
        try:
            response = await self.client.post("/disparity", files=files, data=data, extensions=self.extensions)
        except httpx.TransportError as exc:
            raise self._transport_error(exc) from exc
        return _result(frame, response, self.tls)

    async def model_info(self) -> dict[str, Any]:
        try:
            response = await self.client.get("/v1/model", extensions=self.extensions)
        except httpx.TransportError as exc:
            raise self._transport_error(exc) from exc
        return self._info(response)
