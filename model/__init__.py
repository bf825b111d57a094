"""CFNet (Shen, Dai, Rao, CVPR 2021): the reference network and everything numeric about it.

This package knows nothing about HTTP, gRPC or queues. Importing it does no work:
models are built, weights are loaded and threads are configured only when asked.
"""
