"""Whether the node can produce depth now: the latched ``depth_status`` a navigation stack acts on.

Without it, a node whose service is gone just goes quiet, and a consumer cannot tell "no
obstacles" from "no depth". :func:`depth_status` decides from the link, the answers and the
node's lifecycle state; the node publishes its result (``diagnostic_msgs/DiagnosticStatus``,
transient local, so a late subscriber gets the current one at once) whenever its
:attr:`DepthStatus.cause` changes. **Depth is available only while the level is OK**:

=============  =====  ===========================================================================
cause          level  when
=============  =====  ===========================================================================
``ok``         OK     connected, and every frame in flight answered within ``unavailable_after``
``inactive``   WARN   the node is not active (unconfigured, inactive: a lifecycle manager's call)
``connecting`` WARN   no connection yet, within ``connect_timeout_s`` (10 s) of the start (a normal start)
``failed``     ERROR  the TLS settings cannot work (no retry helps)
``lost``       ERROR  the service is unreachable, stopped or restarting (the link reconnects)
``stalled``    ERROR  a frame has waited longer than ``unavailable_after`` for its answer
``failing``    ERROR  the service answers with errors (the last answer was one)
=============  =====  ===========================================================================

So depth goes unavailable within ``unavailable_after`` of a frame the service stops answering
(the bridge's loop times each frame sent: no periodic wake-up), and at once when the connection
drops; it comes back with the next good answer. The bound is wall time (the service runs in real
time whatever ``/clock`` says). Pure Python, no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

from service.ros2.bridge import BridgeStatus, ConnectionState

#: DiagnosticStatus levels (diagnostic_msgs uses one byte).
OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class DepthStatus:
    """``level`` (OK only when depth is available), a short ``cause`` (the module's table) and
    the ``message`` a person reads."""

    level: int
    cause: str
    message: str

    @property
    def available(self) -> bool:
        return self.level == OK


def depth_status(
    active: bool, link: BridgeStatus | None, target: str, failing: str, unavailable_after_s: float
) -> DepthStatus:
    """The node's :class:`DepthStatus` now. ``link``: the bridge's status (None: no bridge, the
    node is not active); ``failing``: the last answer's error ('' when it was good)."""
    if not active or link is None:
        return DepthStatus(WARN, "inactive", "depth unavailable: the node is not active")
    if link.state == ConnectionState.FAILED:
        return DepthStatus(ERROR, "failed", f"depth unavailable: the service settings cannot work: {link.last_error}")
    if link.state != ConnectionState.CONNECTED:
        if link.first_connecting:  # a service started with the node refuses the first attempts
            not_yet = f" (not yet: {link.last_error})" if link.last_error else ""
            return DepthStatus(WARN, "connecting", f"depth unavailable: connecting to {target}{not_yet}")
        why = f": {link.last_error}" if link.last_error else ""
        return DepthStatus(ERROR, "lost", f"depth unavailable: service {link.state.value}{why}")
    if link.waiting_s >= unavailable_after_s:
        return DepthStatus(
            ERROR, "stalled", f"depth unavailable: a frame has waited {link.waiting_s:.1f} s for the service "
            f"(more than unavailable_after = {unavailable_after_s:g} s)",
        )  # fmt: skip
    if failing:
        return DepthStatus(ERROR, "failing", f"depth unavailable: the service answers with errors ({failing})")
    return DepthStatus(OK, "ok", "depth available")
