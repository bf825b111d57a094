"""Worker processes: the parent's handle on each, the child process itself, and what passes between.

* :mod:`~service.workers.handle` - the front-end's side: spawns, supervises and restarts one worker,
  reserves its shared-memory slots, runs batches on it (:class:`~service.workers.handle.WorkerHandle`);
* :mod:`~service.workers.process` - the child: builds the predictor (the one module of ``service``
  that imports ``model``), warms up, runs batches;
* :mod:`~service.workers.messages` - the typed pipe messages; :mod:`~service.workers.shm` - the
  shared-memory slots the images and maps travel in; :mod:`~service.workers.spec` - what a worker is
  started with.
"""
