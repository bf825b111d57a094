"""Admission: which requests the engine takes, through the shutdown's two steps.

The engine is in one :class:`Phase` at a time, and moves forward only:

* ``SERVING`` - requests are admitted; the engine is ready whenever a worker is;
* ``LEAVING`` - the shutdown delay: readiness is off (load balancers stop sending, at their next
  check) but requests that still arrive are admitted and served, not refused;
* ``DRAINING`` - nothing new is admitted (:class:`~service.errors.DrainingError`); every request
  admitted before runs to its answer, and queued batches go without waiting for their window.

A transport takes an :class:`Admission` (``engine.admit()``) the moment it starts receiving a
request, before the body is read or decoded, and passes it to ``infer``: "admitted" means the
server began to receive it, not that it got as far as the queue. Create and use it in the loop.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable

from service.errors import DrainingError

logger = logging.getLogger(__name__)


class Phase(enum.Enum):
    """The engine's admission phase (see the module docstring); it only moves forward."""

    SERVING = "serving"
    LEAVING = "leaving"
    DRAINING = "draining"


class Admission:
    """One request the engine accepted, from the moment its transport began to receive it.

    Taken with ``engine.admit()`` before the request's body is read or decoded and released
    (idempotently) when its answer has been sent or it failed; ``with`` releases it too. A request
    admitted before a drain runs to the end even though the engine refuses new ones by then.
    """

    __slots__ = ("_on_release", "_open")

    def __init__(self, on_release: Callable[[], None]) -> None:
        self._on_release = on_release
        self._open = True

    @property
    def open(self) -> bool:
        return self._open

    def release(self) -> None:
        if self._open:
            self._open = False
            self._on_release()

    def __enter__(self) -> Admission:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class AdmissionGate:
    """The phase and the count of admitted requests; ``on_change`` runs when the phase moves."""

    def __init__(self, on_change: Callable[[], None]) -> None:
        self.phase = Phase.SERVING
        #: Requests admitted and not yet released (receiving, decoding, queued or running).
        self.admitted = 0
        self._on_change = on_change

    @property
    def leaving(self) -> bool:
        """Readiness off for the shutdown delay, requests still admitted."""
        return self.phase is Phase.LEAVING

    @property
    def draining(self) -> bool:
        return self.phase is Phase.DRAINING

    @property
    def open(self) -> bool:
        """Neither leaving nor draining: the engine may say it is ready."""
        return self.phase is Phase.SERVING

    def admit(self) -> Admission:
        """Accept one request now; raises :class:`DrainingError` once draining began."""
        if self.phase is Phase.DRAINING:
            raise DrainingError("the service is shutting down and accepts no new requests")
        self.admitted += 1
        return Admission(self._release)

    def _release(self) -> None:
        self.admitted -= 1

    def leave(self) -> bool:
        """SERVING -> LEAVING; False (nothing done) from any later phase."""
        if self.phase is not Phase.SERVING:
            return False
        self.phase = Phase.LEAVING
        logger.info("leaving: readiness off, still serving until the drain begins")
        self._on_change()
        return True

    def drain(self) -> bool:
        """SERVING or LEAVING -> DRAINING; False when already draining."""
        if self.phase is Phase.DRAINING:
            return False
        self.phase = Phase.DRAINING
        return True
