"""What the client's TLS tests need: a fleet PKI (made with the repository's make-dev-certs.sh,
plus out-of-date certificates from ``openssl ca``), the repository's nginx edge in front of a
service on 127.0.0.1, and a bare TLS listener with a chosen certificate."""

from __future__ import annotations

import os
import shutil
import socket
import ssl
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from tests.deploy.support import load_render
from tests.service.helpers import REPO, free_port

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None)
OPENSSL = shutil.which("openssl")
MAKE_CERTS = REPO / "deploy" / "certs" / "make-dev-certs.sh"
#: A DNS name in the edge's certificate besides localhost/127.0.0.1 (for the server-name override).
EDGE_NAME = "edge.fleet.internal"

_CA_CONFIG = """\
[ ca ]
default_ca = fleet
[ fleet ]
database = {dir}/index.txt
serial = {dir}/serial
new_certs_dir = {dir}
default_md = sha256
policy = any
unique_subject = no
copy_extensions = none
[ any ]
commonName = supplied
organizationName = optional
organizationalUnitName = optional
[ client ]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature
extendedKeyUsage = clientAuth
[ server ]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature,keyEncipherment
extendedKeyUsage = serverAuth
subjectAltName = DNS:localhost,IP:127.0.0.1
"""


@dataclass(frozen=True)
class KeyPair:
    cert: Path
    key: Path


@dataclass(frozen=True)
class FleetCerts:
    """The fleet CA, the edge's server certificate, robot certificates (good, expired, not yet
    valid), and a foreign CA with its own robot ("intruder")."""

    root: Path
    ca: Path
    server: KeyPair
    robot: KeyPair
    expired_robot: KeyPair
    future_robot: KeyPair
    expired_server: KeyPair
    other_ca: Path
    intruder: KeyPair


def _run(*argv: str | Path) -> None:
    done = subprocess.run([str(a) for a in argv], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, argv))} failed:\n{done.stdout}{done.stderr}")


def _signed(fleet: Path, work: Path, name: str, extension: str, start: str, end: str) -> KeyPair:
    """A certificate from the fleet CA valid from ``start`` to ``end`` (openssl ca -startdate/-enddate:
    the way to make one that is already expired or not yet valid)."""
    key, csr, cert = work / f"{name}.key", work / f"{name}.csr", work / f"{name}.crt"
    _run(OPENSSL or "openssl", "ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", key)
    _run(OPENSSL or "openssl", "req", "-new", "-key", key, "-subj", f"/O=CFNet fleet/CN={name}", "-out", csr)
    _run(
        OPENSSL or "openssl", "ca", "-batch", "-config", work / "ca.cnf", "-cert", fleet / "ca.crt",
        "-keyfile", fleet / "ca.key", "-in", csr, "-out", cert, "-startdate", start, "-enddate", end,
        "-extensions", extension, "-notext",
    )  # fmt: skip
    return KeyPair(cert, key)


def make_fleet_certs(root: Path) -> FleetCerts:
    fleet, other, work = root / "fleet", root / "other", root / "ca"
    _run("bash", MAKE_CERTS, "-o", fleet, "-n", EDGE_NAME, "-r", "robot-001")
    _run("bash", MAKE_CERTS, "-o", other, "-r", "intruder")
    work.mkdir(parents=True)
    (work / "index.txt").write_text("")
    (work / "serial").write_text("1000\n")
    (work / "ca.cnf").write_text(_CA_CONFIG.format(dir=work))
    return FleetCerts(
        root=root,
        ca=fleet / "ca.crt",
        server=KeyPair(fleet / "server.crt", fleet / "server.key"),
        robot=KeyPair(fleet / "robot-001.crt", fleet / "robot-001.key"),
        expired_robot=_signed(fleet, work, "robot-expired", "client", "20200101000000Z", "20200201000000Z"),
        future_robot=_signed(fleet, work, "robot-future", "client", "20900101000000Z", "20910101000000Z"),
        expired_server=_signed(fleet, work, "server-expired", "server", "20200101000000Z", "20200201000000Z"),
        other_ca=other / "ca.crt",
        intruder=KeyPair(other / "intruder.crt", other / "intruder.key"),
    )


class NginxEdge:
    """The repository's nginx configuration (deploy/render.py) on 127.0.0.1 in front of one
    service, with mutual TLS on or off; stopped by its PID."""

    def __init__(self, certs: Path, http_upstream: str, grpc_upstream: str, *, mtls: bool = True) -> None:
        assert NGINX is not None
        render = load_render()
        # nginx's workers run as an unprivileged user when the tests run as root: a readable prefix.
        self.dir = Path(tempfile.mkdtemp(prefix="cfnet-client-nginx-"))
        os.chmod(self.dir, 0o755)
        self.proc: subprocess.Popen[bytes] | None = None
        for _attempt in range(5):  # nginx cannot bind port 0: retry when a picked port got taken
            self.port, status = free_port(), free_port()
            conf = render.render_nginx(
                self.dir, http_upstreams=[http_upstream], grpc_upstreams=[grpc_upstream],
                listen=f"127.0.0.1:{self.port}", status_listen=f"127.0.0.1:{status}", mtls=mtls, certs=certs,
            )  # fmt: skip
            self._log = open(self.dir / "nginx.out", "wb")  # noqa: SIM115 - closed in stop()
            self.proc = subprocess.Popen(
                [NGINX, "-p", str(self.dir), "-c", str(conf), "-g", "daemon off;"],
                stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
            end = time.monotonic() + 30
            while time.monotonic() < end and self.proc.poll() is None:
                try:
                    if httpx.get(f"http://127.0.0.1:{status}/healthz", timeout=1, trust_env=False).status_code == 200:
                        return
                except httpx.TransportError:
                    time.sleep(0.1)
            self.stop()
            if "Address already in use" not in self.log():
                break
        raise RuntimeError(f"nginx did not start:\n{self.log()}")

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    @property
    def url(self) -> str:
        return f"https://127.0.0.1:{self.port}"

    def log(self) -> str:
        text = ""
        for name in ("nginx.out", "error.log"):
            path = self.dir / name
            if path.exists():
                text += path.read_text(errors="replace")
        return text

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if not self._log.closed:
            self._log.close()

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


class TlsListener:
    """A TLS server on 127.0.0.1 that only completes (or fails) handshakes with ``pair``: enough
    for a client to judge the certificate it presents (an expired one, say)."""

    def __init__(self, pair: KeyPair) -> None:
        self.context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        self.context.load_cert_chain(str(pair.cert), str(pair.key))
        self.context.set_alpn_protocols(["h2", "http/1.1"])
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self._thread = threading.Thread(target=self._serve, name="tls-listener", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:  # closed
                return
            try:
                conn.settimeout(5)
                with self.context.wrap_socket(conn, server_side=True):
                    pass
            except (OSError, ssl.SSLError):
                pass  # the client refused the certificate: what the tests want
            finally:
                conn.close()

    def close(self) -> None:
        self.sock.close()
        self._thread.join(timeout=10)
