"""Shared helpers of the deployment tests."""

from __future__ import annotations

import importlib.util
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Protocol, TypeVar

import httpx

from tests.service.helpers import free_port

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"


def _load_script(name: str, path: Path) -> ModuleType:
    """The script at ``path`` as the module ``name``, loaded once (the repository's scripts are no package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def load_render() -> ModuleType:
    """deploy/render.py as a module."""
    return _load_script("cfnet_deploy_render", DEPLOY / "render.py")


def load_check_lock() -> ModuleType:
    """requirements/check_lock.py (the lock files' check of ``make lint``) as a module."""
    return _load_script("check_lock", REPO / "requirements" / "check_lock.py")


class Daemon(Protocol):
    """A server process the tests start (nginx, Prometheus)."""

    def alive(self) -> bool: ...

    def log(self) -> str: ...

    def stop(self) -> None: ...


D = TypeVar("D", bound=Daemon)


def start_on_free_ports(
    start: Callable[[Sequence[int]], D],
    count: int,
    is_up: Callable[[Sequence[int]], bool],
    what: str,
    timeout: float = 60.0,
    attempts: int = 5,
) -> tuple[D, list[int]]:
    """Start a daemon that cannot bind port 0 and report its port (nginx, Prometheus) on
    ``count`` free ports: ``start(ports)``, then wait until ``is_up(ports)`` while it is alive.

    A port that was free when picked may be taken before the daemon binds it (a busy machine,
    other test servers): the daemon then exits with "address already in use" and it is started
    again on new ports, up to ``attempts`` times. Any other exit, or no ``is_up`` within
    ``timeout`` seconds, fails with the daemon's log.
    """
    for _ in range(attempts):
        ports = [free_port() for _ in range(count)]
        daemon = start(ports)
        end = time.monotonic() + timeout
        while daemon.alive():
            try:
                up = is_up(ports)
            except (httpx.TransportError, OSError):
                up = False
            if up and daemon.alive():  # alive: the answer came from this daemon, not a port's new owner
                return daemon, ports
            if time.monotonic() >= end:
                daemon.stop()
                raise AssertionError(f"{what} not up within {timeout} s on ports {ports}:\n{daemon.log()}")
            time.sleep(0.2)
        daemon.stop()
        log = daemon.log()
        if "address already in use" not in log.lower():
            raise AssertionError(f"{what} exited on ports {ports}:\n{log}")
    raise AssertionError(f"{what}: its ports were taken {attempts} times in a row")


#: What the edge's nginx configuration needs of an nginx build (`nginx -V`): TLS, HTTP/2 (gRPC
#: rides on it), grpc_pass, stub_status for the readiness watcher. Checked instead of a version.
NGINX_NEEDS = {
    "TLS (--with-http_ssl_module)": "--with-http_ssl_module",
    "HTTP/2 (--with-http_v2_module)": "--with-http_v2_module",
    "stub_status (--with-http_stub_status_module)": "--with-http_stub_status_module",
}


def nginx_missing_capabilities(nginx: str) -> list[str]:
    """The modules of :data:`NGINX_NEEDS` this nginx was built without, plus grpc if it was
    configured out; [] for Debian's nginx. (keepalive_time and the other directives the template
    uses are checked by `nginx -t` on the rendered configuration.)"""
    import subprocess

    built = subprocess.run([nginx, "-V"], capture_output=True, text=True, check=True).stderr
    missing = [what for what, flag in NGINX_NEEDS.items() if flag not in built]
    if "--without-http_grpc_module" in built:
        missing.append("grpc_pass (built --without-http_grpc_module)")
    return missing
