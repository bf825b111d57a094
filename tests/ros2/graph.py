"""The live graph the node's live tests share: the real CPU service (random weights, small
images) behind a :class:`~tests.ros2.support.TcpProxy` (so that a restarted service keeps the
nodes' target), the harness, and the nodes a test starts (each must exit 0 at the end)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.client import Frame, StereoClient, StereoResult
from tests.ros2.support import Camera, Harness, NodeProcess, TcpProxy, counts, wait_for
from tests.service.helpers import ServiceProcess

T0 = 1_700_000_000_000_000_000
H, W = 96, 160
#: The synthetic rig: focal length px, principal point px, baseline m.
FX, CX, CY, B = 200.0, 79.5, 47.5, 0.12
#: The test service (on top of tests.service.helpers.BASE_ENV: random weights of seed 0, max
#: disparity 64, one worker thread): batches of one, so that a pair's answer is bit-reproducible
#: whatever else is in flight, and ReLU, the faster path.
SERVICE_SETTINGS = {"max_batch_size": "1", "activation": "relu"}


@dataclass
class Live:
    """The session's graph: the service behind the proxy, the harness, the nodes started."""

    tmp: Path
    env: dict[str, str]
    harness: Harness
    proxy: TcpProxy
    service: ServiceProcess
    nodes: list[NodeProcess] = field(default_factory=list)
    services: int = 1

    def restart_service(self) -> None:
        """Stop the service (SIGTERM) and start a new one behind the proxy."""
        self.service.stop()
        self.proxy.set_upstream(None)
        self.services += 1
        self.service = ServiceProcess(self.tmp / f"service{self.services}.log", **SERVICE_SETTINGS)

    def serve(self) -> None:
        """Wait for the (new) service and point the proxy at it."""
        self.service.wait_ready()
        self.proxy.set_upstream(self.service.grpc_port)

    def node(self, namespace: str, remaps: dict[str, str] | None = None, extra: tuple[str, ...] = (),
             **parameters: Any) -> NodeProcess:  # fmt: skip
        """``python -m service.ros2`` in ``namespace``, plaintext to the proxy, fast diagnostics."""
        params = {"target": self.proxy.target, "plaintext": True, "diagnostics_period": 0.2, **parameters}
        log = self.tmp / f"node{len(self.nodes)}.log"
        node = NodeProcess(namespace, params, self.env, log, remaps=remaps, extra=extra)
        self.nodes.append(node)
        return node

    def direct(self, left: np.ndarray | bytes, right: np.ndarray | bytes, **kw: Any) -> StereoResult:
        """The service's own answer for a pair (same service, same weights, batch of one)."""
        with StereoClient(self.proxy.target, plaintext=True) as client:
            result = client.predict(Frame(left, right, **kw), timeout=120)
        assert result.ok, result
        return result

    def status(self, node: NodeProcess) -> dict[str, str]:
        return self.harness.status(node.fqn)

    def counts(self, node: NodeProcess, *names: str) -> dict[str, int]:
        return counts(self.harness.status(node.fqn), *names)

    def ready(self, node: NodeProcess, cam: Camera) -> None:
        """Wait until the node is connected and both sides see each other on every topic."""

        def check() -> bool:
            status = self.status(node)
            inputs = [k for k in status if k.startswith("publishers_")]
            outputs = [f"subscribers_{name.replace('/', '_')}" for name in cam.received]
            return (
                node.alive() and cam.matched() and status.get("connection") == "connected" and len(inputs) == 4
                and all(int(status[k]) > 0 for k in inputs) and all(int(status.get(k, "0")) > 0 for k in outputs)
            )  # fmt: skip

        wait_for(check, 120, lambda: f"node not ready: {self.status(node)}\n{node.log()}")


def live_graph(tmp: Path, env: dict[str, str], harness: Harness) -> Iterator[Live]:
    """The body of the session fixture ``live`` (conftest)."""
    proxy = TcpProxy()
    live = Live(tmp, env, harness, proxy, ServiceProcess(tmp / "service1.log", **SERVICE_SETTINGS))
    try:
        live.serve()
        yield live
        for node in live.nodes:  # the node never dies of what the tests did to it
            assert node.stop() == 0, node.log()
    finally:
        for node in live.nodes:
            node.stop()
        proxy.close()
        live.service.stop()
