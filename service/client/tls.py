"""TLS and mutual TLS of the clients: settings, credentials, and errors that name their cause.

A client speaks TLS unless plaintext is asked for (``plaintext=True`` for gRPC, an ``http://``
URL for HTTP). The four settings come from the client's arguments or, when an argument is
None, from the environment:

==============================  ==========================================================
``CFNET_CLIENT_CA``             PEM bundle of the CA(s) that sign the server certificate
                                (unset: the system trust store)
``CFNET_CLIENT_CERT``           the robot's client certificate (PEM; mutual TLS)
``CFNET_CLIENT_KEY``            its private key (PEM)
``CFNET_CLIENT_SERVER_NAME``    the name to check in the server certificate and send as SNI,
                                instead of the host of the target/URL (e.g. connecting by IP)
==============================  ==========================================================

Files are read once, when the client is made. A failed handshake or a refused client
certificate becomes a :class:`~service.client.types.StereoTlsError` whose ``reason`` says why
(:data:`~service.client.types.TLS_REASONS`): for a refusal the client looks at its own
certificate (none configured, expired, not yet valid, else not accepted by the edge's CA).
"""

from __future__ import annotations

import os
import re
import ssl
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from service.client.types import StereoTlsError, TlsConfigError

ENV_CA = "CFNET_CLIENT_CA"
ENV_CERT = "CFNET_CLIENT_CERT"
ENV_KEY = "CFNET_CLIENT_KEY"
ENV_SERVER_NAME = "CFNET_CLIENT_SERVER_NAME"
#: (argument, environment variable, command-line flag) of each setting, for messages.
_SETTINGS = (
    ("ca_file", ENV_CA, "--ca"),
    ("cert_file", ENV_CERT, "--cert"),
    ("key_file", ENV_KEY, "--key"),
    ("server_name", ENV_SERVER_NAME, "--server-name"),
)
_PEM_CERT = re.compile(rb"-----BEGIN CERTIFICATE-----\s+[A-Za-z0-9+/=\s]+?-----END CERTIFICATE-----")
_PEM_KEY = re.compile(rb"-----BEGIN [A-Z ]*PRIVATE KEY-----")


@dataclass(frozen=True)
class TlsConfig:
    """What a TLS client trusts and presents; the PEM bytes are read by :meth:`resolve`."""

    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None
    server_name: str | None = None
    #: Where each setting came from ("ca_file" or "CFNET_CLIENT_CA=..."), for error messages.
    origins: Mapping[str, str] = field(default_factory=dict, compare=False, repr=False)
    ca_pem: bytes | None = field(default=None, compare=False, repr=False)
    cert_pem: bytes | None = field(default=None, compare=False, repr=False)
    key_pem: bytes | None = field(default=None, compare=False, repr=False)

    @classmethod
    def resolve(
        cls,
        *,
        plaintext: bool = False,
        ca_file: str | os.PathLike[str] | None = None,
        cert_file: str | os.PathLike[str] | None = None,
        key_file: str | os.PathLike[str] | None = None,
        server_name: str | None = None,
        environ: Mapping[str, str] | None = None,
    ) -> TlsConfig | None:
        """The settings of one client: arguments first, then ``CFNET_CLIENT_*``; None for plaintext.

        Raises :class:`TlsConfigError` when a file is missing, unreadable or not PEM, when a
        certificate comes without its key (or the reverse), when they do not match, and when
        a TLS argument is given together with plaintext (the environment is then ignored: a
        robot may talk plaintext to a local server and TLS to the fleet).
        """
        given = {"ca_file": ca_file, "cert_file": cert_file, "key_file": key_file, "server_name": server_name}
        if plaintext:
            named = [name for name, value in given.items() if value is not None]
            if named:
                raise TlsConfigError(
                    f"{', '.join(named)} given for a plaintext connection: drop them, or use TLS "
                    "(no plaintext=True / --insecure for gRPC, an https:// URL for HTTP)"
                )
            return None
        env = os.environ if environ is None else environ
        values: dict[str, str | None] = {}
        origins: dict[str, str] = {}
        for name, variable, _flag in _SETTINGS:
            value = given[name]
            if value is not None:
                values[name], origins[name] = os.fspath(value), name
            elif env.get(variable):
                values[name], origins[name] = env[variable], f"{variable}={env[variable]}"
            else:
                values[name] = None
        config = cls(
            ca_file=Path(values["ca_file"]) if values["ca_file"] else None,
            cert_file=Path(values["cert_file"]) if values["cert_file"] else None,
            key_file=Path(values["key_file"]) if values["key_file"] else None,
            server_name=values["server_name"] or None,
            origins=origins,
        )
        return config._loaded()

    def origin(self, name: str) -> str:
        return self.origins.get(name, name)

    def _read(self, name: str) -> bytes | None:
        path: Path | None = getattr(self, name)
        if path is None:
            return None
        try:
            return path.read_bytes()
        except OSError as exc:
            raise TlsConfigError(f"{self.origin(name)}: cannot read {path}: {exc.strerror or exc}") from exc

    def _loaded(self) -> TlsConfig:
        ca, cert, key = self._read("ca_file"), self._read("cert_file"), self._read("key_file")
        if ca is not None and not _PEM_CERT.search(ca):
            raise TlsConfigError(f"{self.origin('ca_file')}: {self.ca_file} holds no PEM certificate")
        if (cert is None) != (key is None):
            have, missing = ("cert_file", "key_file") if key is None else ("key_file", "cert_file")
            flags = {name: (variable, flag) for name, variable, flag in _SETTINGS}
            raise TlsConfigError(
                f"{self.origin(have)} is set but {missing} is not: mutual TLS needs both "
                f"(argument {missing}, {flags[missing][0]} or {flags[missing][1]})"
            )
        if cert is not None and key is not None:
            if not _PEM_CERT.search(cert):
                raise TlsConfigError(f"{self.origin('cert_file')}: {self.cert_file} holds no PEM certificate")
            if not _PEM_KEY.search(key):
                raise TlsConfigError(f"{self.origin('key_file')}: {self.key_file} holds no PEM private key")
            try:  # the same check OpenSSL makes before a handshake, here with a clear message
                ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_cert_chain(str(self.cert_file), str(self.key_file))
            except ssl.SSLError as exc:
                raise TlsConfigError(
                    f"{self.origin('key_file')} does not match {self.origin('cert_file')} "
                    f"(or cannot be loaded): {exc.reason or exc}"
                ) from exc
        return TlsConfig(self.ca_file, self.cert_file, self.key_file, self.server_name, self.origins, ca, cert, key)

    # ------------------------------------------------------------------ per transport

    def ssl_context(self) -> ssl.SSLContext:
        """For HTTP (httpx): verify the server against ``ca_file`` (else the system store),
        check its name, present the client certificate when one is set."""
        context = ssl.create_default_context(cafile=str(self.ca_file) if self.ca_file else None)
        if self.cert_file is not None and self.key_file is not None:
            context.load_cert_chain(str(self.cert_file), str(self.key_file))
        return context

    def grpc_credentials(self) -> Any:
        """``grpc.ChannelCredentials``: the CA bundle (else the system store, as for HTTP),
        and the client certificate chain and key when set."""
        import grpc

        roots = self.ca_pem if self.ca_pem is not None else _system_roots()
        return grpc.ssl_channel_credentials(roots, self.key_pem, self.cert_pem)

    def grpc_options(self) -> list[tuple[str, Any]]:
        return [("grpc.ssl_target_name_override", self.server_name)] if self.server_name else []

    def describe_ca(self) -> str:
        return f"{self.ca_file} ({self.origin('ca_file')})" if self.ca_file else "the system trust store"


def _system_roots() -> bytes | None:
    """The system's CA bundle (what ``ssl.create_default_context()`` trusts), else None (gRPC's own)."""
    paths = ssl.get_default_verify_paths()
    for candidate in (paths.cafile, paths.openssl_cafile):
        if candidate and os.path.isfile(candidate):
            try:
                return Path(candidate).read_bytes()
            except OSError:
                continue
    return None


# ----------------------------------------------------------------------------- certificates


def _tlv(data: bytes, offset: int) -> tuple[int, int, int]:
    """(tag, start of the value, end of the value) of the DER element at ``offset``."""
    tag, length = data[offset], data[offset + 1]
    start = offset + 2
    if length & 0x80:
        count = length & 0x7F
        length = int.from_bytes(data[start : start + count], "big")
        start += count
    return tag, start, start + length


def _children(data: bytes, start: int, end: int) -> list[tuple[int, int, int]]:
    out = []
    while start < end:
        element = _tlv(data, start)
        out.append(element)
        start = element[2]
    return out


def _der_time(tag: int, raw: bytes) -> datetime:
    text = raw.decode("ascii").rstrip("Z")
    if tag == 0x17:  # UTCTime: YYMMDDHHMMSS, years 1950-2049 (RFC 5280)
        year = int(text[:2])
        text = f"{1900 + year if year >= 50 else 2000 + year}{text[2:]}"
    return datetime.strptime(text[:14], "%Y%m%d%H%M%S").replace(tzinfo=timezone.utc)


def certificate_validity(pem: bytes) -> tuple[datetime, datetime]:
    """(notBefore, notAfter) in UTC of the first certificate of a PEM file.

    A few lines of DER instead of a crypto dependency: Certificate → tbsCertificate →
    [version], serialNumber, signature, issuer, validity.
    """
    match = _PEM_CERT.search(pem)
    if match is None:
        raise ValueError("no PEM certificate")
    der = ssl.PEM_cert_to_DER_cert(match.group(0).decode("ascii"))
    _, cert_start, cert_end = _tlv(der, 0)
    _, tbs_start, tbs_end = _children(der, cert_start, cert_end)[0]
    fields = _children(der, tbs_start, tbs_end)
    first = 1 if fields[0][0] == 0xA0 else 0  # explicit [0] version
    _, v_start, v_end = fields[first + 3]
    (b_tag, b_start, b_end), (a_tag, a_start, a_end) = _children(der, v_start, v_end)
    return _der_time(b_tag, der[b_start:b_end]), _der_time(a_tag, der[a_start:a_end])


# ----------------------------------------------------------------------------- errors

#: Substrings of OpenSSL/BoringSSL and gRPC messages, lower case, and the cause they name.
#: TLS alerts the server sends about the client's certificate come first.
_CAUSES = (
    ("certificate_required", "client_certificate_required"),
    ("alert_unknown_ca", "client_certificate_rejected"),
    ("alert_bad_certificate", "client_certificate_rejected"),
    ("alert_certificate_unknown", "client_certificate_rejected"),
    ("alert_certificate_revoked", "client_certificate_rejected"),
    ("alert_certificate_expired", "client_certificate_expired"),
    ("hostname verification", "hostname_mismatch"),
    ("hostname mismatch", "hostname_mismatch"),
    ("not in peer certificate", "hostname_mismatch"),
    ("certificate has expired", "server_certificate_expired"),
    ("certificate is not yet valid", "server_certificate_not_yet_valid"),
    ("unable to get local issuer certificate", "unknown_ca"),
    ("unable to get issuer certificate", "unknown_ca"),
    ("self signed certificate", "unknown_ca"),
    ("self-signed certificate", "unknown_ca"),
    ("unable to verify the first certificate", "unknown_ca"),
    ("wrong_version_number", "not_tls"),
    ("wrong version number", "not_tls"),
    ("packet_length_too_long", "not_tls"),
    ("http_request", "not_tls"),
    ("certificate_verify_failed", "server_certificate_rejected"),
    ("certificate verify failed", "server_certificate_rejected"),
    ("handshake", "tls_handshake_failed"),
)
#: OpenSSL's X509_V_ERR_* codes of ssl.SSLCertVerificationError.
_VERIFY_CODES = {
    2: "unknown_ca",  # unable to get issuer certificate
    9: "server_certificate_not_yet_valid",
    10: "server_certificate_expired",
    18: "unknown_ca",  # self-signed certificate
    19: "unknown_ca",  # self-signed certificate in chain
    20: "unknown_ca",  # unable to get local issuer certificate
    21: "unknown_ca",  # unable to verify the first certificate
    62: "hostname_mismatch",
}


def cause_of(text: str) -> str | None:
    """The TLS cause a TLS library's message names, or None when it is not about TLS."""
    lowered = text.lower()
    for needle, cause in _CAUSES:
        if needle in lowered:
            return cause
    return None


def _explain(cause: str, tls: TlsConfig | None, host: str) -> str:
    name = tls.server_name if tls is not None and tls.server_name else host
    return {
        "unknown_ca": (
            f"the server certificate is not signed by a CA this client trusts ({tls.describe_ca() if tls else '?'}): "
            f"give the fleet CA with ca_file, {ENV_CA} or --ca"
        ),
        "hostname_mismatch": (
            f"the server certificate does not name {name!r}: connect by a name it lists, or set the expected "
            f"name with server_name, {ENV_SERVER_NAME} or --server-name"
        ),
        "server_certificate_expired": "the server certificate has expired: the edge needs a renewed certificate",
        "server_certificate_not_yet_valid": (
            "the server certificate is not valid yet: check this computer's clock (and the edge's certificate)"
        ),
        "server_certificate_rejected": "the server certificate did not verify",
        "not_tls": (
            "the server does not speak TLS: for a plaintext server use plaintext=True or --insecure (gRPC), "
            "or an http:// URL (HTTP)"
        ),
        "tls_handshake_failed": "the TLS handshake failed",
    }.get(cause, cause.replace("_", " "))


def handshake_error(code: str, detail: str, tls: TlsConfig | None, host: str) -> StereoTlsError | None:
    """A :class:`StereoTlsError` for a failed connection whose message names a TLS cause."""
    cause = cause_of(detail)
    if cause is None:
        return None
    if cause.startswith("client_certificate"):
        return client_certificate_error(code, detail, tls)
    return StereoTlsError(code, cause, f"{_explain(cause, tls, host)} [{detail.strip()}]")


def ssl_exception_error(exc: BaseException, tls: TlsConfig | None, host: str) -> StereoTlsError | None:
    """The :class:`StereoTlsError` of an exception chain holding an ``ssl`` error (httpx)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, ssl.SSLCertVerificationError):
            cause = _VERIFY_CODES.get(int(current.verify_code or 0)) or cause_of(str(current.verify_message))
            cause = cause or "server_certificate_rejected"
            return StereoTlsError("TLS", cause, f"{_explain(cause, tls, host)} [{current.verify_message}]")
        if isinstance(current, ssl.SSLError):
            return handshake_error("TLS", str(current), tls, host) or StereoTlsError(
                "TLS", "tls_handshake_failed", f"the TLS handshake failed [{current}]"
            )
        current = current.__cause__ or current.__context__
    return None


def client_certificate_error(code: str, detail: str, tls: TlsConfig | None) -> StereoTlsError:
    """The edge refused this client's certificate (mutual TLS, at the HTTP/gRPC level as nginx
    does, or with a TLS alert): say which of the robot's own facts explains it: none
    configured, expired, not yet valid, else not accepted (another CA, revoked)."""
    if tls is None or tls.cert_pem is None:
        return StereoTlsError(
            code,
            "client_certificate_required",
            f"the server requires a client certificate and none is configured: set cert_file and key_file, "
            f"{ENV_CERT} and {ENV_KEY}, or --cert and --key [{detail}]",
        )
    where = f"{tls.cert_file} ({tls.origin('cert_file')})"
    try:
        not_before, not_after = certificate_validity(tls.cert_pem)
    except (ValueError, IndexError) as exc:  # a certificate OpenSSL loaded but this reader cannot parse
        return StereoTlsError(
            code, "client_certificate_rejected", f"the server refused the client certificate {where} ({exc}) [{detail}]"
        )
    now = datetime.now(timezone.utc)
    if now > not_after:
        return StereoTlsError(
            code,
            "client_certificate_expired",
            f"the client certificate {where} expired on {not_after:%Y-%m-%d %H:%M} UTC: it needs renewing [{detail}]",
        )
    if now < not_before:
        return StereoTlsError(
            code,
            "client_certificate_not_yet_valid",
            f"the client certificate {where} is valid only from {not_before:%Y-%m-%d %H:%M} UTC: "
            f"check this computer's clock [{detail}]",
        )
    return StereoTlsError(
        code,
        "client_certificate_rejected",
        f"the server refused the client certificate {where} (valid until {not_after:%Y-%m-%d} UTC): "
        f"it is not signed by the CA the edge trusts, or it was revoked [{detail}]",
    )
