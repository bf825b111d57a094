"""CFNet stereo depth service: a transport-neutral serving engine and its HTTP front-end.

The front-end modules in this package never import torch; only the worker process
(:mod:`service.worker`) loads :mod:`model.predictor`, after it has set its thread
environment.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
