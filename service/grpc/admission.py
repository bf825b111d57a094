"""Admission of gRPC calls on arrival, before their first message is read.

grpc.aio runs the server interceptors and then the handler in one task per call, and a unary
handler only starts once its whole message has arrived. :class:`AdmitOnArrival` takes the
engine's :class:`~service.engine.Admission` in the interceptor, so a Predict whose message is still
arriving, or a PredictSequence still sending frames, when the drain begins is answered in full;
a call that arrives after it is refused (UNAVAILABLE/``draining``) once its handler runs. A
context variable carries the decision from the interceptor to the handler (same task).
"""

from __future__ import annotations

import asyncio
import contextvars
from collections.abc import Awaitable, Callable
from typing import Any

import grpc

from service.engine import Admission, ListenableEngine
from service.errors import DrainingError, ServiceError
from service.wire.stubs import SERVICE_NAME

#: The methods that run the model, admitted by the engine on arrival (GetModelInfo is not).
INFERENCE_METHODS = ("Predict", "PredictSequence", "StreamPredict")
#: What :class:`AdmitOnArrival` decided for the call of the current task: its admission, or the
#: refusal to raise once the handler runs.
ARRIVAL: contextvars.ContextVar[Admission | ServiceError | None] = contextvars.ContextVar(
    "cfnet_grpc_arrival", default=None
)


def take_arrival() -> Admission | ServiceError | None:
    """What the interceptor decided for this task's call (once: it is cleared)."""
    arrival = ARRIVAL.get()
    ARRIVAL.set(None)
    return arrival


class AdmitOnArrival(grpc.aio.ServerInterceptor):
    """Admits each inference call the moment it arrives, before its request message is read.

    The admission is released when the call's task ends, whatever happened to the call (the
    handler releases it earlier when it returns). ``calls`` collects the tasks of the admitted
    calls not yet ended: the front-end's drain waits for them.
    """

    def __init__(self, engine: ListenableEngine, calls: set[asyncio.Task[Any]]) -> None:
        self._engine = engine
        self._methods = frozenset(f"/{SERVICE_NAME}/{name}" for name in INFERENCE_METHODS)
        self._calls = calls

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        if handler_call_details.method in self._methods:
            task = asyncio.current_task()
            try:
                admission = self._engine.admit()
            except DrainingError as error:
                ARRIVAL.set(error)
            else:
                if task is None:  # pragma: no cover - grpc.aio always runs calls in a task
                    admission.release()
                else:
                    self._calls.add(task)

                    def ended(done: asyncio.Task[Any]) -> None:
                        admission.release()
                        self._calls.discard(done)

                    task.add_done_callback(ended)
                    ARRIVAL.set(admission)
        return await continuation(handler_call_details)
