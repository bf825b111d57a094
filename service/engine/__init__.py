"""The transport-neutral serving engine (:class:`Engine`) and what its front-ends use of it.

* :mod:`~service.engine.engine` - queue, dispatch to the supervised workers, ``infer``;
* :mod:`~service.engine.protocol` - what a front-end needs of it (the real engine or a test's fake);
* :mod:`~service.engine.admission` - the serving, leaving and draining phases, and admissions;
* :mod:`~service.engine.model_info` - the ``/v1/model`` document (:class:`ModelInfo`);
* :mod:`~service.engine.results` - one pair's answer (:class:`EngineResult`) and its metadata.
"""

from service.engine.admission import Admission, Phase
from service.engine.engine import Engine
from service.engine.model_info import RANDOM_WEIGHTS_WARNING, ModelInfo
from service.engine.protocol import InferenceEngine, ListenableEngine
from service.engine.results import EngineResult, ResultMetadata, RunFields

__all__ = [
    "RANDOM_WEIGHTS_WARNING",
    "Admission",
    "Engine",
    "EngineResult",
    "InferenceEngine",
    "ListenableEngine",
    "ModelInfo",
    "Phase",
    "ResultMetadata",
    "RunFields",
]
