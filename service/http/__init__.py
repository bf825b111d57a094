"""The HTTP front-end (FastAPI), split at its seams.

* :mod:`~service.http.app` - :func:`create_app`, which only assembles, and the error handlers;
* :mod:`~service.http.routes` - the routes on an ``APIRouter``, the engine as a dependency;
* :mod:`~service.http.middleware` - the edge: request id, admission, upload limit, metrics, access log;
* :mod:`~service.http.encoding` - the answer's body and headers;
* :mod:`~service.http.schemas` - the documented shapes and the OpenAPI text.
"""

from service.http.app import create_app

__all__ = ["create_app"]
