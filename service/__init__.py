"""CFNet stereo depth service: a transport-neutral serving engine, its HTTP and gRPC front-ends,
the wire contract they share with the robot's client, and the client itself.

The layout and the import contracts that keep it (``make lint``) are in docs/ARCHITECTURE.md:
the front-end modules never import torch; only the worker process
(:mod:`service.workers.process`) loads :mod:`model.predictor`, after it has set its thread
environment; :mod:`service.client` imports only itself and :mod:`service.wire`. This ``__init__``
imports nothing (the robot's distribution ships it alone of this package's top-level modules).
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
